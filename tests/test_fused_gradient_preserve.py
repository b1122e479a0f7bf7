"""Parameters that require gradients with ``preserve=``, planned (``fused_gradient.preserved_log_weights``).

``resampling.preserving`` gives each offspring the weight ``m_k / c_k`` of its label (normalised); the per-node
engine differentiates that through the label masses ``m_k`` (the counts are integers). The replay recomputes it from
the replayed weights, the recorded labels and ancestors. Checked, for the bootstrap, optimal and Rao-Blackwellised
filters with the goal preserved: the replay is the run (1e-9), and the per-stream gradients agree in law with the
per-node engine's (two-sample t, independent seeds). A replay that resets preserved offspring to ``1 / P`` is off the
run by 0.039 / 0.009 nats (bootstrap / Rao-Blackwellised); one that keeps the run's weights without their gradient
through the masses is off the per-node engine's law at |t| = 5.6 Rao-Blackwellised (bootstrap and optimal: |t| < 2,
the masses' part of their gradient is small next to its spread).
"""
from __future__ import annotations

import pytest
import torch
from test_fused_gradient import (
    assert_same_law,
    attached,
    clip,
    gradients_on_both_engines,
    switching,
)

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine

METHODS = [{"proposal": "bootstrap"}, {"proposal": "optimal", "qmc": False}, {"rao_blackwellize": True}]


@pytest.mark.parametrize("options", METHODS)
def test_the_replay_is_the_run(options):
    z = clip()
    net, leaves = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, preserve="i", **options)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc)
    result = smc.run({"z": z.expand(4, *z.shape)})
    assert bool(result.resampled_trace.any())
    detached = msp.compile(switching(), particles=64, seed=0, dtype=torch.float64, preserve="i", **options).run(
        {"z": z.expand(4, *z.shape)})
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = torch.autograd.grad(result.log_evidence.sum(), leaves)
    assert all(bool(torch.isfinite(g).all()) and float(g.abs()) > 0 for g in gradient)


@pytest.mark.parametrize("options, streams", [(METHODS[0], 64), (METHODS[1], 24), (METHODS[2], 24)])
def test_gradients_agree_in_law_with_the_per_node_engine(options, streams):
    z = clip()
    planned, reference = gradients_on_both_engines(
        lambda: attached(switching(), z.unsqueeze(0)), {"z": z.expand(streams, *z.shape)}, preserve="i", **options)
    assert_same_law(planned, reference)
