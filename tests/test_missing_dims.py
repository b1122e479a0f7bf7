"""Per-dimension missing data: a frame with some coordinates NaN conditions on the others.

The exact engines are held against an independent numpy Kalman bank (and IMM)
whose observation matrix keeps only the present rows; SMC against the exact
answer within its Monte Carlo error (fixed seed, k-sigma over independent streams).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.models import demonstrators, reaching

PARAMS = dict(gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, sigma_0=0.02, dt=0.04)


def _goal_dynamics(target, p):
    """``x_t = F x_{t-1} + b + N(0, q I)`` with ``u`` integrated out (Attractor into Kinematic)."""
    dim = len(target)
    factor = 1.0 - p["dt"] * p["gain"]
    return factor * np.eye(dim), p["dt"] * p["gain"] * np.asarray(target), (p["dt"] * p["sigma_i"]) ** 2 + p[
        "sigma_f"] ** 2


def _masked_update(mean, cov, z, r):
    """One Kalman update on the present rows of ``z`` (NaN rows dropped): ``(mean, cov, log-likelihood)``."""
    rows = ~np.isnan(z)
    if not rows.any():
        return mean, cov, 0.0
    H = np.eye(len(z))[rows]
    S = H @ cov @ H.T + r * np.eye(rows.sum())
    residual = z[rows] - H @ mean
    gain = cov @ H.T @ np.linalg.inv(S)
    _, log_det = np.linalg.slogdet(S)
    log_likelihood = -0.5 * (residual @ np.linalg.solve(S, residual) + log_det + rows.sum() * math.log(2 * math.pi))
    new_cov = cov - gain @ H @ cov
    return mean + gain @ residual, 0.5 * (new_cov + new_cov.T), log_likelihood


def numpy_bank(targets, z, p, x0):
    """Independent Kalman bank, one filter per goal: ``(log-evidence, p(i_t | z_0:t) (T, K))``."""
    num, frames = len(targets), len(z)
    dim = z.shape[1]
    log_weights = np.full(num, -math.log(num))
    marginals = np.zeros((frames, num))
    means = [np.asarray(x0, float).copy() for _ in range(num)]
    covs = [p["sigma_0"] ** 2 * np.eye(dim) for _ in range(num)]
    for t in range(frames):
        for k in range(num):
            if t:
                F, b, q = _goal_dynamics(targets[k], p)
                means[k], covs[k] = F @ means[k] + b, F @ covs[k] @ F.T + q * np.eye(dim)
            means[k], covs[k], log_likelihood = _masked_update(means[k], covs[k], z[t], p["sigma_o"] ** 2)
            log_weights[k] += log_likelihood
        marginals[t] = np.exp(log_weights - np.logaddexp.reduce(log_weights))
    return float(np.logaddexp.reduce(log_weights)), marginals


def numpy_imm(targets, z, p, x0, stay):
    """Independent IMM (Blom & Bar-Shalom 1988) with masked rows: ``(log-evidence, p(i_t | z_0:t))``."""
    num, frames, dim = len(targets), len(z), z.shape[1]
    transition = np.full((num, num), (1 - stay) / num) + stay * np.eye(num)
    weights = np.full(num, 1.0 / num)
    means = np.tile(np.asarray(x0, float), (num, 1))
    covs = np.tile(p["sigma_0"] ** 2 * np.eye(dim), (num, 1, 1))
    log_evidence, marginals = 0.0, np.zeros((frames, num))
    for t in range(frames):
        if t:
            predicted = weights @ transition
            mix = weights[:, None] * transition / predicted[None, :]
            mixed_means = mix.T @ means
            mixed_covs = np.stack([sum(mix[i, j] * (covs[i] + np.outer(means[i] - mixed_means[j],
                                                                       means[i] - mixed_means[j]))
                                       for i in range(num)) for j in range(num)])
            for j in range(num):
                F, b, q = _goal_dynamics(targets[j], p)
                means[j] = F @ mixed_means[j] + b
                covs[j] = F @ mixed_covs[j] @ F.T + q * np.eye(dim)
        else:
            predicted = weights
        log_likelihoods = np.zeros(num)
        for j in range(num):
            means[j], covs[j], log_likelihoods[j] = _masked_update(means[j], covs[j], z[t], p["sigma_o"] ** 2)
        joint = np.log(predicted) + log_likelihoods
        log_normaliser = np.logaddexp.reduce(joint)
        log_evidence += log_normaliser
        weights = np.exp(joint - log_normaliser)
        marginals[t] = weights
    return log_evidence, marginals


def reach_with_missing_coordinates(seed, fraction=0.3, goal=1, frames=30, targets=None):
    """A human-like reach with ``fraction`` of its coordinates (not frames) NaN."""
    targets = demonstrators.layout(3) if targets is None else targets
    clip = demonstrators.human_reach(targets, goal, frames=frames, seed=seed)
    z = clip.z.double().numpy().copy()
    rng = np.random.default_rng(seed + 100)
    z[rng.random(z.shape) < fraction] = np.nan
    return targets, z


def test_exact_bank_equals_numpy_bank_with_masked_rows():
    for seed in range(3):
        targets, z = reach_with_missing_coordinates(seed)
        partial = np.isnan(z).any(1) & ~np.isnan(z).all(1)
        assert partial.sum() >= 8   # frames with one coordinate seen, one missing
        expected_evidence, expected_marginals = numpy_bank(targets, z, PARAMS, (0.0, 0.0))
        result = msp.exact(reaching.build(targets, **PARAMS)).run({"z": torch.tensor(z)})
        assert abs(float(result.log_evidence) - expected_evidence) < 1e-8
        np.testing.assert_allclose(result.marginal("i").numpy(), expected_marginals, atol=1e-10)


def test_partial_frame_conditions_on_the_present_coordinate():
    """Today's bug: ``[1.0, nan]`` was a wholly missing frame. Now it moves the evidence."""
    targets, z = reach_with_missing_coordinates(0, fraction=0.0)
    engine = msp.exact(reaching.build(targets, **PARAMS))
    partial, whole = z.copy(), z.copy()
    partial[10:, 1] = np.nan
    whole[10:] = np.nan
    evidence_partial = float(engine.run({"z": torch.tensor(partial)}).log_evidence)
    evidence_whole = float(engine.run({"z": torch.tensor(whole)}).log_evidence)
    evidence_full = float(engine.run({"z": torch.tensor(z)}).log_evidence)
    # Each observed row with sigma_o = 1 cm adds about log(1 / (0.01 sqrt(2 pi))) ~ +3.7 nats here.
    assert evidence_full > evidence_partial + 10 and evidence_partial > evidence_whole + 10
    assert abs(evidence_partial - numpy_bank(targets, partial, PARAMS, (0.0, 0.0))[0]) < 1e-8


