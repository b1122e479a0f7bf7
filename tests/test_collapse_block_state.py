"""``on_collapse="continue"`` with a Gaussian block: a collapsed frame counts as missing for the block's state too.

A stream collapses at a frame when no particle explains its evidence (an observation of ``1e200``). The frame then
counts as missing for it (``inference/collapse.py``): its weights are those from before the frame, and on the planned
kernels (``inference/fused.py advance``) so is its block's update -- the latent means, the covariance the
Rao-Blackwellised filter carries, the posterior the optimal proposal draws from are those of the frame without the
observation -- and the stream does not resample there. So the stream recovers: its increments after the frame are
those of ``msp.exact`` with the frame missing (NaN), to 1e-9 Rao-Blackwellised (no discrete latent: the filter is a
Kalman filter) and within 5 sd of the Monte Carlo error for the optimal proposal and the bootstrap; and the run is
bit for bit the run with the frame missing, but for that frame's ``-inf`` (the other stream untouched). The same on
the per-node engine (``msp.compile_reference``, ``SMC._as_missing``). A run without a collapse keeps the bits of
``on_collapse="raise"``; no NaN anywhere; ``init``/``step`` online is the run.
"""
from __future__ import annotations

import math

import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.graph import cpd

METHODS = {"bootstrap": {"proposal": "bootstrap"}, "optimal": {"proposal": "optimal"},
           "rao_blackwell": {"rao_blackwellize": True}}
FRAME = 3   # stream 1's frame 3 is the outlier
PARTICLES = 2000


def walk() -> msp.DBN:
    """One real latent random walk observed with noise."""
    net = msp.DBN("walk")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.LinearGaussian([[[1.0]]], [0.0], 0.3, given=["x[t-1]"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.5, given=["x"]), observed=True)
    return net


def streams(value: float) -> torch.Tensor:
    """Two streams of one simulated clip ``(2, 10, 1)``; stream 1's frame ``FRAME`` set to ``value``."""
    y = msp.simulate(walk(), frames=10, seed=3, dtype=torch.float64)["y"]
    batch = y.expand(2, *y.shape).clone()
    batch[1, FRAME] = value
    return batch


def run(method: str, observed: torch.Tensor, **options):
    smc = msp.compile(walk(), particles=PARTICLES, seed=0, dtype=torch.float64, on_collapse="continue",
                      **METHODS[method], **options)
    return smc.run({"y": observed})


@pytest.mark.parametrize("method", METHODS)
def test_a_collapsed_stream_recovers_as_if_the_frame_were_missing(method):
    result = run(method, streams(1e200))
    increments = result.log_evidence_increments
    assert float(increments[1, FRAME]) == -math.inf and float(result.log_evidence[1]) == -math.inf
    for values in (increments, result.means["x"], result.covs["x"], result.ess_trace):
        assert not bool(torch.isnan(values).any())
    exact = msp.exact(walk(), dtype=torch.float64).run({"y": streams(math.nan)}).log_evidence_increments
    later = increments[1, FRAME + 1:] - exact[1, FRAME + 1:]
    if method == "rao_blackwell":
        torch.testing.assert_close(increments[1, FRAME + 1:], exact[1, FRAME + 1:], rtol=0, atol=1e-9)
    else:   # the Monte Carlo error of a frame's log-normaliser: sd ~ sqrt(1 / ESS - 1 / P); 5 of them
        ess = result.ess_trace[1, FRAME + 1:]
        bound = 5 * torch.sqrt(1 / ess - 1 / PARTICLES)
        assert bool((later.abs() < bound).all()), (later, bound)
    # Bit for bit the run with the frame missing, but for the collapsed frame's -inf: the other stream untouched,
    # the collapsed one as if it had not observed the frame (its weights, block state and draws; no resampling).
    missing = run(method, streams(math.nan))
    kept = [t for t in range(increments.shape[1]) if t != FRAME]
    assert torch.equal(increments[0], missing.log_evidence_increments[0])
    assert torch.equal(increments[1, kept], missing.log_evidence_increments[1, kept])
    for name in ("means", "covs"):
        assert torch.equal(getattr(result, name)["x"], getattr(missing, name)["x"]), name
    assert torch.equal(result.resampled_trace, missing.resampled_trace)


@pytest.mark.parametrize("method", METHODS)
def test_online_steps_are_the_run_through_a_collapse(method):
    observed = streams(1e200)
    result = run(method, observed)
    smc = msp.compile(walk(), particles=PARTICLES, seed=0, dtype=torch.float64, on_collapse="continue",
                      **METHODS[method])
    state = smc.init(streams=2)
    steps = []
    for t in range(observed.shape[1]):
        state = smc.step(state, {"y": observed[:, t]})
        steps.append(state.info.log_increment)
    assert torch.equal(torch.stack(steps, 1), result.log_evidence_increments)


@pytest.mark.parametrize("method", METHODS)
def test_without_a_collapse_continue_keeps_the_bits_of_raise(method):
    observed = streams(float(streams(0.0)[0, FRAME, 0]))
    continued = run(method, observed)
    raised = msp.compile(walk(), particles=PARTICLES, seed=0, dtype=torch.float64, on_collapse="raise",
                         **METHODS[method]).run({"y": observed})
    assert torch.equal(continued.log_evidence_increments, raised.log_evidence_increments)
    assert torch.equal(continued.means["x"], raised.means["x"])


@pytest.mark.parametrize("method", METHODS)
def test_the_per_node_engine_recovers_as_if_the_frame_were_missing(method):
    """``msp.compile_reference``: the same answer (its collapsed frame's increment ``-inf`` as the planned kernels'
    and ``msp.exact``'s, where it read 0 before; its evidence ``-inf``)."""
    def reference(observed):
        return msp.compile_reference(walk(), particles=PARTICLES, seed=0, dtype=torch.float64,
                                     on_collapse="continue", **METHODS[method]).run({"y": observed})

    result, missing = reference(streams(1e200)), reference(streams(math.nan))
    increments = result.log_evidence_increments
    assert float(result.log_evidence[1]) == -math.inf and not bool(torch.isnan(increments).any())
    assert float(increments[1, FRAME]) == -math.inf
    for values in (result.means["x"], result.covs["x"]):
        assert not bool(torch.isnan(values).any())
    exact = msp.exact(walk(), dtype=torch.float64).run({"y": streams(math.nan)}).log_evidence_increments
    later = increments[1, FRAME + 1:] - exact[1, FRAME + 1:]
    if method == "rao_blackwell":
        torch.testing.assert_close(increments[1, FRAME + 1:], exact[1, FRAME + 1:], rtol=0, atol=1e-9)
    else:
        bound = 5 * torch.sqrt(1 / result.ess_trace[1, FRAME + 1:] - 1 / PARTICLES)
        assert bool((later.abs() < bound).all()), (later, bound)
    kept = [t for t in range(increments.shape[1]) if t != FRAME]
    assert torch.equal(increments[:, kept], missing.log_evidence_increments[:, kept])
    assert torch.equal(increments[0], missing.log_evidence_increments[0])
