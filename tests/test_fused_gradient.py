"""Parameters that require gradients on the planned Rao-Blackwellised kernels (``inference/fused_gradient.py``).

``msp.fit(engine="smc")`` differentiates ``log Z_hat`` with the random numbers and the resampling indices held
fixed. The planned engine runs detached, records each particle's block configuration and the ancestors, and
replays the evidence in torch. Checked here: the replay is the run (same value to 1e-9); its per-stream
gradients agree in law with the per-node engine's (a two-sample t-test over streams, independent seeds) and
with central finite differences of the exact evidence (the Kalman bank: a static goal, particles drawn from
the prior so the estimate is random); and ``msp.fit(engine="smc")`` runs on it. A replay that forgets to
gather the Kalman means at resampling fails the first two checks (see the report of issue 13).
"""
from __future__ import annotations

import math

import pytest
import torch
from test_learning import TARGETS, reaching_clips

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.learning import Objective, demonstrations
from motorsim_ppl.models import reaching

K_SIGMA = 4.0
STREAMS = 24


def switching(**values):
    return reaching.build(TARGETS, gain=msp.Param(values.get("gain", 1.0)),
                          sigma_i=msp.Param(values.get("sigma_i", 0.3), positive=True), stay=0.95)


def static(**values):
    return reaching.build(TARGETS, gain=msp.Param(values.get("gain", 1.0)),
                          sigma_i=msp.Param(values.get("sigma_i", 0.3), positive=True))


def attached(net, z):
    """``(network at theta, theta leaves)``: the network ``msp.fit`` differentiates, at its initial values."""
    objective = Objective(net, demonstrations(net, {"z": z}), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values())


def per_stream_gradients(log_evidence: torch.Tensor, leaves: list) -> torch.Tensor:
    """``(B, parameters)``: the gradient of each stream's log-evidence."""
    rows = [torch.stack(torch.autograd.grad(log_evidence[b], leaves, retain_graph=True))
            for b in range(log_evidence.shape[0])]
    return torch.stack(rows)


def two_sample_sigmas(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a.mean(0) - b.mean(0)).abs() / (a.var(0) / a.shape[0] + b.var(0) / b.shape[0]).sqrt()


def clip(frames=12):
    z, _ = reaching_clips(1, frames=frames)
    return z[0]


def flat_per_stream_gradients(log_evidence: torch.Tensor, leaves: list) -> torch.Tensor:
    """``(B, entries)``: the gradient of each stream's log-evidence, every leaf flattened (leaves of any shape)."""
    return torch.stack([torch.cat([g.reshape(-1) for g in torch.autograd.grad(log_evidence[b], leaves,
                                                                              retain_graph=True)])
                        for b in range(log_evidence.shape[0])])


def gradients_on_both_engines(attach, observations: dict, **options) -> tuple:
    """Per-stream gradients ``(B, parameters)`` of the log-evidence on the planned kernels (seed 0) and on the per-node
    engine (``msp.compile_reference``, seed 1), 64 particles, float64, each engine checked to be the one that ran.
    ``attach()`` -> ``(net, leaves, ...)``: a fresh network per engine, its Params' leaves."""
    found = []
    for build, engine, seed in ((msp.compile, FusedEngine, 0), (msp.compile_reference, SMCEngine, 1)):
        net, leaves = attach()[:2]
        smc = build(net, particles=64, seed=seed, dtype=torch.float64, **options)
        assert isinstance(smc.engine, engine)
        found.append(flat_per_stream_gradients(smc.run(observations).log_evidence, leaves))
    return tuple(found)


def assert_same_law(planned: torch.Tensor, reference: torch.Tensor, finite_only: bool = False) -> None:
    """The two engines' mean gradients within ``K_SIGMA`` two-sample standard errors in every parameter
    (``finite_only``: over the parameters where the error is finite; a table's structural entries have zero
    gradient on both engines)."""
    sigmas = two_sample_sigmas(planned, reference)
    if finite_only:
        sigmas = sigmas[torch.isfinite(sigmas)]
    assert bool((sigmas < K_SIGMA).all()), (sigmas, planned.mean(0), reference.mean(0))


def test_fitted_params_run_planned_and_the_replay_is_the_run():
    z = clip()
    net, leaves = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc) and smc.method == "rao_blackwell"
    result = smc.run({"z": z.expand(4, *z.shape)})
    assert result.log_evidence.requires_grad
    detached = msp.compile(switching(), particles=64, seed=0, dtype=torch.float64).run({"z": z.expand(4, *z.shape)})
    torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
    gradient = torch.autograd.grad(result.log_evidence.sum(), leaves)
    assert all(bool(torch.isfinite(g).all()) and float(g.abs()) > 0 for g in gradient)
    with pytest.raises(msp.ModelError, match="differentiate whole runs"):
        smc.step(smc.init(), {"z": z[0]})


