"""The IMM filter (approximate) for switching linear-Gaussian models."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.compiler.exact import configuration_transition
from motorsim_ppl.compiler.imm_bank_engine import IMMBank
from motorsim_ppl.inference.imm import IMMApproximate, mix_modes
from motorsim_ppl.models import demonstrators, reaching


def _switching_reach(targets, frames=30, seed=0, missing=0.2):
    clip = demonstrators.human_reach(targets, 0, frames=frames, seed=seed, switch_to=len(targets) - 1,
                                     switch_at=0.4, duration=0.9)
    z = clip.z.double().clone()
    z[torch.tensor(np.random.default_rng(seed).random(frames) < missing)] = math.nan
    return z


def test_exact_refuses_sticky_and_points_to_the_imm_filter():
    net = reaching.build(demonstrators.layout(3), stay=0.95)
    with pytest.raises(msp.ModelError, match="'i'.*Sticky.*approximate=True"):
        msp.exact(net)
    engine = msp.exact(net, approximate=True)
    assert isinstance(engine, (IMMApproximate, IMMBank)) and engine.method == "imm_approximate" and engine.approximate


def test_models_with_an_exact_engine_keep_it_when_approximation_is_allowed():
    assert msp.exact(reaching.build(demonstrators.layout(2)), approximate=True).method == "kalman_bank"


def test_stay_one_equals_the_kalman_bank():
    targets = demonstrators.layout(4)
    z = _switching_reach(targets, frames=40)
    bank = msp.exact(reaching.build(targets)).run({"z": z})
    imm = msp.exact(reaching.build(targets, stay=1.0), approximate=True).run({"z": z})
    torch.testing.assert_close(imm.marginal("i"), bank.marginal("i"), rtol=0, atol=1e-10)
    torch.testing.assert_close(imm.mean("x"), bank.mean("x"), rtol=0, atol=1e-10)
    assert abs(float(imm.log_evidence - bank.log_evidence)) < 1e-8


def test_transition_over_configurations_is_stochastic():
    net = reaching.build(demonstrators.layout(3), stay=0.9, context_prior=[0.5, 0.5],
                         action_prior=[[0.6, 0.3, 0.1], [0.1, 0.3, 0.6]])
    engine = msp.exact(net, approximate=True)
    transition = engine.log_transition.exp()
    assert transition.shape == (6, 6)
    torch.testing.assert_close(transition.sum(-1), torch.ones(6, dtype=torch.float64))
    values = engine.plan.configurations if isinstance(engine, IMMBank) else engine.program.allocation.values
    # The context persists: no mass between configurations of different contexts.
    different = values["c"].unsqueeze(1) != values["c"].unsqueeze(0)
    assert float(transition[different].abs().max()) == 0.0
    assert torch.equal(configuration_transition(net, ["c", "i"], values), engine.log_transition)


def test_mixing_preserves_moments_and_keeps_covariances_symmetric():
    generator = torch.Generator().manual_seed(0)
    log_weights = torch.log_softmax(torch.randn(2, 3, dtype=torch.float64, generator=generator), -1)
    mean = torch.randn(2, 3, 4, dtype=torch.float64, generator=generator)
    root = torch.randn(2, 3, 4, 4, dtype=torch.float64, generator=generator)
    cov = root @ root.transpose(-1, -2) + 0.1 * torch.eye(4, dtype=torch.float64)
    log_transition = torch.log_softmax(torch.randn(3, 3, dtype=torch.float64, generator=generator), -1)
    log_predicted, mixed_mean, mixed_cov = mix_modes(log_weights, mean, cov, log_transition)
    # The predicted mixture over modes has the same overall mean as the input mixture.
    weights, predicted = log_weights.exp(), log_predicted.exp()
    torch.testing.assert_close((predicted.unsqueeze(-1) * mixed_mean).sum(1), (weights.unsqueeze(-1) * mean).sum(1))
    assert torch.equal(mixed_cov, mixed_cov.transpose(-1, -2))
    assert bool((torch.linalg.eigvalsh(mixed_cov) > 0).all())


def enumerated_switching_filter(z: np.ndarray, targets: np.ndarray, stay: float, gain=1.0, sigma_i=0.3,
                                sigma_f=0.005, sigma_o=0.01, sigma_0=0.02, dt=0.04):
    """The exact filter of the switching reaching model: one Kalman filter per goal *sequence* (K^T of them).

    ``x_t = F x_{t-1} + dt gain g_{k_t} + w`` with ``F = 1 - dt gain`` and isotropic noise, so the
    covariance is the same scalar for every sequence and only the means differ. Returns
    ``p(k_t | z_0:t)`` ``(T, K)`` and ``log p(z_0:T-1)``; NaN frames predict only.
    """
    frames, num = len(z), len(targets)
    sequences = np.array(list(itertools.product(range(num), repeat=frames)))
    transition = stay * np.eye(num) + (1 - stay) / num
    log_weights = np.full(len(sequences), -math.log(num))
    mean, variance = np.zeros((len(sequences), 2)), sigma_0**2
    posterior, log_evidence = [], 0.0
    for t in range(frames):
        if t > 0:
            log_weights += np.log(transition[sequences[:, t - 1], sequences[:, t]])
            mean = (1 - dt * gain) * mean + dt * gain * targets[sequences[:, t]]
            variance = (1 - dt * gain) ** 2 * variance + dt**2 * sigma_i**2 + sigma_f**2
        if not np.isnan(z[t]).any():
            total = variance + sigma_o**2
            residual = z[t] - mean
            log_weights += -0.5 * ((residual**2).sum(-1) / total + 2 * math.log(2 * math.pi * total))
            mean = mean + variance / total * residual
            variance = variance * sigma_o**2 / total
        top = log_weights.max()
        log_evidence = top + math.log(np.exp(log_weights - top).sum())
        weights = np.exp(log_weights - log_evidence)
        posterior.append(np.bincount(sequences[:, t], weights=weights, minlength=num))
    return np.array(posterior), log_evidence


@pytest.mark.parametrize("stay", [0.9, 0.97])
def test_imm_is_close_to_exact_enumeration_of_goal_sequences(stay):
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, frames=12, seed=1, switch_to=1, switch_at=0.3, duration=0.5)
    z = clip.z.double().numpy().copy()
    z[[3, 8]] = np.nan
    posterior, log_evidence = enumerated_switching_filter(z, targets, stay)
    imm = msp.exact(reaching.build(targets, stay=stay), approximate=True).run({"z": torch.tensor(z)})
    # Approximate, not exact: the merge error is small but far above round-off.
    assert np.abs(imm.marginal("i").numpy() - posterior).max() < 0.01
    assert abs(float(imm.log_evidence) - log_evidence) < 0.05
    wrong = msp.exact(reaching.build(targets, stay=0.5), approximate=True).run({"z": torch.tensor(z)})
    assert np.abs(wrong.marginal("i").numpy() - posterior).max() > 0.05


def _smc_reference(particles: int, frames: int, replicates: int):
    """Replicate Rao-Blackwellised SMC streams on one switching reach (reaching.build(..., stay=0.95))."""
    targets = demonstrators.layout(3)
    z = _switching_reach(targets, frames=frames)
    smc = msp.compile(reaching.build(targets, stay=0.95), particles=particles, rao_blackwellize=True,
                      dtype=torch.float64, seed=3).run({"z": z.expand(replicates, -1, -1)})
    return targets, z, smc


def _imm_versus_smc(reference, stay_of_imm: float):
    """Mean TV of the IMM to the SMC replicate streams, the replicates' own spread, and log-evidence figures.

    If the IMM were exact, E TV(IMM, SMC) would be about E TV(SMC_r, SMC_s) / sqrt(2):
    the replicate spread is the Monte Carlo floor the comparison is measured against.
    """
    targets, z, smc = reference
    imm = msp.exact(reaching.build(targets, stay=stay_of_imm), approximate=True).run({"z": z})
    replicate = smc.marginal("i")                                                   # (R, T, K)
    replicates = replicate.shape[0]
    to_imm = 0.5 * (replicate - imm.marginal("i")).abs().sum(-1).mean()
    pairs = 0.5 * (replicate.unsqueeze(0) - replicate.unsqueeze(1)).abs().sum(-1).mean(-1)
    between = pairs.sum() / (replicates * (replicates - 1))
    log_error = float(imm.log_evidence - smc.log_evidence.mean())
    log_standard_error = float(smc.log_evidence.std() / math.sqrt(replicates))
    return float(to_imm), float(between), log_error, log_standard_error


# The IMM's merge error is allowed 0.01 of TV on top of twice the Monte Carlo floor, and
# 0.01 nats of log-evidence per frame (the merge error accumulates) on top of 4 standard
# errors of the SMC mean; measured: 0.004 nats per frame on a 50-frame switching reach.
MERGE_ALLOWANCE, LOG_ALLOWANCE_PER_FRAME = 0.01, 0.01


@pytest.fixture(scope="module")
def smc_reference():
    return _smc_reference(particles=300, frames=25, replicates=4)


@pytest.mark.stat
def test_imm_is_close_to_smc(smc_reference):
    to_imm, between, log_error, log_standard_error = _imm_versus_smc(smc_reference, 0.95)
    assert to_imm < 2 * between + MERGE_ALLOWANCE
    assert abs(log_error) < 4 * log_standard_error + LOG_ALLOWANCE_PER_FRAME * 25


@pytest.mark.stat
def test_the_imm_check_catches_a_wrong_switching_rate(smc_reference):
    to_imm, between, _, _ = _imm_versus_smc(smc_reference, 0.5)
    assert to_imm > 2 * between + MERGE_ALLOWANCE


@pytest.mark.slow
@pytest.mark.stat
def test_imm_is_close_to_smc_with_many_particles():
    reference = _smc_reference(particles=10000, frames=50, replicates=4)
    to_imm, between, log_error, log_standard_error = _imm_versus_smc(reference, 0.95)
    assert to_imm < 2 * between + MERGE_ALLOWANCE
    assert abs(log_error) < 4 * log_standard_error + LOG_ALLOWANCE_PER_FRAME * 50


def test_the_batched_imm_equals_the_program_imm():
    """The numpy IMM on the bank's maps against the Rao-Blackwellised-program IMM (independent code)."""
    from motorsim_ppl.compiler.exact import imm_approximate

    targets = demonstrators.layout(3)
    net = reaching.build(targets, stay=0.9, context_prior=[0.5, 0.5],
                         action_prior=[[0.6, 0.3, 0.1], [0.1, 0.3, 0.6]])
    z = torch.stack([_switching_reach(targets, frames=30, seed=s, missing=0.1 * s) for s in (1, 2)])
    fast, slow = imm_approximate(net), imm_approximate(net, batched=False)
    assert isinstance(fast, IMMBank) and isinstance(slow, IMMApproximate)
    a, b = fast.run({"z": z}), slow.run({"z": z})
    for name in ("i", "c"):
        torch.testing.assert_close(a.marginal(name), b.marginal(name), rtol=0, atol=1e-10)
    torch.testing.assert_close(a.mean("x"), b.mean("x"), rtol=0, atol=1e-10)
    torch.testing.assert_close(a.cov("x"), b.cov("x"), rtol=0, atol=1e-12)
    torch.testing.assert_close(a.log_evidence, b.log_evidence, rtol=0, atol=1e-8)
