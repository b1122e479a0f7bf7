"""The reaching model on human-like reaches: SMC against the exact Kalman bank, and recognition rates.

The clips are minimum-jerk reaches (``demonstrators.human_reach``), not samples
of the model, so the filter meets a demonstrator it was not built from. Every
clip set runs as ``B`` independent streams in one batched program.

Tolerances. The acceptance figures (issue 2: bootstrap at 2,000 particles,
mean TV <= 0.08 and >= 80% recognized; issue 4: optimal -- run as SQMC, its
default -- <= 0.03 at 500 and <= 0.015 at 2,000, Rao-Blackwellised at 500 no worse
than optimal at 2,000)
are checked as stated on 40 clips per layout in the slow tests. The fast tests
use 10 clips per layout; a mean over 10 clips has a standard error of
``sd / sqrt(10)`` around the 40-clip figure, so they assert the bound plus three
standard errors of the clip-to-clip spread (a one-sided 3-sigma test that the
figure is consistent with the target) and fail only on clear violations. Their
power is shown by a sampler that forgets an importance correction.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, reaching

FAST_CLIPS, FULL_CLIPS = 10, 40
LAYOUTS = (5, 2)


@functools.cache
def clip_set(num_targets: int, count: int):
    """Targets ``(K, 2)``, observations ``(B, T, 2)`` and true goals ``(B,)``; goals cycle through the targets."""
    targets = demonstrators.layout(num_targets)
    clips = [demonstrators.human_reach(targets, n % num_targets, seed=1000 * num_targets + n) for n in range(count)]
    return targets, torch.stack([clip.z for clip in clips]), np.array([clip.final_goal for clip in clips])


@functools.cache
def exact_posterior(num_targets: int, count: int) -> torch.Tensor:
    targets, z, _ = clip_set(num_targets, count)
    return msp.exact(reaching.build(targets)).run({"z": z}).marginal("i")


@functools.cache
def smc_posterior(num_targets: int, count: int, particles: int, seed: int = 0, replicates: int = 1,
                  **options) -> torch.Tensor:
    """The filter's goal marginals ``(R B, T, K)``: ``replicates`` independent filters of every clip, as streams
    ``r B + b`` of one batched run."""
    targets, z, _ = clip_set(num_targets, count)
    z = z.repeat(replicates, 1, 1)
    return msp.compile(reaching.build(targets), particles=particles, seed=seed, **options).run({"z": z}).marginal("i")


def total_variation(posterior, exact) -> torch.Tensor:
    """Per-clip mean over frames of the TV distance ``(B,)``."""
    return 0.5 * (posterior.double() - exact.double()).abs().sum(-1).mean(-1)


def recognized(posterior, truth) -> np.ndarray:
    """Whether the 0.7-for-5-frames rule's first decision is the true goal, per clip ``(B,)``."""
    return np.array([r.winner == goal for r, goal in zip(msp.recognize(posterior, threshold=0.7, hold=5), truth)])


def three_sigma_bound(target: float, per_clip: torch.Tensor) -> float:
    return target + 3.0 * float(per_clip.std()) / math.sqrt(per_clip.numel())


def report(label: str, per_clip: torch.Tensor, hits=None) -> None:
    line = f"{label}: mean TV {float(per_clip.mean()):.4f} (clip sd {float(per_clip.std()):.4f})"
    print(line + ("" if hits is None else f", recognized {hits.mean():.1%} of {hits.size}"))


# -- fast: the default run ---------------------------------------------------------------------------

@pytest.mark.stat
@pytest.mark.parametrize("num_targets", LAYOUTS)
def test_bootstrap_2000_near_exact(num_targets):
    per_clip = total_variation(smc_posterior(num_targets, FAST_CLIPS, 2000, proposal="bootstrap"),
                               exact_posterior(num_targets, FAST_CLIPS))
    report(f"bootstrap 2000, {num_targets} targets", per_clip)
    assert float(per_clip.mean()) <= three_sigma_bound(0.08, per_clip)


@pytest.mark.stat
def test_uncorrected_proposal_is_caught():
    """Power: a sampler that widens the inverse model's noise to 2 sigma_i without the ``p/q`` correction.

    Proposing ``u ~ N(gain (g - x), (2 sigma_i)^2)`` and weighting by the observation alone
    is the bootstrap filter of a model with ``sigma_i`` doubled, so it is built as that.
    """
    targets, z, _ = clip_set(5, FAST_CLIPS)
    wrong = msp.compile(reaching.build(targets, sigma_i=0.6), particles=2000, seed=0, proposal="bootstrap")
    per_clip = total_variation(wrong.run({"z": z}).marginal("i"), exact_posterior(5, FAST_CLIPS))
    assert float(per_clip.mean()) > three_sigma_bound(0.08, per_clip)


