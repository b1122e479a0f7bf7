"""``kernels="numba"`` with Params being fitted (``compiler/compile_jit.TorchForGradients``).

The replay that differentiates a run (``inference/fused_gradient.py``, ``compiler/fused_replay.py``) reads records
that the torch planned kernels make (each frame's normals, the discrete draws before resampling, the block's
configurations, the ancestors), so such a compile runs the torch kernels on the same plan: its log-evidence, its
gradient and its summaries are those of ``kernels="torch"`` at the same seed, bit for bit (the estimator the torch
kernels' gradient tests hold to the per-node engine and to finite differences: ``tests/test_fused_gradient*.py``).
A compile of the same network without gradients still runs numba's kernels. Run with the fallback engine seeded
``seed + 1`` instead, the gradients differ in every stream (3 of 3 comparisons fail).
"""
from __future__ import annotations

import pytest
import torch
from test_fused_gradient import attached, clip, flat_per_stream_gradients, switching
from test_learning import TARGETS

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.models import reaching

pytest.importorskip("numba")


@pytest.mark.parametrize("method, build, options", [
    ("bootstrap", switching, {"proposal": "bootstrap"}),
    ("bootstrap", switching, {"proposal": "bootstrap", "on_collapse": "continue"}),
    ("rao_blackwell", switching, {"rao_blackwellize": True}),
])
def test_numba_with_fitted_params_runs_the_torch_kernels_gradient(method, build, options):
    z = clip()
    observations = {"z": z.expand(3, *z.shape)}
    found = {}
    for kernels in ("torch", "numba"):
        net, leaves = attached(build(), z.unsqueeze(0))
        smc = msp.compile(net, particles=32, seed=3, dtype=torch.float64, kernels=kernels, **options)
        assert isinstance(smc.engine, FusedEngine) and smc.method == method and "per-node" not in repr(smc)
        result = smc.run(observations)
        found[kernels] = (result, flat_per_stream_gradients(result.log_evidence, leaves))
    (torch_run, torch_gradient), (numba_run, numba_gradient) = found["torch"], found["numba"]
    assert type(smc.engine).__name__ == "TorchForGradients"
    assert "kernels='numba' (torch kernels: Params being fitted" in repr(smc)
    assert bool(torch.isfinite(numba_gradient).all()) and bool((numba_gradient != 0).any())
    assert torch.equal(numba_gradient, torch_gradient)
    assert torch.equal(numba_run.log_evidence.detach(), torch_run.log_evidence.detach())
    for name, marginal in torch_run.marginals.items():
        assert torch.equal(numba_run.marginals[name], marginal), name


def test_numba_without_gradients_still_runs_the_numba_kernels():
    smc = msp.compile(reaching.build(TARGETS, stay=0.95), particles=32, proposal="bootstrap", kernels="numba")
    assert type(smc.engine).__name__ == "JitBootstrap" and "torch kernels" not in repr(smc)
