"""Parameters that require gradients on the planned bootstrap kernels (``compiler/fused_replay.py``).

The per-node engine differentiates the bootstrap filter pathwise: each real latent is ``mean + scale * eps``
with ``eps`` its normals, discrete draws carry no gradient, resampling gathers by indices held fixed and resets
the weights to ``1 / P``. The planned engine runs detached and records each real latent's normals, each discrete
latent's values and the ancestors; ``inference/fused_gradient.replay_slices`` rebuilds the evidence from them on
the CPDs' attached tensors. Checked here: the replay is the run (1e-9); its per-stream gradients agree in law with
the per-node engine's (two-sample t over streams, independent seeds) and with central finite differences of the
exact evidence (the Kalman bank: a static goal, particles from the prior, never resampled). A replay that skips
the ancestors' gather is off the run by 51 nats and off the per-node engine's law at |t| = 6.4; one that drops the
pathwise terms through the ``[t-1]`` values, at |t| = 22.
"""
from __future__ import annotations

import math

import pytest
import torch
from test_fused_gradient import (
    K_SIGMA,
    STREAMS,
    assert_same_law,
    attached,
    clip,
    exact_gradient,
    gradients_on_both_engines,
    per_stream_gradients,
    static,
    switching,
)

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine


def test_bootstrap_with_fitted_params_runs_planned_and_the_replay_is_the_run():
    z = clip()
    net, leaves = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal="bootstrap")
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc) and smc.method == "bootstrap"
    result = smc.run({"z": z.expand(4, *z.shape)})
    assert result.log_evidence.requires_grad
    detached = msp.compile(switching(), particles=64, seed=0, dtype=torch.float64, proposal="bootstrap").run(
        {"z": z.expand(4, *z.shape)})
    torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = torch.autograd.grad(result.log_evidence.sum(), leaves)
    assert all(bool(torch.isfinite(g).all()) and float(g.abs()) > 0 for g in gradient)
    with pytest.raises(msp.ModelError, match="differentiate whole runs"):
        smc.step(smc.init(), {"z": z[0]})


def test_bootstrap_replay_follows_missing_frames_and_sqmc():
    """Missing coordinates and frames (no evidence, no resampling) and SQMC (Hilbert-ordered particles, moved by
    quasi-random normals): the replay is still the run."""
    z = clip().clone()
    z[3] = math.nan
    z[5, 0] = math.nan
    for options in ({}, {"qmc": True}, {"resampling": "multinomial"}):
        net, leaves = attached(switching(), z.unsqueeze(0))
        smc = msp.compile(net, particles=32, seed=2, dtype=torch.float64, proposal="bootstrap", **options)
        assert isinstance(smc.engine, FusedEngine), options
        result = smc.run({"z": z.expand(3, *z.shape)})
        detached = msp.compile(switching(), particles=32, seed=2, dtype=torch.float64, proposal="bootstrap",
                               **options).run({"z": z.expand(3, *z.shape)})
        torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
        assert all(bool(torch.isfinite(g).all()) for g in torch.autograd.grad(result.log_evidence.sum(), leaves))


def test_bootstrap_with_on_collapse_continue_runs_planned():
    # (on_collapse="continue" was: stays on the per-node engine. A collapsed stream's replay:
    # tests/test_fused_gradient_collapse.py. kernels="numba" was refused here; it runs the torch kernels now:
    # tests/test_jit_gradient.py.)
    z = clip()
    net, _ = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=16, dtype=torch.float64, proposal="bootstrap", on_collapse="continue")
    assert isinstance(smc.engine, FusedEngine) and smc.method == "bootstrap"


LAW_STREAMS = 64   # (the bootstrap's gradients are noisier than the Rao-Blackwellised filter's: 24 streams see a
#                  skipped gather at |t| = 3.3 only)


def test_bootstrap_gradients_agree_in_law_with_the_per_node_engine():
    z = clip()
    planned, reference = gradients_on_both_engines(
        lambda: attached(switching(), z.unsqueeze(0)), {"z": z.expand(LAW_STREAMS, *z.shape)}, proposal="bootstrap")
    assert_same_law(planned, reference)


def test_bootstrap_gradients_match_finite_differences_of_the_exact_evidence():
    """A static goal (the Kalman bank is exact), particles from the prior, never resampled (``ess_threshold=0``):
    the pathwise gradient of ``log Z_hat`` is consistent for that of ``log Z``."""
    z = clip(frames=5)
    net, leaves = attached(static(), z.unsqueeze(0))
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, proposal="bootstrap", allocation="prior",
                      ess_threshold=0.0)
    assert isinstance(smc.engine, FusedEngine) and smc.method == "bootstrap"
    gradients = per_stream_gradients(smc.run({"z": z.expand(STREAMS, *z.shape)}).log_evidence, leaves)
    exact = exact_gradient(z)
    sigmas = (gradients.mean(0) - exact).abs() / (gradients.std(0) / math.sqrt(STREAMS))
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)