def test_on_collapse_continue_runs_planned():
    # (Was: stays on the per-node engine. A collapsed stream's replay: tests/test_fused_gradient_collapse.py.)
    z = clip()
    net, _ = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=16, dtype=torch.float64, on_collapse="continue")
    assert isinstance(smc.engine, FusedEngine) and smc.method == "rao_blackwell"


def test_gradients_agree_in_law_with_the_per_node_engine():
    z = clip()
    planned, reference = gradients_on_both_engines(
        lambda: attached(switching(), z.unsqueeze(0)), {"z": z.expand(STREAMS, *z.shape)})
    assert_same_law(planned, reference)


def exact_gradient(z: torch.Tensor, step: float = 1e-5) -> torch.Tensor:
    """Central finite differences of the exact log-evidence in the unconstrained parameters (``msp.fit``'s)."""
    objective = Objective(static(), demonstrations(static(), {"z": z.unsqueeze(0)}), "exact")
    theta = objective.initial()
    out = []
    for name in theta:
        values = []
        for h in (step, -step):
            moved = {**theta, name: theta[name] + h}
            values.append(float(msp.exact(objective.network(moved)).run({"z": z}).log_evidence))
        out.append((values[0] - values[1]) / (2 * step))
    return torch.tensor(out, dtype=torch.float64)


def finite_difference_gradient(objective, clip: dict, step: float = 1e-5) -> torch.Tensor:
    """Central finite differences of ``msp.exact``'s log-evidence on ``clip`` in every entry of every unconstrained
    parameter of ``objective`` (``msp.fit``'s), flattened in the order ``objective.initial()`` gives them."""
    theta, out = objective.initial(), []
    for name in theta:
        for index in range(theta[name].numel()):
            values = []
            for h in (step, -step):
                moved = theta[name].clone().reshape(-1)
                moved[index] += h
                network = objective.network({**theta, name: moved.reshape(theta[name].shape)})
                values.append(float(msp.exact(network).run(clip).log_evidence))
            out.append((values[0] - values[1]) / (2 * step))
    return torch.tensor(out, dtype=torch.float64)


def test_gradients_match_finite_differences_of_the_exact_evidence():
    """A static goal: the Kalman bank is exact. Particles drawn from the goal prior (``allocation="prior"``) make
    the estimate random (5 frames: the goal still uncertain); never resampled (``ess_threshold=0``), the pathwise
    gradient of ``log Z_hat`` is consistent for that of ``log Z``, and its per-stream mean sits within Monte Carlo
    error of the exact gradient. (Resampling with its indices held fixed drops the terms through the weights
    before it: both engines then sit 0.25% off the exact gradient, at 200 and at 1,000 particles alike; the
    bias ``learning/fit.py`` describes.)"""
    z = clip(frames=5)
    net, leaves = attached(static(), z.unsqueeze(0))
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, rao_blackwellize=True, allocation="prior",
                      ess_threshold=0.0)
    assert isinstance(smc.engine, FusedEngine) and smc.method == "rao_blackwell"
    gradients = per_stream_gradients(smc.run({"z": z.expand(STREAMS, *z.shape)}).log_evidence, leaves)
    exact = exact_gradient(z)
    sigmas = (gradients.mean(0) - exact).abs() / (gradients.std(0) / math.sqrt(STREAMS))
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)


def test_fit_with_the_smc_engine_runs_planned_and_moves_towards_the_truth():
    """``reaching_clips`` come from gain 1.6, sigma_i 0.2; the fit starts at 1.0, 0.3 (``test_learning.py``'s case):
    20 Adam steps on the planned engine's gradient move both towards the truth and raise the evidence."""
    z, _ = reaching_clips(4, frames=12)
    net, _ = attached(switching(), z)
    assert isinstance(msp.compile(net, particles=64, dtype=torch.float64).engine, FusedEngine)
    fit = msp.fit(switching(), {"z": z}, steps=20, particles=64, lr=0.05)
    assert fit.engine == "smc" and bool(torch.isfinite(fit.history).all())
    assert float(fit.params["u.gain"]) > 1.3 and abs(float(fit.params["u.scale"]) - 0.2) < 0.05, fit.params
    assert fit.history[fit.best_step] > fit.history[0] + 5.0
