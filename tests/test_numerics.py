"""Numerics over long streams: covariances stay symmetric positive-definite,
log-evidence accumulates in float64."""
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import reaching


def long_stream(frames, seed=0):
    rng = np.random.default_rng(seed)
    # A slow random walk of the hand, observed with noise: nothing the model generated.
    path = np.cumsum(rng.normal(0, 0.004, size=(frames, 2)), 0)
    return torch.tensor(path + rng.normal(0, 0.01, size=path.shape), dtype=torch.float32)


def check_covariances(cov):
    assert torch.isfinite(cov).all()
    assert torch.allclose(cov, cov.transpose(-1, -2), atol=1e-12)
    assert torch.linalg.eigvalsh(cov).min() > 0


@pytest.mark.parametrize("frames", [2000, pytest.param(10000, marks=pytest.mark.slow)])
def test_rao_blackwell_covariances_stay_positive_definite(frames):
    net = reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3], [0.0, 0.4]]))
    smc = msp.compile(net, particles=16, seed=0, dtype=torch.float32, rao_blackwellize=True)
    assert smc.method == "rao_blackwell"
    z = long_stream(frames)
    state = smc.init()
    for t in range(frames):
        state = smc.step(state, {"z": z[t]})
        if t % 500 == 499:
            check_covariances(state.block_cov)    # the block's covariance, one per stream (shared by particles)
    check_covariances(state.block_cov)
    per_node = msp.compile_reference(net, particles=16, seed=0, rao_blackwellize=True)
    state = per_node.init()
    for t in range(200):
        state = per_node.step(state, {"z": z[t]})
    check_covariances(state.particles.gaussian[1])
    assert state.log_evidence.dtype == torch.float64
    assert torch.isfinite(state.log_evidence).all()


def test_log_evidence_is_float64_for_float32_values(hmm):
    result = msp.compile(hmm, particles=50, seed=0, dtype=torch.float32).run({"o": torch.tensor([0, 1, 1, 0])})
    assert result.log_evidence.dtype == torch.float64
    assert result.log_evidence_increments.dtype == torch.float64
