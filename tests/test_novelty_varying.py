"""Novelty detection with a Gaussian block that varies across the goals, Rao-Blackwellised, on the planned kernels.

The reaching model with a gain and a noise scale per goal: the block's matrices differ across ``i``, so its
covariance is one per (stream, goal). Under a detector the block is planned ``per_particle``
(``compiler/novelty_plan.plan_novelty``): the belief reads each particle's covariance, and an injected particle's
Gaussian over the states becomes ``N_x`` itself (``fused_novelty.place_gaussians``), the per-node engine's rule
(``novelty._place_states``). Neither engine draws a number to place a Gaussian, and both thin and redraw alike,
so in float64 at one seed they give the same filter, injections included: held to 1e-9, the per-node engine
being the reference. The commit that planned it records the figure of injected particles that keep their
host's covariance instead of ``N_x``'s. With the optimal proposal (``fused_novelty.draw_injected``) an injected
particle is drawn from its Gaussian at once and the draw after resampling leaves it alone: the same law, other
numbers, so it is held to the per-node engine within Monte Carlo error.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.inference import novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import demonstrators, reaching

FORCED = dict(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.05)   # injects at frames 0, 5, 10, ...


def per_goal_reaching(targets=None):
    return reaching.build(demonstrators.layout(3) if targets is None else targets, gain=np.array([0.8, 1.0, 1.4]),
                          sigma_i=np.array([0.2, 0.3, 0.45]))


def feints(count: int):
    targets, clips = demonstrators.clip_set(3, count, True, seed=31, frames=30)
    return targets, torch.stack([c.z for c in clips]).double()


def both_engines(net, detector, particles=200):
    options = dict(particles=particles, seed=0, rao_blackwellize=True, dtype=torch.float64, novelty=detector)
    planned, reference = msp.compile(net, **options), msp.compile_reference(net, **options)
    assert isinstance(planned.engine, FusedEngine) and "per-node" not in repr(planned), repr(planned)
    assert isinstance(reference.engine, SMCEngine)
    assert planned.engine.novelty_plan.per_particle
    return planned, reference


def assert_same_filter(result, expected) -> None:
    torch.testing.assert_close(result.log_evidence, expected.log_evidence, rtol=0, atol=1e-9)
    torch.testing.assert_close(result.marginal("i"), expected.marginal("i"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("x"), expected.mean("x"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("x"), expected.cov("x"), rtol=0, atol=1e-9)
    assert torch.equal(result.diagnostics.injected, expected.diagnostics.injected)
    scores, reference = result.extras["novelty_score"], expected.extras["novelty_score"]
    assert torch.equal(scores.isnan(), reference.isnan())
    torch.testing.assert_close(scores.nan_to_num(), reference.nan_to_num(), rtol=1e-9, atol=1e-9)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_forced_injections_give_the_per_node_engines_filter():
    """A detector forced to fire every 5th frame, the injected component given mass 0.05, on four feints."""
    targets, z = feints(4)
    z[:, 8] = math.nan   # a missing frame: no verdict there
    planned, reference = both_engines(per_goal_reaching(targets), novelty.KLNovelty(**FORCED))
    result, expected = planned.run({"z": z}), reference.run({"z": z})
    assert int(result.diagnostics.injected.sum()) == 4 * 6
    assert_same_filter(result, expected)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_calibrated_detector_fires_where_the_per_node_engine_does():
    targets, z = feints(8)
    planned, reference = both_engines(per_goal_reaching(targets), novelty.KLNovelty())
    result, expected = planned.run({"z": z}), reference.run({"z": z})
    assert int(result.diagnostics.injected.sum()) > 0
    assert_same_filter(result, expected)


def test_online_steps_give_the_bits_of_a_run():
    targets, z = feints(2)
    planned, _ = both_engines(per_goal_reaching(targets), novelty.KLNovelty(**FORCED), particles=100)
    state = planned.init()
    for t in range(z.shape[1]):
        state = planned.step(state, {"z": z[:, t]})
    assert torch.equal(state.log_evidence, planned.run({"z": z}).log_evidence)


# -- the optimal proposal: injected particles drawn at once, in law the per-node engine's ---------------------------
def per_stream(result, clips):
    """Per-stream statistics ``(B,)``: log-evidence, mean p(final goal) over the last 10 frames, injections."""
    final = torch.tensor([c.final_goal for c in clips])
    marginal = result.marginal("i")
    last = marginal[:, -10:].gather(2, final.view(-1, 1, 1).expand(-1, 10, 1))[..., 0].mean(1)
    return {"log_evidence": result.log_evidence.double(), "final_goal": last.double(),
            "injections": result.diagnostics.injected.double().sum(-1),
            "mean_x": result.mean("x").double().sum((1, 2))}


def optimal_engines_agree(detector, qmc: bool, count=48, sigmas=4.0) -> dict:
    """Planned and per-node engines on the same feints; per statistic, the paired difference across streams within
    ``sigmas`` standard errors of its own spread (Monte Carlo and clip variability)."""
    targets, clips = demonstrators.clip_set(3, count, True, seed=31, frames=40)
    z = torch.stack([c.z for c in clips])
    net = per_goal_reaching(targets)
    options = dict(particles=200, proposal="optimal", qmc=qmc, novelty=detector)
    planned = msp.compile(net, seed=0, **options)
    reference = msp.compile_reference(net, seed=1, **options)
    assert isinstance(planned.engine, FusedEngine) and "per-node" not in repr(planned), repr(planned)
    assert planned.engine.novelty_plan.blocks is not None and isinstance(reference.engine, SMCEngine)
    ours, theirs = per_stream(planned.run({"z": z}), clips), per_stream(reference.run({"z": z}), clips)
    report = {}
    for name in ours:
        difference = ours[name] - theirs[name]
        error = float(difference.std()) / math.sqrt(count)
        report[name] = (float(difference.mean()), error, float(ours[name].mean()))
        assert abs(float(difference.mean())) <= sigmas * max(error, 1e-12), (name, report)
    return report


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("qmc", [True, False])
def test_the_optimal_proposal_injects_in_law_as_the_per_node_engine(qmc):
    """A detector forced to replace half the particles every other frame with mass 0.5 (so the injection law
    weighs in every statistic: at mass 0.05 neither deliberate break below was seen), and the calibrated
    KLNovelty, on 48 feints. Power: dropping ``sum w P'`` from the injected ``N_x`` puts the log-evidence 6.4
    standard errors off (SQMC and i.i.d.); leaving the injected particles in their configuration, so the draw
    after resampling adds ``N(0, P')`` a second time, 4.9 (SQMC) and 4.7 (i.i.d., the mean of ``x``)."""
    heavy = optimal_engines_agree(novelty.KLNovelty(threshold=-math.inf, fraction=0.5, refractory=1, mass=0.5), qmc)
    assert heavy["injections"][2] == 20
    calibrated = optimal_engines_agree(novelty.KLNovelty(), qmc)
    assert calibrated["injections"][2] > 0.5


@pytest.mark.parametrize("qmc", [True, False])
def test_an_injection_keeps_each_particles_hosts_configuration(qmc, monkeypatch):
    """The optimal proposal with a varying block: after ``fused_novelty.inject`` a kept particle is in its host's
    configuration, an injected one in the zero-covariance configuration past the block's. (``block_configs`` may view
    the discrete buffer the injection gathers by the hosts: gathering it again gave a kept particle its host's host's
    configuration, so the draw after resampling used another goal's ``P'``; the replay's finite differences,
    ``tests/test_fused_gradient_novelty_block.py``, were 0.08 off through the noise scales.)"""
    from motorsim_ppl.inference import fused_novelty

    seen = []
    inject = fused_novelty.inject

    def recording(plan, buffers, means, log_weights, weights, fire, count, mass, generator, **options):
        before = buffers.block_configs.clone()
        hosts = inject(plan, buffers, means, log_weights, weights, fire, count, mass, generator, **options)
        seen.append((before, hosts, buffers.block_configs.clone(), fire.clone(), count,
                     buffers.posterior.posterior.shape[1] - 1))
        return hosts

    monkeypatch.setattr(fused_novelty, "inject", recording)
    targets, clips = demonstrators.clip_set(3, 4, True, seed=31, frames=20)
    smc = msp.compile(per_goal_reaching(targets), particles=64, seed=0, proposal="optimal", qmc=qmc,
                      novelty=novelty.KLNovelty(**FORCED))
    smc.run({"z": torch.stack([c.z for c in clips])})
    assert len(seen) >= 3
    for before, hosts, after, fire, count, zero in seen:
        kept = hosts.shape[1] - count
        assert torch.equal(after[:, :kept], torch.gather(before, 1, hosts)[:, :kept])
        assert bool((after[fire, kept:] == zero).all())
