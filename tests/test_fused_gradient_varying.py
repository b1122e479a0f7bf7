"""Parameters that require gradients in a Gaussian block whose matrices differ across configurations, planned.

The reaching model with one controller gain per goal (``Attractor`` gain ``(K,)``, a Param): the block varies.
Rao-Blackwellised over a static goal the engine carries one covariance per configuration, over a switching goal one
per particle; the optimal proposal draws each particle from its configuration's posterior. The replay
(``fused_gradient.moments``) runs every particle's configuration's algebra on its own carried covariance,
the same numbers. Checked: the replay is the run (1e-9); per-stream gradients agree in law with the per-node
engine's (two-sample t, independent seeds); with a static goal, particles from the prior and never resampled, the
Rao-Blackwellised gradient matches central finite differences of the exact evidence (the Kalman bank). A replay
that reads configuration 0's matrices for every particle is off the run by 0.69 / 1.1 / 1.2 nats (the cases in
order), off the per-node engine's law at |t| = 8.8 / 43.5, and off the finite differences at |t| = inf.
"""
from __future__ import annotations

import math

import pytest
import torch
from test_fused_gradient import (
    K_SIGMA,
    STREAMS,
    assert_same_law,
    clip,
    finite_difference_gradient,
    flat_per_stream_gradients,
    gradients_on_both_engines,
)
from test_learning import TARGETS

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.learning import Objective, demonstrations
from motorsim_ppl.models import reaching

CASES = [({"rao_blackwellize": True}, None), ({"rao_blackwellize": True}, 0.95), ({"proposal": "optimal"}, 0.95)]


def per_goal(stay=0.95) -> msp.DBN:
    return reaching.build(TARGETS, gain=msp.Param([1.0, 1.4]), sigma_i=msp.Param(0.3, positive=True), stay=stay)


def attached(net, z):
    objective = Objective(net, demonstrations(net, {"z": z.unsqueeze(0)}), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values()), objective


def flat_gradient(value, leaves):
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(value, leaves, retain_graph=True)])



@pytest.mark.parametrize("options, stay", CASES)
def test_the_replay_is_the_run(options, stay):
    z = clip()
    net, leaves, _ = attached(per_goal(stay), z)
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, **options)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
    block = smc.engine.program.step.block
    assert block.varies or block.per_particle
    result = smc.run({"z": z.expand(4, *z.shape)})
    detached = msp.compile(per_goal(stay), particles=64, seed=0, dtype=torch.float64, **options).run(
        {"z": z.expand(4, *z.shape)})
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = flat_gradient(result.log_evidence.sum(), leaves)
    assert bool(torch.isfinite(gradient).all()) and float(gradient.abs().min()) > 0


@pytest.mark.parametrize("options, stay", CASES[1:])
def test_gradients_agree_in_law_with_the_per_node_engine(options, stay):
    z = clip()
    planned, reference = gradients_on_both_engines(
        lambda: attached(per_goal(stay), z), {"z": z.expand(STREAMS, *z.shape)}, **options)
    assert_same_law(planned, reference)


def test_rao_blackwellised_static_goal_matches_finite_differences_of_the_exact_evidence():
    z = clip(frames=5)
    net, leaves, objective = attached(per_goal(None), z)
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, rao_blackwellize=True, allocation="prior",
                      ess_threshold=0.0)
    assert isinstance(smc.engine, FusedEngine) and smc.engine.program.step.block.varies
    gradients = flat_per_stream_gradients(smc.run({"z": z.expand(STREAMS, *z.shape)}).log_evidence, leaves)
    exact = finite_difference_gradient(objective, {"z": z})
    sigmas = (gradients.mean(0) - exact).abs() / (gradients.std(0) / math.sqrt(STREAMS))
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)
