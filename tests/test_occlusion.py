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


def _autoregressive_observation_net():
    """``z_t = x_t + 0.3 z_{t-1} + noise``: an observed node read at ``[t-1]``, so a missing ``z_t`` must be drawn."""
    from motorsim_ppl import cpd
    from motorsim_ppl.graph import DBN, Discrete, Real

    net = DBN("ar_observation")
    net.node("i", Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("x", Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
             cpd=cpd.LinearGaussian([0.9], bias=np.array([[0.05], [-0.05]]), scale=0.1, given=["x[t-1]", "i"]))
    net.node("z", Real(1), init=cpd.Gaussian(0.2, given=["x"]),
             cpd=cpd.LinearGaussian([1.0, 0.3], scale=0.2, given=["x", "z[t-1]"]), observed=True)
    return net


@pytest.mark.stat
@pytest.mark.parametrize("qmc", [True, False], ids=["sqmc", "iid"])
def test_optimal_proposal_draws_a_missing_observation_that_the_next_slice_reads(qmc):
    """The missing ``z_t`` is drawn after resampling from ``p(z_t | x_t, z_{t-1})``, its ``z_{t-1}`` gathered along.

    No exact engine covers an observed node with a ``[t-1]`` parent, so the reference is a
    100,000-particle bootstrap filter (its own TV error is ~0.002 here); 8 replicate streams.
    """
    net = _autoregressive_observation_net()
    z = torch.as_tensor(msp.simulate(net, 25, seed=3)["z"]).clone()
    z[4], z[10:13] = float("nan"), float("nan")
    streams = z.unsqueeze(0).expand(8, -1, -1).contiguous()
    reference = msp.compile(net, particles=100_000, proposal="bootstrap", seed=99).run({"z": z}).marginal("i")
    result = msp.compile(net, particles=2000, proposal="optimal", qmc=qmc).run({"z": streams})
    tv = 0.5 * (result.marginal("i") - reference).abs().sum(-1).mean(-1)
    assert not bool(torch.isnan(result.marginal("i")).any())
    assert float(tv.mean()) < 0.03
