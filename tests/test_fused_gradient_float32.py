"""The optimal proposal's gradient replay of a float32 run (the default dtype), checked directly.

A float32 run draws float32 particles and sums its evidence in float64; the optimal proposal's replay
(``inference/fused_gradient.py``) rebuilds that evidence from the run's records. (Rao-Blackwellised runs carry
their Kalman means in float64 whatever ``dtype`` says, ``fused_plan.plan_program``: a test below pins that, so
their replay is the float64 one ``tests/test_fused_gradient.py`` checks.) Checked for SQMC and i.i.d.:
the replay's value is the detached run's (to float32's relative round-off), and its per-stream gradients agree in
law with the per-node engine's float64 gradients (two-sample t over streams, independent seeds): a float32 run
differentiates the same estimator.
"""
from __future__ import annotations

import pytest
import torch
from test_fused_gradient import STREAMS, assert_same_law, attached, clip, flat_per_stream_gradients, switching

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine

METHODS = {"optimal_sqmc": {"proposal": "optimal"}, "optimal_iid": {"proposal": "optimal", "qmc": False}}


@pytest.mark.parametrize("method", sorted(METHODS))
def test_a_float32_run_replays_its_evidence_and_differentiates_the_same_estimator(method):
    options, z = METHODS[method], clip()
    data = {"z": z.expand(STREAMS, *z.shape)}
    net, leaves = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=64, seed=0, **options)
    assert isinstance(smc.engine, FusedEngine)
    result = smc.run(data)
    assert smc.engine.program.dtype == torch.float32
    assert result.log_evidence.dtype == torch.float64 and result.log_evidence.requires_grad
    detached = msp.compile(switching(), particles=64, seed=0, **options).run(data)
    torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=1e-6, atol=0)
    planned = flat_per_stream_gradients(result.log_evidence, leaves)
    assert bool(torch.isfinite(planned).all())
    net, leaves = attached(switching(), z.unsqueeze(0))
    reference = msp.compile_reference(net, particles=64, seed=1, dtype=torch.float64, **options).run(data)
    assert_same_law(planned, flat_per_stream_gradients(reference.log_evidence, leaves))


def test_a_rao_blackwellised_run_carries_float64_means_whatever_the_dtype():
    net, _ = attached(switching(), clip().unsqueeze(0))
    assert msp.compile(net, particles=8, rao_blackwellize=True).engine.program.dtype == torch.float64
