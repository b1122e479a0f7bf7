"""Particle smoothing by genealogy tracking (inference/smoothing.py) against exact forward-backward."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import novelty
from motorsim_ppl.models import demonstrators, reaching


def sticky_hmm():
    net = msp.DBN("sticky-hmm")
    net.node("h", msp.Discrete(3), init=cpd.Table(np.full(3, 1 / 3)),
             cpd=cpd.Table(np.full((3, 3), 0.1) + 0.7 * np.eye(3), given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(np.array([[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]]), given=["h"]),
             observed=True)
    return net


OBS = {"o": torch.tensor([0, 0, 1, 1, -1, 1, 0, 0, 1, 0])}


def seed_average(smooth_fn, seeds):
    runs = torch.stack([smooth_fn(seed) for seed in seeds])      # (S, T, K)
    return runs.mean(0), runs.std(0, unbiased=True) / len(seeds) ** 0.5


def within_monte_carlo_error(estimate, standard_error, exact, k=4.5, floor=2e-3):
    """|mean over seeds - exact| <= k standard errors (floored: values the paths pin exactly have sd 0)."""
    return bool(((estimate - exact).abs() <= k * standard_error.clamp_min(floor)).all())


@pytest.mark.stat
def test_genealogy_smoother_matches_exact_forward_backward_within_monte_carlo_error():
    exact = msp.exact(sticky_hmm()).smooth(OBS).marginal("h")
    filtering = msp.exact(sticky_hmm()).run(OBS).marginal("h")
    assert (exact - filtering).abs().max() > 0.05   # smoothing differs from filtering here
    estimate, error = seed_average(
        lambda s: msp.compile(sticky_hmm(), particles=1000, seed=s).smooth(OBS).marginal("h"), range(16))
    assert within_monte_carlo_error(estimate, error, exact)
    # Power: a "smoother" that returns the filtering marginals fails the same check.
    broken, broken_error = seed_average(
        lambda s: msp.compile(sticky_hmm(), particles=1000, seed=s).run(OBS).marginal("h"), range(16))
    assert not within_monte_carlo_error(broken, broken_error, exact)


def test_smoothed_result_shares_the_filter_evidence_and_counts_lineages():
    smc = msp.compile(sticky_hmm(), particles=300, seed=3)
    filtered, smoothed = smc.run(OBS), smc.smooth(OBS)
    assert float(smoothed.log_evidence) == float(filtered.log_evidence)
    assert torch.allclose(smoothed.marginal("h").sum(-1), torch.ones(10, dtype=torch.float64))
    lineages = smoothed.extras["lineages"][0]
    assert int(lineages[-1]) == 300 and bool((lineages[1:] >= lineages[:-1]).all())   # lines merge going back
    assert smoothed.method == "smc_smoothed"


def test_fixed_lag_zero_is_the_filter_and_larger_lags_approach_the_full_smoother():
    smc = msp.compile(sticky_hmm(), particles=400, seed=1)
    filtered, lag0 = smc.run(OBS), smc.smooth(OBS, lag=0)
    kept = ~filtered.resampled   # lag 0 reads the returned particles: those of the filter where none was resampled
    assert int(kept.sum()) >= 3
    assert torch.allclose(lag0.marginal("h")[kept], filtered.marginal("h")[kept], atol=1e-12)
    full, long_lag = smc.smooth(OBS).marginal("h"), smc.smooth(OBS, lag=9).marginal("h")
    assert torch.allclose(full, long_lag, atol=1e-12)   # a lag covering the sequence is the full genealogy
    with pytest.raises(msp.ModelError, match="lag"):
        smc.smooth(OBS, lag=-1)


@pytest.mark.parametrize("proposal", ["bootstrap", "optimal", None])
def test_static_goal_smoothed_equals_final_filtering_posterior_at_every_frame(proposal):
    targets = demonstrators.layout(3)
    net = reaching.build(targets)
    clip = demonstrators.human_reach(targets, 2, frames=30, seed=5)
    smc = msp.compile(net, particles=300, proposal=proposal, seed=0)
    final = smc.run({"z": clip.z}).marginal("i")[-1]
    smoothed = smc.smooth({"z": clip.z}).marginal("i")
    assert torch.allclose(smoothed, final.expand_as(smoothed), atol=1e-12)
    exact = msp.exact(net).run({"z": clip.z}).marginal("i")[-1]
    assert float((smoothed[0] - exact).abs().max()) < 0.05   # and p(i_0 | z_0:T-1) is close to exact


def test_smoothing_follows_particles_through_novelty_injections():
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, frames=40, seed=2, switch_to=1)
    smc = msp.compile(reaching.build(targets), particles=200, proposal="bootstrap", seed=0,
                      novelty=novelty.KLNovelty())
    smoothed = smc.smooth({"z": clip.z})
    marginal = smoothed.marginal("i")
    assert torch.allclose(marginal.sum(-1), torch.ones(40, dtype=torch.float64))
    assert len(smoothed.injections) >= 1
