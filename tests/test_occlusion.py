"""Occlusion (issue 8): human-like reaches with 30% of frames missing, default compile."""
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, reaching


def occlude(z, fraction, rng):
    z = z.clone()
    missing = rng.random(z.shape[0]) < fraction
    missing[0] = False
    z[torch.as_tensor(missing)] = float("nan")
    return z


def accuracy(num_clips, particles, fraction=0.3, num_targets=5, seed=0):
    rng = np.random.default_rng(seed)
    targets = demonstrators.layout(num_targets)
    net = reaching.build(targets)
    smc = msp.compile(net, particles=particles, seed=seed)
    exact = msp.exact(net)
    hits = {"smc": 0, "exact": 0}
    worst_tv = 0.0
    for _ in range(num_clips):
        goal = int(rng.integers(num_targets))
        clip = demonstrators.human_reach(targets, goal, seed=rng)
        z = occlude(clip.z, fraction, rng)
        smc_post = smc.run({"z": z}).marginal("i")
        exact_post = exact.run({"z": z}).marginal("i")
        assert not torch.isnan(smc_post).any()
        worst_tv = max(worst_tv, float(0.5 * (smc_post - exact_post).abs().sum(-1).max()))
        hits["smc"] += msp.recognize(smc_post).winner == goal
        hits["exact"] += msp.recognize(exact_post).winner == goal
    return hits["smc"] / num_clips, hits["exact"] / num_clips, worst_tv


def test_occluded_reaches_quick():
    smc, exact, worst = accuracy(num_clips=6, particles=1000)
    assert abs(smc - exact) <= 0.10 + 1e-9 or smc >= exact


@pytest.mark.slow
def test_occluded_reaches_acceptance():
    smc, exact, worst = accuracy(num_clips=60, particles=1000)
    print(f"\n30% occlusion, 60 clips: SMC accuracy {smc:.3f}, exact {exact:.3f}, worst per-frame TV {worst:.4f}")
    assert abs(smc - exact) <= 0.10
