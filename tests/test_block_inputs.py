"""An input node read by the Gaussian block at both ``[t]`` and ``[t-1]``, on the planned kernels.

``compiler/fused_plan._block_inputs``: such an input gets a second buffer slot, ``real_slots[name, "[t]"]``,
into which ``FusedEngine.with_inputs`` writes this frame's value, while its own slot carries the previous
frame's; the block reads ``u_t`` from the second and ``u_{t-1}`` from the first (``block_plan._linear_system``).
Held to the Kalman filter with known inputs (``msp.exact``): Rao-Blackwellised in float64 to round-off, the
optimal proposal (SQMC and i.i.d.) within Monte Carlo error over 16 streams at a fixed seed, ``|t| < 4`` as in
``tests/test_block_configurations.py``. The commit that planned it records the figure of a block that reads
``u_t`` in the stead of ``u_{t-1}`` (one slot for both).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine

K_SIGMA = 4.0
STREAMS = 16


def both_lags_net() -> msp.DBN:
    """``x_t = A x_{t-1} + B u_t + C u_{t-1} + N(0, 0.15^2 I)``, ``x_0 = B u_0 + N(0, I)``,
    ``y_t = x_t + N(0, 0.3^2 I)``: a 2-D input acting now and one frame late."""
    net = msp.DBN("input-at-both-lags")
    net.node("u", msp.Real(2), input=True)
    now, late = np.array([[1.0, 0.0], [0.3, -0.5]]), np.array([[0.0, 0.8], [-0.6, 0.0]])
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([now], np.zeros(2), 1.0, given=["u"]),
             cpd=cpd.LinearGaussian([np.array([[0.9, 0.1], [0.0, 0.95]]), now, late], np.zeros(2), 0.15,
                                    given=["x[t-1]", "u", "u[t-1]"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def clip() -> dict:
    u = torch.tensor(np.random.default_rng(4).normal(size=(15, 2)))
    y = msp.simulate(both_lags_net(), frames=15, seed=5, dtype=torch.float64, inputs={"u": u})["y"].clone()
    y[6, 0] = math.nan
    return {"y": y, "u": u}


def bias_sigmas(per_stream: torch.Tensor) -> float:
    d = per_stream.double()
    return float(d.mean().abs() / (d.std() / math.sqrt(d.numel())))


def assert_planned(smc) -> None:
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)


def test_rao_blackwellised_it_is_the_kalman_filter():
    observations = clip()
    exact = msp.exact(both_lags_net()).run(observations)
    smc = msp.compile(both_lags_net(), particles=50, seed=0, rao_blackwellize=True, dtype=torch.float64)
    assert_planned(smc)
    result = smc.run(observations)
    assert abs(float(result.log_evidence) - float(exact.log_evidence)) < 1e-10
    assert float((result.mean("x") - exact.mean("x")).abs().max()) < 1e-10
    assert float((result.cov("x") - exact.cov("x")).abs().max()) < 1e-10
    assert "u" not in result.means and set(result.means) == {"x"}


@pytest.mark.parametrize("qmc", [True, False])
def test_the_optimal_proposal_matches_the_kalman_filter(qmc):
    observations = clip()
    exact = msp.exact(both_lags_net()).run(observations)
    smc = msp.compile(both_lags_net(), particles=300, seed=0, proposal="optimal", qmc=qmc)
    assert_planned(smc)
    result = smc.run({n: v.expand(STREAMS, *v.shape) for n, v in observations.items()})
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    for row in range(2):
        assert bias_sigmas((result.mean("x")[..., row] - exact.mean("x")[:, row]).sum(1)) < K_SIGMA, row


def test_online_steps_give_the_bits_of_a_run():
    observations = clip()
    smc = msp.compile(both_lags_net(), particles=100, seed=1, proposal="optimal")
    state = smc.init()
    for t in range(observations["y"].shape[0]):
        state = smc.step(state, {n: v[t] for n, v in observations.items()})
    assert float(state.log_evidence) == float(smc.run(observations).log_evidence)
    assert set(state.particles.values) == {"u", "x"}
