"""Parameters that require gradients on the planned optimal-proposal kernels (``fused_gradient.replay``).

The per-node engine differentiates the optimal proposal pathwise: a particle is weighed by its predictive
``log p(z_t | k, x_{t-1})``, resampled by indices held fixed (weights reset to ``1 / P``), and its block drawn as
``x_t = m' + L eps`` after resampling. The planned engine runs detached, records the configurations, the
ancestors and the rows read at ``[t-1]`` after each draw; the replay recomputes the block's algebra in torch on its
attached matrices and writes each draw again as ``m'[a] + L eps`` with ``eps`` recovered from the run. Checked here:
the replay is the run (1e-9, SQMC and i.i.d. draws, missing frames); its per-stream gradients agree in law with
the per-node engine's and with central finite differences of the exact evidence. A replay that skips the
ancestors' gather of the posterior means still gives the run's value (the draw is recovered from it) but is off the
per-node engine's law at |t| = 8.6 (sigma_i).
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


@pytest.mark.parametrize("qmc", [None, False])
def test_optimal_with_fitted_params_runs_planned_and_the_replay_is_the_run(qmc):
    z = clip().clone()
    z[4] = math.nan
    z[6, 1] = math.nan
    net, leaves = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal="optimal", qmc=qmc)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc) and smc.method == "optimal"
    result = smc.run({"z": z.expand(4, *z.shape)})
    assert result.log_evidence.requires_grad
    detached = msp.compile(switching(), particles=64, seed=0, dtype=torch.float64, proposal="optimal",
                           qmc=qmc).run({"z": z.expand(4, *z.shape)})
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = torch.autograd.grad(result.log_evidence.sum(), leaves)
    assert all(bool(torch.isfinite(g).all()) and float(g.abs()) > 0 for g in gradient)
    with pytest.raises(msp.ModelError, match="differentiate whole runs"):
        smc.step(smc.init(), {"z": z[0]})


def test_optimal_with_on_collapse_continue_runs_planned():
    # (Was: stays on the per-node engine. A collapsed stream's replay: tests/test_fused_gradient_collapse.py.)
    z = clip()
    net, _ = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=16, dtype=torch.float64, proposal="optimal", on_collapse="continue")
    assert isinstance(smc.engine, FusedEngine) and smc.method == "optimal"


def test_optimal_gradients_agree_in_law_with_the_per_node_engine():
    z = clip()
    planned, reference = gradients_on_both_engines(
        lambda: attached(switching(), z.unsqueeze(0)), {"z": z.expand(STREAMS, *z.shape)}, proposal="optimal")
    assert_same_law(planned, reference)


def test_optimal_gradients_match_finite_differences_of_the_exact_evidence():
    """A static goal (the Kalman bank is exact), particles from the prior, never resampled (``ess_threshold=0``)."""
    z = clip(frames=5)
    net, leaves = attached(static(), z.unsqueeze(0))
    smc = msp.compile(net, particles=200, seed=0, dtype=torch.float64, proposal="optimal", allocation="prior",
                      ess_threshold=0.0)
    assert isinstance(smc.engine, FusedEngine) and smc.method == "optimal"
    gradients = per_stream_gradients(smc.run({"z": z.expand(STREAMS, *z.shape)}).log_evidence, leaves)
    exact = exact_gradient(z)
    sigmas = (gradients.mean(0) - exact).abs() / (gradients.std(0) / math.sqrt(STREAMS))
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients.mean(0), exact)
