"""Lagged real parents of the Gaussian block (issue 13): every wiring has a planned form.

``block_plan._linear_system`` refused a real parent read at ``[t-1]`` that is not a latent real node. No wiring
reaches that now: a latent real parent has a slot (a static one too, ``x_t = x_{t-1}`` in the block), an observed
one that another node reads has a slot the block pins (``fused_observed.py``), an input one a slot the engine
copies in. Each wiring below runs planned with the optimal proposal and, where the per-node planning admits it
(no node reads an observed real node at ``[t-1]``), Rao-Blackwellised; Rao-Blackwellised in float64 both engines
draw the same numbers and give the same filter to 1e-9; the optimal proposal's log-evidence agrees with the
per-node engine's within Monte Carlo error (32 streams of one clip per engine, ``|mean difference| <= 4 se``).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_one_engine import assert_planned

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.smc import SMCEngine

ONE = np.eye(1)
FRAMES, STREAMS = 12, 32


def switching(name: str) -> msp.DBN:
    net = msp.DBN(name)
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Sticky(0.9))
    return net


def drift(given):
    """``x_t = sum of given + bias[m] + N(0, 0.1^2)`` (``given`` ends with ``m``)."""
    return cpd.LinearGaussian([ONE] + [0.5 * ONE] * (len(given) - 2), np.array([[0.1], [-0.1]]), 0.1, given=given)


def hidden_lag():
    """``x`` reads a latent ``h`` at ``[t-1]`` that nothing reads at ``[t]``."""
    net = switching("hidden-lag")
    net.node("h", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([ONE], np.zeros(1), 0.1, given=["x[t-1]"]))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0), cpd=drift(["x[t-1]", "h[t-1]", "m"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def cross_lag():
    """``b_t`` reads ``a_{t-1}`` only; the observation reads both."""
    net = switching("cross-lag")
    net.node("a", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0), cpd=drift(["a[t-1]", "m"]))
    net.node("b", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([ONE], np.zeros(1), 0.1, given=["a[t-1]"]))
    net.node("y", msp.Real(1), cpd=cpd.LinearGaussian([ONE, ONE], np.zeros(1), 0.3, given=["a", "b"]), observed=True)
    return net


def static_lag():
    """``x`` reads a static real ``s`` (``Persist``) at ``[t-1]``."""
    net = switching("static-lag")
    net.node("s", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0), cpd=cpd.Persist())
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0), cpd=drift(["x[t-1]", "s[t-1]", "m"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def observed_lag():
    """``x`` reads the observed ``y`` at ``[t-1]`` (pinned in the block; not Rao-Blackwellisable)."""
    net = switching("observed-lag")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0), cpd=drift(["x[t-1]", "y[t-1]", "m"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def input_lag():
    """The observation reads an input at ``[t-1]``."""
    net = switching("input-lag")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0), cpd=drift(["x[t-1]", "m"]))
    net.node("y", msp.Real(1), init=cpd.Gaussian(0.3, given=["x"]),
             cpd=cpd.LinearGaussian([ONE, ONE], np.zeros(1), 0.3, given=["x", "u[t-1]"]), observed=True)
    return net


def clip(net, streams: int = 1) -> dict:
    inputs = {"u": torch.linspace(-1.0, 1.0, FRAMES).reshape(FRAMES, 1).double()} if "u" in net.nodes else {}
    sample = msp.simulate(net, frames=FRAMES, seed=1, dtype=torch.float64, **({"inputs": inputs} if inputs else {}))
    observations = {n: sample[n] for n in net.nodes if net.nodes[n].observed} | inputs
    return {n: v.expand(streams, *v.shape) if streams > 1 else v for n, v in observations.items()}


RAO_BLACKWELLISABLE = [hidden_lag, cross_lag, static_lag, input_lag]


@pytest.mark.parametrize("build", RAO_BLACKWELLISABLE, ids=lambda b: b.__name__)
def test_lagged_real_parents_run_planned_rao_blackwellised_as_the_per_node_engine(build):
    options = dict(particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    planned, reference = msp.compile(build(), **options), msp.compile_reference(build(), **options)
    assert_planned(planned) and isinstance(reference.engine, SMCEngine)
    ours, theirs = planned.run(clip(build())), reference.run(clip(build()))
    assert abs(float(ours.log_evidence) - float(theirs.log_evidence)) < 1e-9
    assert float((ours.marginal("m") - theirs.marginal("m")).abs().max()) < 1e-9


@pytest.mark.parametrize("build", RAO_BLACKWELLISABLE + [observed_lag], ids=lambda b: b.__name__)
def test_lagged_real_parents_run_planned_with_the_optimal_proposal_as_the_per_node_engine(build):
    evidence = {}
    for backend in (None, "generic"):
        smc = msp.compile(build(), particles=200, seed=0, proposal="optimal", qmc=False, backend=backend)
        if backend is None:
            assert_planned(smc)
        evidence[backend] = smc.run(clip(build(), STREAMS)).log_evidence
    difference = float(evidence[None].mean() - evidence["generic"].mean())
    error = math.sqrt(float(evidence[None].var() + evidence["generic"].var()) / STREAMS)
    assert abs(difference) < 4 * error, (difference, error)
