"""Detectors that override the per-node hooks ``apply()`` / ``belief()``, with the optimal proposal on the planned
kernels.

The per-node engine's optimal proposal hands the hooks each particle's posterior Gaussian before its draw, and
draws every particle from the Gaussian the hooks return after resampling. The planned engine stacks the blocks per
configuration (``novelty_plan.plan_novelty``), views the buffers' posterior means and each particle's
configuration's ``P'`` as those Gaussians (``fused_hooks.buffer_particles``), and writes back what the hook returns
(``fused_hooks.write_back_optimal``): a particle whose covariance is still its configuration's is drawn after
resampling as usual; one whose covariance the hook changed (an injected one's ``N_x``) is drawn from its Gaussian at
once and put in a zero configuration that draw leaves alone. Each particle's law is the per-node engine's, the
numbers are others: the paired difference over 48 feints must lie within 4 standard errors.
"""
from __future__ import annotations

import math

import pytest
import torch
from test_fused_novelty import Counted, Wary
from test_novelty_varying import per_goal_reaching, per_stream

import motorsim_ppl as msp
from motorsim_ppl.inference import fused_hooks
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import demonstrators, reaching

HEAVY = dict(threshold=-math.inf, fraction=0.5, refractory=1, mass=0.5)   # half the particles, every other frame
BUILDS = {"shared": reaching.build, "per-goal": per_goal_reaching}


def test_hooked_detectors_with_the_optimal_proposal_choose_the_planned_kernels():
    net = reaching.build(demonstrators.layout(3))
    for detector in (Wary(), Counted(threshold=0.3, refractory=3)):
        for qmc in (True, False):
            smc = msp.compile(net, particles=50, proposal="optimal", qmc=qmc, novelty=detector)
            assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
            plan = smc.engine.novelty_plan
            assert plan.hooks and plan.optimal and plan.blocks is not None and plan.blocks[1].varies


def hooked_engines_agree(build, detector, qmc: bool, count=48, sigmas=4.0) -> dict:
    """Planned and per-node engines, optimal proposal, on the same feints; per statistic the paired difference
    across streams within ``sigmas`` standard errors of its own spread (Monte Carlo and clip variability)."""
    targets, clips = demonstrators.clip_set(3, count, True, seed=31, frames=40)
    z = torch.stack([c.z for c in clips])
    options = dict(particles=200, proposal="optimal", qmc=qmc)
    planned = msp.compile(build(targets), seed=0, novelty=detector(), **options)
    reference = msp.compile_reference(build(targets), seed=1, novelty=detector(), **options)
    assert isinstance(planned.engine, FusedEngine) and planned.engine.novelty_plan.hooks
    assert isinstance(reference.engine, SMCEngine)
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
@pytest.mark.parametrize("build,qmc", [("shared", True), ("per-goal", False)])
def test_hooked_detectors_with_the_optimal_proposal_match_the_per_node_engine(build, qmc):
    """``Counted`` (its own ``apply``) forced to replace half the particles every other frame with mass 0.5 (the
    injection law in every statistic), and ``Wary`` (its own ``belief``) at its threshold. Measured (shared SQMC,
    per-goal i.i.d.), in standard errors: Counted -0.90 / -1.01 log-evidence, -1.41 / 1.10 final goal, -0.16 /
    -1.49 mean of x; Wary 0.56 / 0.22, 0.32 / 1.05, -0.63 / 1.77 injections."""
    heavy = hooked_engines_agree(BUILDS[build], lambda: Counted(**HEAVY), qmc)
    assert heavy["injections"][2] == 20
    wary = hooked_engines_agree(BUILDS[build], Wary, qmc)
    assert wary["injections"][2] > 0.3


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_comparison_catches_moved_particles_left_undrawn(monkeypatch):
    """Power: a write-back that does not draw the particles whose covariance the hook changed (an injected one
    keeps ``N_x``'s mean with no spread, as a point in a zero configuration) puts the log-evidence 7.8 standard
    errors off (shared, SQMC; 6.1 to 8.0 over both blocks and both resamplers)."""
    monkeypatch.setattr(fused_hooks, "sample_gaussian", lambda mean, cov, generator: mean)
    with pytest.raises(AssertionError, match="log_evidence"):
        hooked_engines_agree(reaching.build, lambda: Counted(**HEAVY), True)
