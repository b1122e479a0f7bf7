"""The Kalman bank (msp.exact on the reaching model) against an independent numpy Kalman-filter bank."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.models import demonstrators, reaching

PARAMETERS = dict(gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=(0.0, 0.0), sigma_0=0.02, dt=0.04)


def numpy_kalman_bank(z: np.ndarray, targets: np.ndarray, prior: np.ndarray, gain, sigma_i, sigma_f, sigma_o,
                      x0, sigma_0, dt):
    """One textbook Kalman filter per goal on the state ``x`` alone (``u`` integrated by hand).

    ``u = gain (g - x_prev) + N(0, sigma_i^2)`` and ``x = x_prev + dt u + N(0, sigma_f^2)`` give
    ``x = F x_prev + dt gain g + w`` with ``F = (1 - dt gain) I`` and ``Q = (dt^2 sigma_i^2 + sigma_f^2) I``.
    Joseph-form updates; NaN frames predict only. Returns ``p(goal | z_0:t)`` ``(T, K)``,
    the log-evidence ``(T,)`` cumulative, the mixture mean ``(T, D)`` and every filter's covariance.
    """
    frames, dim = z.shape
    eye = np.eye(dim)
    F, Q, R = (1 - dt * gain) * eye, (dt**2 * sigma_i**2 + sigma_f**2) * eye, sigma_o**2 * eye
    log_weights = np.log(prior).copy()
    means = np.tile(np.asarray(x0, dtype=np.float64), (len(targets), 1))
    covs = np.tile(sigma_0**2 * eye, (len(targets), 1, 1))
    posteriors, evidence, mixture, all_covs = [], [], [], []
    for t in range(frames):
        for k, goal in enumerate(targets):
            if t > 0:
                means[k] = F @ means[k] + dt * gain * goal
                covs[k] = F @ covs[k] @ F.T + Q
            if np.isnan(z[t]).any():
                continue
            S = covs[k] + R
            residual = z[t] - means[k]
            _, log_det = np.linalg.slogdet(2 * np.pi * S)
            log_weights[k] += -0.5 * (residual @ np.linalg.solve(S, residual) + log_det)
            K = covs[k] @ np.linalg.inv(S)
            means[k] = means[k] + K @ residual
            covs[k] = (eye - K) @ covs[k] @ (eye - K).T + K @ R @ K.T
        top = log_weights.max()
        total = top + np.log(np.exp(log_weights - top).sum())
        weights = np.exp(log_weights - total)
        posteriors.append(weights)
        evidence.append(total)
        mixture.append(weights @ means)
        all_covs.append(covs.copy())
    return np.array(posteriors), np.array(evidence), np.array(mixture), np.array(all_covs)


def _reach(targets, goal, seed, frames=38, missing=0.2, switch_to=None):
    clip = demonstrators.human_reach(targets, goal, frames=frames, seed=seed, switch_to=switch_to)
    z = clip.z.double().numpy().copy()
    rng = np.random.default_rng(seed + 1000)
    z[rng.random(frames) < missing] = np.nan
    return z


@pytest.mark.parametrize("goal, seed, num_targets", [(0, 0, 3), (2, 1, 5), (4, 2, 5), (1, 3, 2)])
def test_posterior_matches_independent_kalman_bank(goal, seed, num_targets):
    targets = demonstrators.layout(num_targets)
    z = _reach(targets, goal % num_targets, seed)
    assert np.isnan(z).any(axis=1).mean() > 0.05
    result = msp.exact(reaching.build(targets)).run({"z": torch.tensor(z)})
    posterior, evidence, mixture, _ = numpy_kalman_bank(z, targets, np.full(num_targets, 1 / num_targets),
                                                        **PARAMETERS)
    assert np.abs(result.marginal("i").numpy() - posterior).max() < 1e-4
    assert abs(float(result.log_evidence) - evidence[-1]) < 1e-6
    np.testing.assert_allclose(result.mean("x").numpy(), mixture, atol=1e-8)


def test_posterior_with_a_prior_and_a_goal_switch():
    targets = demonstrators.layout(4)
    prior = np.array([0.1, 0.2, 0.3, 0.4])
    z = _reach(targets, 1, seed=7, switch_to=3, frames=50)
    result = msp.exact(reaching.build(targets, action_prior=prior, gain=1.5)).run({"z": torch.tensor(z)})
    posterior, evidence, _, _ = numpy_kalman_bank(z, targets, prior, **{**PARAMETERS, "gain": 1.5})
    assert np.abs(result.marginal("i").numpy() - posterior).max() < 1e-4
    assert abs(float(result.log_evidence) - evidence[-1]) < 1e-6


def test_covariances_stay_symmetric_positive_definite():
    targets = demonstrators.layout(5)
    z = _reach(targets, 3, seed=11, frames=80, missing=0.3)
    bank = msp.exact(reaching.build(targets))
    filtered = bank.filter({"z": torch.tensor(z)})[0]
    for t, cov in enumerate(torch.as_tensor(filtered.cov)[1:], start=1):   # (U, G, n, n): every filter class
        assert torch.equal(cov, cov.transpose(-1, -2)), f"frame {t}: covariance not symmetric"
        assert bool((torch.linalg.eigvalsh(cov) > 0).all()), f"frame {t}: covariance not positive-definite"
    result = bank.run({"z": torch.tensor(z)})
    mixture = result.cov("x")
    torch.testing.assert_close(mixture, mixture.transpose(-1, -2), rtol=0, atol=1e-18)
    assert bool((torch.linalg.eigvalsh(mixture[1:]) > 0).all())


def test_batched_streams_are_independent_banks():
    targets = demonstrators.layout(3)
    z = np.stack([_reach(targets, g, seed=g, frames=25) for g in range(2)])
    bank = msp.exact(reaching.build(targets))
    together = bank.run({"z": torch.tensor(z)})
    for b in range(2):
        alone = bank.run({"z": torch.tensor(z[b])})
        torch.testing.assert_close(together.marginal("i")[b], alone.marginal("i"), rtol=0, atol=1e-12)


def test_log_evidence_gradient_in_the_attractor_gain():
    targets = demonstrators.layout(3)
    z = torch.tensor(_reach(targets, 1, seed=5, frames=20))

    def log_evidence(gain):
        return msp.exact(reaching.build(targets, gain=gain)).run({"z": z}).log_evidence

    gain = torch.tensor(1.3, dtype=torch.float64, requires_grad=True)
    (gradient,) = torch.autograd.grad(log_evidence(gain), gain)
    step = 1e-5
    numeric = (float(log_evidence(torch.tensor(1.3 + step, dtype=torch.float64)))
               - float(log_evidence(torch.tensor(1.3 - step, dtype=torch.float64)))) / (2 * step)
    assert abs(float(gradient) - numeric) < 1e-5 * max(1.0, abs(numeric))


def test_log_evidence_gradient_in_the_action_prior():
    targets = demonstrators.layout(3)
    z = torch.tensor(_reach(targets, 2, seed=6, frames=20))
    logits = torch.tensor([0.2, -0.4, 0.1], dtype=torch.float64, requires_grad=True)

    def log_evidence(values):
        # reaching.build takes numpy priors; declare the same model with a differentiable Table.
        net = msp.DBN("reaching-table")
        net.node("i", msp.Discrete(3), init=cpd.Table(torch.softmax(values, -1)))
        net.node("u", msp.Real(2), cpd=cpd.Attractor(targets, gain=1.0, scale=0.3, given=["x[t-1]", "i"]))
        net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.02),
                 cpd=cpd.Kinematic(0.04, 0.005, given=["x[t-1]", "u"]))
        net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.01, given=["x"]), observed=True)
        return msp.exact(net).run({"z": z}).log_evidence

    (gradient,) = torch.autograd.grad(log_evidence(logits), logits)
    step = 1e-6
    for k in range(3):
        shift = torch.zeros(3, dtype=torch.float64)
        shift[k] = step
        numeric = (float(log_evidence((logits + shift).detach())) - float(log_evidence((logits - shift).detach())))
        assert abs(float(gradient[k]) - numeric / (2 * step)) < 1e-6


def test_fn_cpd_makes_exact_raise_naming_the_node():
    net = msp.DBN("reaching-fn")
    net.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))
    net.node("u", msp.Real(2), cpd=cpd.Fn(lambda x, i: torch.distributions.Normal(x, 0.3).to_event(1),
                                          given=["x[t-1]", "i"]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.02),
             cpd=cpd.Kinematic(0.04, 0.005, given=["x[t-1]", "u"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.01, given=["x"]), observed=True)
    with pytest.raises(msp.ModelError, match="node 'u' has an Fn"):
        msp.exact(net)
