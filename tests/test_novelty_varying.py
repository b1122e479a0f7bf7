"""Novelty detection with a Gaussian block that varies across the goals, Rao-Blackwellised, on the planned kernels.

The reaching model with a gain and a noise scale per goal: the block's matrices differ across ``i``, so its
covariance is one per (stream, goal). Under a detector the block is planned ``per_particle``
(``compiler/novelty_plan.plan_novelty``): the belief reads each particle's covariance, and an injected particle's
Gaussian over the states becomes ``N_x`` itself (``fused_novelty.place_gaussians``), the per-node engine's rule
(``novelty._place_states``). Neither engine draws a number to place a Gaussian, and both thin and redraw alike,
so in float64 at one seed they give the same filter, injections included: held to 1e-9, the per-node engine
being the reference. The commit that planned it records the figure of injected particles that keep their
host's covariance instead of ``N_x``'s.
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
    planned, reference = msp.compile(net, **options), msp.compile(net, backend="generic", **options)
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


def test_the_optimal_proposal_with_a_varying_block_and_a_detector_stays_on_the_per_node_engine():
    smc = msp.compile(per_goal_reaching(), particles=50, novelty=novelty.KLNovelty(), proposal="optimal")
    assert isinstance(smc.engine, SMCEngine) and "per-node engine" in repr(smc)