def test_imm_equals_numpy_imm_with_masked_rows():
    targets, z = reach_with_missing_coordinates(4)
    stay = 0.95
    net = reaching.build(targets, stay=stay, **PARAMS)
    expected_evidence, expected_marginals = numpy_imm(targets, z, PARAMS, (0.0, 0.0), stay)
    result = msp.exact(net, approximate=True).run({"z": torch.tensor(z)})
    assert abs(float(result.log_evidence) - expected_evidence) < 1e-8
    np.testing.assert_allclose(result.marginal("i").numpy(), expected_marginals, atol=1e-10)


def _replicated(z, streams):
    return {"z": torch.tensor(z).unsqueeze(0).expand(streams, -1, -1).contiguous()}


@pytest.mark.stat
@pytest.mark.parametrize("options", [dict(proposal="bootstrap", particles=2000),
                                     dict(proposal="bootstrap", particles=2000, backend="fused"),
                                     dict(proposal="optimal", particles=200),
                                     dict(rao_blackwellize=True, particles=100)],
                         ids=["bootstrap", "fused", "optimal", "rao_blackwell"])
def test_smc_evidence_within_monte_carlo_error(options):
    """``Z_hat / Z`` is unbiased: its mean over 24 independent streams lies within 4 sigma of 1.

    The goal's marginal at every frame lies within 4 sigma (spread across streams) of exact.
    """
    targets, z = reach_with_missing_coordinates(7)
    net = reaching.build(targets, **PARAMS)
    exact_evidence, exact_marginals = numpy_bank(targets, z, PARAMS, (0.0, 0.0))   # independent of the engines
    streams = 24
    result = msp.compile(net, seed=3, **options).run(_replicated(z, streams))
    ratio = np.exp(result.log_evidence.double().numpy() - exact_evidence)
    assert abs(ratio.mean() - 1.0) < 4 * ratio.std(ddof=1) / math.sqrt(streams) + 1e-3
    marginals = result.marginal("i").numpy()                                   # (streams, T, K)
    error = np.abs(marginals.mean(0) - exact_marginals)
    # 2e-3 absolute: the spread vanishes where the posterior is certain, not the per-stream bias O(1/P).
    assert (error < 4 * marginals.std(0, ddof=1) / math.sqrt(streams) + 2e-3).all()


