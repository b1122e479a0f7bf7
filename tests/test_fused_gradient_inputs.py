"""Parameters that require gradients with an input node, Rao-Blackwellised and optimal, on the planned kernels.

The block reads a real input at ``[t]`` and at ``[t-1]`` (``tests/test_block_inputs.py``'s network, its weights
and noise fitted Params). ``fused_gradient.replay`` puts the inputs where the engine has them: this frame's value in
the rows ``FusedEngine.with_inputs`` writes, the last frame's in the input's own slot. Without a discrete latent the
Rao-Blackwellised filter is the Kalman filter, so its replayed evidence and gradient are ``msp.exact``'s (autograd
through the Kalman filter with known inputs) to round-off; the optimal proposal's gradients agree with the per-node
engine's in law (two-sample t over streams, independent seeds) and, never resampled, with the exact gradient within
Monte Carlo error.
A replay that leaves the input rows zero is off the exact evidence by 100 nats and off the per-node engine's law at
|t| = 187.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from test_fused_gradient import K_SIGMA, assert_same_law, gradients_on_both_engines

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.learning import Objective, demonstrations

STREAMS = 24


def both_lags_net() -> msp.DBN:
    """``x_t = A x_{t-1} + B u_t + C u_{t-1} + N(0, s^2 I)``, ``y_t = x_t + N(0, r^2 I)``; ``B``, ``s``, ``r``
    fitted."""
    net = msp.DBN("input-at-both-lags")
    net.node("u", msp.Real(2), input=True)
    now = msp.Param(np.array([[1.0, 0.0], [0.3, -0.5]]))
    late = np.array([[0.0, 0.8], [-0.6, 0.0]])
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([now], np.zeros(2), 1.0, given=["u"]),
             cpd=cpd.LinearGaussian([np.array([[0.9, 0.1], [0.0, 0.95]]), now, late], np.zeros(2),
                                    msp.Param(0.15, positive=True), given=["x[t-1]", "u", "u[t-1]"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(msp.Param(0.3, positive=True), given=["x"]), observed=True)
    return net


def clip() -> dict:
    u = torch.tensor(np.random.default_rng(4).normal(size=(15, 2)))
    y = msp.simulate(both_lags_net(), frames=15, seed=5, dtype=torch.float64, inputs={"u": u})["y"].clone()
    y[6, 0] = math.nan
    return {"y": y, "u": u}


def attached(observations: dict):
    objective = Objective(both_lags_net(), demonstrations(both_lags_net(), observations), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values())


def flat_gradient(value: torch.Tensor, leaves: list) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(value, leaves, retain_graph=True)])


def per_stream_gradients(log_evidence: torch.Tensor, leaves: list) -> torch.Tensor:
    """``(B, parameters)``: the gradient of each stream's log-evidence, every leaf flattened."""
    return torch.stack([flat_gradient(log_evidence[b], leaves) for b in range(log_evidence.shape[0])])


def batched(observations: dict, streams: int) -> dict:
    return {n: v.expand(streams, *v.shape) for n, v in observations.items()}


def test_rao_blackwellised_evidence_and_gradient_are_the_kalman_filters():
    observations = clip()
    net, leaves = attached(observations)
    smc = msp.compile(net, particles=8, seed=0, rao_blackwellize=True, dtype=torch.float64)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
    result = smc.run(observations)
    exact_net, exact_leaves = attached(observations)
    exact = msp.exact(exact_net).run(observations)
    assert abs(float(result.log_evidence.detach()) - float(exact.log_evidence.detach())) < 1e-9
    gradient = flat_gradient(result.log_evidence.sum(), leaves)
    expected = flat_gradient(exact.log_evidence.sum(), exact_leaves)
    assert float(expected.abs().min()) > 1e-3
    torch.testing.assert_close(gradient, expected, rtol=1e-7, atol=1e-9)


def test_optimal_gradients_agree_in_law_with_the_per_node_engine():
    observations = clip()
    planned, reference = gradients_on_both_engines(
        lambda: attached(observations), batched(observations, STREAMS), proposal="optimal")
    assert_same_law(planned, reference)


def test_optimal_gradients_never_resampled_match_the_exact_gradient():
    """Never resampled (``ess_threshold=0``), the pathwise gradient of ``log Z_hat`` is consistent for that of
    ``log Z`` (with resampling its indices held fixed drop terms: the bias ``learning/fit.py`` describes)."""
    observations = clip()
    net, leaves = attached(observations)
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, proposal="optimal", ess_threshold=0.0)
    assert isinstance(smc.engine, FusedEngine)
    gradients = per_stream_gradients(smc.run(batched(observations, STREAMS)).log_evidence, leaves)
    exact_net, exact_leaves = attached(observations)
    exact = flat_gradient(msp.exact(exact_net).run(observations).log_evidence.sum(), exact_leaves)
    sigmas = (gradients.mean(0) - exact).abs() / (gradients.std(0) / math.sqrt(STREAMS))
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)
