"""Detectors that override the per-node hooks ``apply()`` / ``belief()``, Rao-Blackwellised on the planned kernels.

Such hooks read and return a Gaussian per particle (``smc.Particles.gaussian``). Under such a detector the
compile stage plans the Rao-Blackwellised blocks ``per_particle`` (``novelty_plan.carry_per_particle``; a
block shared by the configurations gets its matrices stacked per configuration), and ``fused_hooks.py`` views
the buffers' latent real rows and per-particle covariances as the particles' Gaussians and writes back what the
hook returns. The hooks then run the per-node engine's own code on the same numbers, so in float64 at one seed
the two engines give the same filter, injections included: held to 1e-9 on feints, for a shared block (the
reaching model) and one varying with the goal. The commit that planned it records the figure of a write-back
that drops the returned covariances.
"""
from __future__ import annotations

import pytest
import torch
from test_fused_novelty import Counted, Wary
from test_novelty_varying import FORCED, assert_same_filter, feints, per_goal_reaching

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import reaching

DETECTORS = {"belief": lambda: Wary(), "apply": lambda: Counted(threshold=0.3, refractory=3),
             "forced": lambda: Counted(**FORCED)}


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("detector", sorted(DETECTORS))
@pytest.mark.parametrize("build", [reaching.build, per_goal_reaching], ids=["shared", "per-goal"])
def test_hooks_give_the_per_node_engines_filter(build, detector):
    targets, z = feints(4)
    options = dict(particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    planned = msp.compile(build(targets), novelty=DETECTORS[detector](), **options)
    reference = msp.compile_reference(build(targets), novelty=DETECTORS[detector](), **options)
    assert isinstance(planned.engine, FusedEngine) and "per-node" not in repr(planned), repr(planned)
    assert planned.engine.novelty_plan.hooks and planned.engine.novelty_plan.per_particle
    assert isinstance(reference.engine, SMCEngine)
    result, expected = planned.run({"z": z}), reference.run({"z": z})
    assert int(result.diagnostics.injected.sum()) > 0
    assert_same_filter(result, expected)


def test_online_steps_give_the_bits_of_a_run():
    targets, z = feints(2)
    smc = msp.compile(reaching.build(targets), particles=100, seed=3, rao_blackwellize=True, novelty=Counted(**FORCED))
    state = smc.init()
    for t in range(z.shape[1]):
        state = smc.step(state, {"z": z[:, t]})
    assert torch.equal(state.log_evidence, smc.run({"z": z}).log_evidence)
