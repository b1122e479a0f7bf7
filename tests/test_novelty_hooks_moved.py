"""Which particles a hook "moved" under the optimal proposal (``fused_hooks.moved_particles``).

``write_back_optimal`` draws at once the particles whose returned covariance is not their configuration's ``P'``
(an injected one's ``N_x``); the others are drawn after resampling, each offspring on its own. The criterion is
equality up to the round-off of the dtype the hook returned: a hook that hands back its Gaussians in float32 (one
written for float32 particles) moves only the particles it injected, so it runs the filter a float64 hook runs, to
float32 round-off of the injected covariances. Exact equality took all 200 particles of every stream for moved.
"""
from __future__ import annotations

import math
from dataclasses import replace

import torch
from test_fused_novelty import Counted

import motorsim_ppl as msp
from motorsim_ppl.inference import fused_hooks
from motorsim_ppl.models import demonstrators, reaching

HEAVY = dict(threshold=-math.inf, fraction=0.5, refractory=1, mass=0.5)   # half the particles, every other frame


class Float32Hook(Counted):
    """``Counted`` (the default ``apply``) returning its particles' covariances in float32."""

    def apply(self, *args, **kwargs):
        particles, log_weights, info = super().apply(*args, **kwargs)
        mean, cov = particles.gaussian
        return replace(particles, gaussian=(mean, cov.float())), log_weights, info


def run_both(qmc: bool):
    targets, clips = demonstrators.clip_set(3, 8, True, seed=31, frames=20)
    z = torch.stack([c.z for c in clips])
    results = []
    for detector in (Counted(**HEAVY), Float32Hook(**HEAVY)):
        smc = msp.compile(reaching.build(targets), seed=0, particles=200, proposal="optimal", qmc=qmc,
                          novelty=detector)
        results.append(smc.run({"z": z}))
    return results


def differences(ours, theirs) -> dict:
    return {"log_evidence": float((ours.log_evidence - theirs.log_evidence).abs().max()),
            "goal": float((ours.marginal("i") - theirs.marginal("i")).abs().max()),
            "x": float((ours.mean("x") - theirs.mean("x")).abs().max())}


def test_a_hook_returning_float32_covariances_moves_only_the_particles_it_injected():
    """Measured (SQMC / i.i.d.): log-evidence 1.5e-8 / 4.3e-8 apart, goal marginals 1.4e-8 / 7.0e-9, x means 1.5e-8
    (the injected covariances rounded to float32); with exact equality 0.73 / 0.93 nats, goal marginals 0.12 /
    0.15 apart."""
    for qmc in (True, False):
        ours, theirs = run_both(qmc)
        gaps = differences(ours, theirs)
        assert all(gap < 1e-5 for gap in gaps.values()), (qmc, gaps)


def test_the_comparison_catches_exact_equality(monkeypatch):
    """Power: the old criterion (exact equality in float64) moves every particle of the float32 hook."""
    def exact(cov, own):
        return ~(cov.double().cpu() == own).flatten(2).all(-1)

    monkeypatch.setattr(fused_hooks, "moved_particles", exact)
    ours, theirs = run_both(True)
    assert differences(ours, theirs)["log_evidence"] > 0.05
