"""Fixed-lag smoothing ``p(n_t | obs_0:t+L)`` on the exact engines (``smoothing.fixed_lag_by_masking``).

The reference is the definition: frame ``t``'s fixed-lag answer is the whole-sequence smoother's answer at ``t``
on the sequence cut after frame ``t + L``. The engines compute it on masked copies instead (the observations after
``t + L`` missing, every window one more stream of one batched call), so every check below runs the smoother on
each cut sequence separately.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.models import demonstrators, reaching

TOL = 1e-10


def feints(frames: int = 30):
    """Two human-like reaches among three targets (minimum-jerk, tremor, a feint in the second: data the model did
    not generate), stacked as streams, with missing frames."""
    targets = demonstrators.layout(3)
    clips = [demonstrators.human_reach(targets, 0, frames=frames, seed=5),
             demonstrators.human_reach(targets, 1, switch_to=2, frames=frames, seed=6)]
    z = torch.stack([c.z for c in clips]).double()
    z[0, 4:7] = float("nan")
    z[1, 12] = float("nan")
    return reaching.build(targets), {"z": z}


def cut(observations: dict, end: int) -> dict:
    return {n: v[:, :end + 1] for n, v in observations.items()}


def assert_is_the_cut_smoother(engine, observations: dict, lag: int, frames: int, discrete, real):
    result = engine.smooth(observations, lag=lag)
    for t in range(frames):
        reference = engine.smooth(cut(observations, min(t + lag, frames - 1)))
        for name in discrete:
            assert torch.allclose(result.marginals[name][:, t], reference.marginals[name][:, t], atol=TOL, rtol=0), \
                (name, t)
        for name in real:
            assert torch.allclose(result.means[name][:, t], reference.means[name][:, t], atol=TOL, rtol=0), (name, t)
            assert torch.allclose(result.covs[name][:, t], reference.covs[name][:, t], atol=TOL, rtol=0), (name, t)
    return result


@pytest.mark.parametrize("lag", [0, 3, 10])
def test_exact_bank_fixed_lag_is_the_smoother_of_the_cut_sequence(lag):
    net, obs = feints()
    smc = msp.compile(net, particles=500, seed=0)
    assert smc.method == "exact_bank"
    result = assert_is_the_cut_smoother(smc, obs, lag, 30, ["i"], ["x"])
    filtered, smoothed = smc.run(obs), smc.smooth(obs)
    assert torch.equal(result.log_evidence_increments, filtered.log_evidence_increments)   # the filter's evidence
    assert result.method == f"kalman_bank_fixed_lag_{lag}_smoothed"
    # The goal is static: its fixed-lag marginal at t is the filter's at t + L.
    ahead = torch.clamp(torch.arange(30) + lag, max=29)
    assert torch.allclose(result.marginals["i"], filtered.marginals["i"][:, ahead], atol=TOL, rtol=0)
    # Not a trivial answer: between the filter and the whole-sequence smoother, equal to neither (lag > 0).
    gap_filter = float((result.means["x"] - filtered.means["x"]).abs().max())
    gap_smoother = float((result.means["x"] - smoothed.means["x"]).abs().max())
    assert (gap_filter < TOL) == (lag == 0) and gap_smoother > 1e-3


def test_a_lag_that_reaches_the_last_frame_is_the_whole_sequence_smoother():
    net, obs = feints()
    smc = msp.compile(net, particles=500, seed=0)
    whole, long_lag = smc.smooth(obs), smc.smooth(obs, lag=29)
    for kind in ("marginals", "means", "covs"):
        for name, value in getattr(whole, kind).items():
            torch.testing.assert_close(getattr(long_lag, kind)[name], value, rtol=0, atol=0, equal_nan=True)
    with pytest.raises(msp.ModelError, match="lag"):
        smc.smooth(obs, lag=-1)
    with pytest.raises(msp.ModelError, match="lag"):
        msp.exact(net).smooth(obs, lag=1.5)


def clocked(cues: int = 2) -> msp.DBN:
    """A static goal ``g`` (2) and a phase ``h`` (3) that a known cue ``k`` advances (one-hot given ``k``); ``x``
    drifts toward a level set by ``(g, h)``: the bank follows each configuration's path through the cues."""
    table = np.zeros((3, cues, 3))
    for h in range(3):
        for k in range(cues):
            table[h, k, (h + k) % 3] = 1.0
    A = np.array([[0.9, 0.7, 0.5], [0.8, 0.6, 0.95]])
    bias = np.array([[0.5, -1.0, 2.0], [-0.5, 1.5, 0.0]])
    net = msp.DBN("clocked")
    net.node("k", msp.Discrete(cues), input=True)
    net.node("g", msp.Discrete(2), init=cpd.Table([0.4, 0.6]))
    net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]), cpd=cpd.Table(table, given=["h[t-1]", "k"]))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
             cpd=cpd.LinearGaussian([A[..., None, None]], bias=bias[..., None], scale=np.full((2, 3, 1), 0.4),
                                    given=["x[t-1]", "g", "h"]))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(0.5, given=["x"]), observed=True)
    return net


def test_an_input_switched_bank_keeps_its_inputs_in_every_window():
    rng = np.random.default_rng(3)
    k = torch.tensor(rng.integers(0, 2, size=(3, 14)))
    z = torch.tensor(rng.normal(size=(3, 14, 1)) * 1.5)
    z[1, 5] = float("nan")
    obs = {"z": z, "k": k}
    bank = msp.exact(clocked())
    # A window with its cues made missing too would be refused (an input is known at every frame) or follow
    # other paths: every window here is the smoother of its cut sequence, cues and all.
    assert_is_the_cut_smoother(bank, obs, 2, 14, ["g", "h"], ["x"])


def test_discrete_forward_fixed_lag_is_the_smoother_of_the_cut_sequence(hmm):
    obs = {"o": torch.tensor([[0, 0, 1, 1, -1, 1, 0, 0, 1, 0], [1, 1, 1, 0, 0, -1, -1, 1, 0, 0]])}
    engine = msp.exact(hmm)   # conftest's sticky 3-state HMM
    result = assert_is_the_cut_smoother(engine, obs, 2, 10, ["h"], [])
    smoothed, filtered = engine.smooth(obs).marginals["h"], engine.run(obs).marginals["h"]
    assert float((result.marginals["h"] - smoothed).abs().max()) > 0.01
    assert float((result.marginals["h"] - filtered).abs().max()) > 0.01
