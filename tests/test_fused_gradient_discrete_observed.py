"""Parameters that require gradients with an observed discrete node, Rao-Blackwellised and optimal, planned.

A cue ``c_t ~ Table(p(c | i))`` of the reaching goal, its table and the controller's gain and noise fitted.
The Gaussian block replays the real nodes (``fused_gradient.replay``); the cue's density
``log p(c_t | i_t)`` at the run's goals comes from ``compiler/fused_replay.BootstrapReplay(discrete_only=True)``,
on the Table's attached probabilities. Checked: the replay is the run (1e-9, a missing cue frame included); the
per-stream gradients agree in law with the per-node engine's (two-sample t, independent seeds); with a static goal,
particles from the prior and never resampled, the Rao-Blackwellised gradient matches central finite differences of
the exact evidence (the Kalman bank). A replay that drops the cue's density is off the run by 5.0 nats
(Rao-Blackwellised; 5.4 optimal), off the per-node engine's law at |t| = 1474 (1317), and its gradient for the cue's
table is zero where the exact one is 1.2 (the other entries |t| = 31).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_fused_gradient import (
    K_SIGMA,
    STREAMS,
    assert_same_law,
    finite_difference_gradient,
    flat_per_stream_gradients,
    gradients_on_both_engines,
)
from test_learning import TARGETS, reaching_clips

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.learning import Objective, demonstrations
from motorsim_ppl.models import reaching


def cued(stay=0.95) -> msp.DBN:
    net = reaching.build(TARGETS, gain=msp.Param(1.0), sigma_i=msp.Param(0.3, positive=True), stay=stay)
    count = len(TARGETS)
    probs = np.full((count, count), 0.3 / (count - 1))
    np.fill_diagonal(probs, 0.7)
    net.node("cue", msp.Discrete(count), cpd=cpd.Table(msp.Param(probs), given=["i"]), observed=True)
    return net


def observations(frames=12) -> dict:
    """A clip reaching goal 0, with a cue of goal 0 in 70% of its frames (the others uniform), one frame missing."""
    z, _ = reaching_clips(1, frames=frames)
    noise = torch.Generator().manual_seed(7)
    cue = torch.where(torch.rand(frames, generator=noise) < 0.7, 0, torch.randint(len(TARGETS), (frames,),
                                                                                    generator=noise))
    cue[3] = -1
    return {"z": z[0], "cue": cue}


def attached(net, data):
    objective = Objective(net, demonstrations(net, data), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values()), objective


def flat_gradient(value, leaves):
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(value, leaves, retain_graph=True)])



def batched(data: dict, streams: int) -> dict:
    return {n: v.expand(streams, *v.shape) for n, v in data.items()}


@pytest.mark.parametrize("options", [{}, {"proposal": "optimal"}])
def test_the_replay_is_the_run(options):
    data = observations()
    net, leaves, _ = attached(cued(), data)
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, **options)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
    result = smc.run(batched(data, 4))
    detached = msp.compile(cued(), particles=64, seed=0, dtype=torch.float64, **options).run(batched(data, 4))
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = flat_gradient(result.log_evidence.sum(), leaves)
    assert bool(torch.isfinite(gradient).all()) and float(gradient.abs().max()) > 0


@pytest.mark.parametrize("options", [{}, {"proposal": "optimal"}])
def test_gradients_agree_in_law_with_the_per_node_engine(options):
    data = observations()
    planned, reference = gradients_on_both_engines(lambda: attached(cued(), data), batched(data, STREAMS), **options)
    assert_same_law(planned, reference, finite_only=True)


def test_rao_blackwellised_gradients_match_finite_differences_of_the_exact_evidence():
    data = observations(frames=5)
    net, leaves, objective = attached(cued(None), data)
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, rao_blackwellize=True, allocation="prior",
                      ess_threshold=0.0)
    assert isinstance(smc.engine, FusedEngine)
    gradients = flat_per_stream_gradients(smc.run(batched(data, STREAMS)).log_evidence, leaves)
    exact = finite_difference_gradient(objective, data)
    spread = gradients.std(0) / math.sqrt(STREAMS)
    assert bool((spread > 0).all()), spread   # (the cue's table among them: a gradient, random)
    sigmas = (gradients.mean(0) - exact).abs() / spread
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)
