"""The gradient replay at the edges the run already handles (``inference/fused_gradient.py``).

* A Rao-Blackwellised block whose observation nothing random reaches (``y_t = k_{t-1}``, ``k`` known exactly): the
  run floors ``chol(S)``'s diagonal at ``fused_block.DIAGONAL_FLOOR``; the replay factors ``S`` with the same
  width (it raised ``LinAlgError``). Its gradient is held to central finite differences of ``msp.exact``.
* The optimal proposal's draw of a zero-noise carried row (``p_t = p_{t-1} + 0.1 v_{t-1}``): the run factors the
  carried posterior with a relative jitter at the PD edge (``GaussianBlock.carried_factor``); so does the replay
  (it raised ``LinAlgError``).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from test_block_singular import known_offset_net

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine


def integrator_net(scale):
    """A mode-driven velocity ``v`` and a position ``p_t = p_{t-1} + 0.1 v_{t-1}`` with zero noise, seen as ``z``."""
    net = msp.DBN("zero-noise-position")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("v", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([0.9 * np.ones((1, 1))], np.array([[0.1], [-0.1]]), 0.2, given=["v[t-1]", "m"]))
    net.node("p", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([np.ones((1, 1)), 0.1 * np.ones((1, 1))], np.zeros(1), 0.0,
                                    given=["p[t-1]", "v[t-1]"]))
    net.node("z", msp.Real(1), init=cpd.Gaussian(scale, given=["p"]), cpd=cpd.Gaussian(scale, given=["p"]),
             observed=True)
    return net


def fitted(value=0.3):
    return torch.tensor(value, dtype=torch.float64, requires_grad=True)


@pytest.mark.parametrize("singular", [True, False])
def test_a_singular_block_observation_differentiates_as_the_exact_evidence(singular):
    simulated = msp.simulate(known_offset_net(0.3), frames=8, seed=1, dtype=torch.float64)
    observations = {name: simulated[name] for name in ("y", "w")}
    scale = fitted()
    smc = msp.compile(known_offset_net(scale, singular), particles=50, seed=0, rao_blackwellize=True,
                      dtype=torch.float64)
    assert isinstance(smc.engine, FusedEngine)
    result = smc.run(observations)
    (gradient,) = torch.autograd.grad(result.log_evidence, scale)

    def exact(value):
        return float(msp.exact(known_offset_net(value, singular)).run(observations).log_evidence)

    step = 1e-5
    difference = (exact(0.3 + step) - exact(0.3 - step)) / (2 * step)
    # static mode, 25 particles per value, never resampled: the filter is the Kalman bank
    assert abs(float(result.log_evidence.detach()) - exact(0.3)) < 1e-9 * abs(exact(0.3))
    assert abs(float(gradient) - difference) < 1e-6 * abs(difference)


@pytest.mark.parametrize("qmc", [None, False])
def test_the_optimal_replay_draws_a_zero_noise_carried_row_as_the_run(qmc):
    z = msp.simulate(integrator_net(0.3), frames=10, seed=1, dtype=torch.float64)["z"]
    scale = fitted()
    result = msp.compile(integrator_net(scale), particles=50, seed=0, proposal="optimal", dtype=torch.float64,
                         qmc=qmc).run({"z": z})
    run = msp.compile(integrator_net(0.3), particles=50, seed=0, proposal="optimal", dtype=torch.float64,
                      qmc=qmc).run({"z": z})
    torch.testing.assert_close(result.log_evidence_increments.detach(), run.log_evidence_increments, rtol=0,
                               atol=1e-9)
    (gradient,) = torch.autograd.grad(result.log_evidence, scale)
    assert bool(torch.isfinite(gradient)) and float(gradient.abs()) > 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_preserved_weights_keep_their_gradient_when_the_run_is_float32(dtype):
    """``preserved_log_weights`` takes the run's weights (without gradient) only where they are not ``m_k / c_k``
    (preserving's uniform fallback); a float32 run's ``m_k / c_k`` rounds at ~1e-7, and is still ``m_k / c_k``."""
    from motorsim_ppl.inference.fused_gradient import preserved_log_weights

    generator = torch.Generator().manual_seed(0)
    log_weights = torch.randn(3, 8, dtype=torch.float64, generator=generator).requires_grad_()
    labels = torch.randint(0, 3, (3, 8), generator=generator)
    ancestors = torch.sort(torch.randint(0, 8, (3, 8), generator=generator), -1).values
    offspring = torch.gather(labels, 1, ancestors)   # m_k / c_k of each offspring's label, normalised
    mass = torch.stack([(torch.softmax(log_weights.detach(), -1) * (labels == k)).sum(-1) for k in range(3)], -1)
    counts = torch.stack([(offspring == k).sum(-1) for k in range(3)], -1).double()
    log_new = torch.log(torch.gather(mass, 1, offspring) / torch.gather(counts, 1, offspring))
    run = (log_new - torch.logsumexp(log_new, -1, keepdim=True)).to(dtype)
    weights = preserved_log_weights(log_weights, ancestors, labels, run)
    assert weights.requires_grad
    (gradient,) = torch.autograd.grad(weights[:, 0].sum(), log_weights)
    assert float(gradient.abs().sum()) > 0
    fallback = torch.full((3, 8), -float(np.log(8)), dtype=dtype)   # a uniform run: taken as it is, no gradient
    taken = preserved_log_weights(log_weights, ancestors, labels, fallback)
    assert torch.equal(taken.detach(), fallback.double())
    assert float(torch.autograd.grad(taken[:, 0].sum(), log_weights)[0].abs().sum()) == 0.0