def test_smc_online_step_takes_partial_frames():
    targets, z = reach_with_missing_coordinates(2)
    net = reaching.build(targets, **PARAMS)
    smc = msp.compile(net, particles=300, proposal="optimal", seed=0)
    state = smc.init()
    for frame in torch.tensor(z):
        state = smc.step(state, {"z": frame})
    whole = smc.run({"z": torch.tensor(z)})
    assert torch.allclose(state.log_evidence.double().squeeze(), whole.log_evidence.double(), atol=1e-9)


def test_full_covariance_observation_marginalises_on_present_rows():
    """A correlated observation model (``Fn`` returning a MultivariateNormal): the missing row is integrated out."""
    cov = torch.tensor([[1.0, 0.8], [0.8, 1.0]], dtype=torch.float64)
    net = msp.DBN("correlated")
    net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    means = torch.tensor([[0.0, 0.0], [1.0, 3.0]], dtype=torch.float64)
    net.node("z", msp.Real(2), cpd=cpd.Fn(lambda h: torch.distributions.MultivariateNormal(means[h], cov),
                                           given=["h"]), observed=True)
    z = torch.tensor([[0.9, float("nan")], [float("nan"), 2.5]], dtype=torch.float64)
    result = msp.compile(net, particles=4000, seed=0, dtype=torch.float64).run({"z": z})
    # h takes both values in equal shares at frame 0, so the estimate is nearly exact
    log_like = [torch.distributions.Normal(means[k, 0], 1.0).log_prob(z[0, 0])
                + torch.distributions.Normal(means[k, 1], 1.0).log_prob(z[1, 1]) for k in range(2)]
    expected = torch.logsumexp(torch.stack(log_like) + math.log(0.5), 0)
    assert abs(float(result.log_evidence) - float(expected)) < 0.05


def test_discrete_observations_condition_on_the_node_that_is_present():
    """Two discrete observed nodes, one missing (-1) in a frame: the other still conditions (vs enumeration)."""
    net = msp.DBN("two_sensors")
    net.node("h", msp.Discrete(2), init=cpd.Table([0.6, 0.4]), cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8]],
                                                                              given=["h[t-1]"]))
    first = np.array([[0.8, 0.2], [0.3, 0.7]])
    second = np.array([[0.6, 0.4], [0.1, 0.9]])
    net.node("a", msp.Discrete(2), cpd=cpd.Table(first, given=["h"]), observed=True)
    net.node("b", msp.Discrete(2), cpd=cpd.Table(second, given=["h"]), observed=True)
    a = np.array([0, -1, 1, -1, 0])
    b = np.array([-1, 1, 1, -1, 0])
    transition = np.array([[0.9, 0.1], [0.2, 0.8]])
    alpha, log_evidence, marginals = np.array([0.6, 0.4]), 0.0, []
    for t in range(5):
        if t:
            alpha = alpha @ transition
        like = (first[:, a[t]] if a[t] >= 0 else 1.0) * (second[:, b[t]] if b[t] >= 0 else 1.0)
        alpha = alpha * like
        log_evidence += math.log(alpha.sum())
        alpha = alpha / alpha.sum()
        marginals.append(alpha)
    observations = {"a": torch.tensor(a), "b": torch.tensor(b)}
    result = msp.exact(net).run(observations)
    assert abs(float(result.log_evidence) - log_evidence) < 1e-10
    np.testing.assert_allclose(result.marginal("h").numpy(), np.array(marginals), atol=1e-10)
    smc = msp.compile(net, particles=20000, seed=0).run(observations)
    assert abs(float(smc.log_evidence) - log_evidence) < 0.03


def test_pyro_bridge_refuses_partial_frames_clearly():
    targets, z = reach_with_missing_coordinates(0, fraction=0.0)
    model, _ = msp.to_pyro(reaching.build(targets, **PARAMS))
    with pytest.raises(msp.ModelError, match="whole frames only"):
        model.slices.observation("z", {"z": torch.tensor([1.0, float("nan")])})