@pytest.mark.stat
def test_recognition_rates_fast():
    hits_smc, hits_exact = [], []
    for num_targets in LAYOUTS:
        truth = clip_set(num_targets, FAST_CLIPS)[2]
        hits_smc.append(recognized(smc_posterior(num_targets, FAST_CLIPS, 2000, proposal="bootstrap"), truth))
        hits_exact.append(recognized(exact_posterior(num_targets, FAST_CLIPS), truth))
    smc, exact = np.concatenate(hits_smc), np.concatenate(hits_exact)
    print(f"recognized: bootstrap 2000 {smc.mean():.1%}, exact {exact.mean():.1%} of {smc.size} clips")
    assert smc.mean() >= 0.8 and exact.mean() >= 0.8


@pytest.mark.stat
def test_rao_blackwell_500_fast():
    per_clip = total_variation(smc_posterior(5, FAST_CLIPS, 500), exact_posterior(5, FAST_CLIPS))
    report("rao_blackwell 500, 5 targets", per_clip)
    assert float(per_clip.mean()) <= three_sigma_bound(0.015, per_clip)


# -- slow: the acceptance figures on 40 clips per layout -----------------------------------------------

# Independent bootstrap filters per clip in the slow acceptance test (see its docstring).
BOOTSTRAP_REPLICATES = 8


@pytest.mark.slow
@pytest.mark.stat
@pytest.mark.parametrize("num_targets", LAYOUTS)
def test_bootstrap_acceptance(num_targets):
    """Issue 2's figure: bootstrap at 2,000 particles, mean TV <= 0.08 and >= 80% recognized, on 40 clips.

    The bound is on the filter's expected TV, so the mean is taken over ``BOOTSTRAP_REPLICATES``
    independent filters of each clip. One filter per clip is not enough: at 2,000 particles a
    bootstrap filter loses the goal on about 1% of these clips (per-clip TV ~0.6), and each loss
    moves a 40-clip mean by ~0.015, so over 300 seeds the single-filter mean was 0.068 with
    sd 0.008 and exceeded 0.08 for 9.7% of seeds on the planned kernels, 6.7% on the per-node
    engine (the two engines agree: 200 seeds paired by clip differ by 0.0004 +- 0.0010).
    Eight filters cut the sd to 0.003: a false alarm ~1e-4, while a mean of 0.08 still fails
    half the time and 0.09 almost always.
    """
    truth = np.tile(clip_set(num_targets, FULL_CLIPS)[2], BOOTSTRAP_REPLICATES)
    posterior = smc_posterior(num_targets, FULL_CLIPS, 2000, proposal="bootstrap", replicates=BOOTSTRAP_REPLICATES)
    exact = exact_posterior(num_targets, FULL_CLIPS).repeat(BOOTSTRAP_REPLICATES, 1, 1)
    per_clip = total_variation(posterior, exact)
    hits, hits_exact = recognized(posterior, truth), recognized(exact, truth)
    report(f"bootstrap 2000, {num_targets} targets", per_clip, hits)
    print(f"exact, {num_targets} targets: recognized {hits_exact.mean():.1%}")
    assert float(per_clip.mean()) <= 0.08
    assert hits.mean() >= 0.8 and hits_exact.mean() >= 0.8


@pytest.mark.slow
@pytest.mark.stat
@pytest.mark.parametrize("num_targets, particles, target",
                         [(k, p, t) for k in LAYOUTS for p, t in ((500, 0.03), (2000, 0.015))])
def test_optimal_acceptance(num_targets, particles, target):
    per_clip = total_variation(smc_posterior(num_targets, FULL_CLIPS, particles, proposal="optimal"),
                               exact_posterior(num_targets, FULL_CLIPS))
    report(f"optimal {particles}, {num_targets} targets", per_clip)
    assert float(per_clip.mean()) <= target


@pytest.mark.slow
@pytest.mark.stat
def test_iid_optimal_proposal_converges():
    """``qmc=False``: the i.i.d. optimal proposal's error falls with particles (~1/sqrt(P): halves at 4x)."""
    exact = exact_posterior(5, FULL_CLIPS)
    small, large = (total_variation(smc_posterior(5, FULL_CLIPS, p, proposal="optimal", qmc=False), exact)
                    for p in (500, 2000))
    report("optimal i.i.d. 500, 5 targets", small)
    report("optimal i.i.d. 2000, 5 targets", large)
    assert float(large.mean()) < 0.75 * float(small.mean())


@pytest.mark.slow
@pytest.mark.stat
@pytest.mark.parametrize("num_targets", LAYOUTS)
def test_rao_blackwell_500_beats_optimal_2000(num_targets):
    exact = exact_posterior(num_targets, FULL_CLIPS)
    rao_blackwell = total_variation(smc_posterior(num_targets, FULL_CLIPS, 500, rao_blackwellize=True), exact)
    optimal = total_variation(smc_posterior(num_targets, FULL_CLIPS, 2000, proposal="optimal"), exact)
    report(f"rao_blackwell 500, {num_targets} targets", rao_blackwell)
    report(f"optimal 2000, {num_targets} targets", optimal)
    assert float(rao_blackwell.mean()) <= float(optimal.mean())
