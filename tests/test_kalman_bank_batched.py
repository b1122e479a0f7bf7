"""The batched Kalman bank: streams with their own missing patterns, partial frames, backends,
gradients, per-hypothesis evidence, RTS smoothing and deterministic discrete transitions --
each against an independent numpy reference (``x`` alone, the control integrated out)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler.exact_bank import KalmanBank
from motorsim_ppl.inference.kalman_bank import bank_filter, pattern_classes
from motorsim_ppl.models import demonstrators, reaching

PARAMETERS = dict(gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=(0.0, 0.0), sigma_0=0.02, dt=0.04)


def reference_bank(z, drifts, gains, prior, sigma_i, sigma_f, sigma_o, x0, sigma_0, dt, smooth=False):
    """One textbook filter per goal on ``x`` (``x_t = (1 - dt g_k) x + dt g_k target_k + w``); NaN components
    are dropped from the update. Returns posteriors ``(T, K)``, cumulative ``log p(z_0:t | k)`` ``(T, K)``,
    and the per-goal (filtered or RTS-smoothed) means ``(T, K, D)`` and covariances ``(T, K, D, D)``."""
    frames, dim = z.shape
    eye = np.eye(dim)
    num = len(gains)
    means, covs = np.zeros((frames, num, dim)), np.zeros((frames, num, dim, dim))
    ahead_means, ahead_covs = np.zeros_like(means), np.zeros_like(covs)
    evidence = np.zeros((frames, num))
    for k in range(num):
        F, Q = (1 - dt * gains[k]) * eye, (dt**2 * sigma_i**2 + sigma_f**2) * eye
        mean, cov, total = np.asarray(x0, dtype=float), sigma_0**2 * eye, 0.0
        for t in range(frames):
            if t > 0:
                mean, cov = F @ mean + drifts[k], F @ cov @ F.T + Q
            ahead_means[t, k], ahead_covs[t, k] = mean, cov
            seen = ~np.isnan(z[t])
            if seen.any():
                H = eye[seen]
                S = H @ cov @ H.T + sigma_o**2 * np.eye(seen.sum())
                residual = z[t][seen] - H @ mean
                total += -0.5 * (residual @ np.linalg.solve(S, residual) + np.linalg.slogdet(2 * np.pi * S)[1])
                gain = cov @ H.T @ np.linalg.inv(S)
                mean, cov = mean + gain @ residual, (eye - gain @ H) @ cov
            means[t, k], covs[t, k], evidence[t, k] = mean, cov, total
        if smooth:
            for t in range(frames - 2, -1, -1):
                J = covs[t, k] @ F.T @ np.linalg.inv(ahead_covs[t + 1, k])
                means[t, k] = means[t, k] + J @ (means[t + 1, k] - ahead_means[t + 1, k])
                covs[t, k] = covs[t, k] + J @ (covs[t + 1, k] - ahead_covs[t + 1, k]) @ J.T
    log_joint = np.log(prior) + evidence
    posterior = np.exp(log_joint - log_joint.max(-1, keepdims=True))
    return posterior / posterior.sum(-1, keepdims=True), evidence, means, covs


def _reference(z, targets, prior=None, gains=None, smooth=False, **overrides):
    parameters = {**PARAMETERS, **overrides}
    gains = np.full(len(targets), parameters["gain"]) if gains is None else np.asarray(gains, dtype=float)
    prior = np.full(len(targets), 1 / len(targets)) if prior is None else prior
    drifts = parameters["dt"] * gains[:, None] * targets
    rest = {k: v for k, v in parameters.items() if k != "gain"}
    return reference_bank(z, drifts, gains, prior, smooth=smooth, **rest)


def _mixture(weights, means, covs):
    mean = np.einsum("tk,tkd->td", weights, means)
    centred = means - mean[:, None]
    return mean, np.einsum("tk,tkij->tij", weights, covs) + np.einsum("tk,tki,tkj->tij", weights, centred, centred)


def _clip(targets, goal, seed, frames=30, missing=0.2, partial=0.0):
    z = demonstrators.human_reach(targets, goal, frames=frames, seed=seed).z.double().numpy().copy()
    rng = np.random.default_rng(seed + 100)
    z[rng.random(frames) < missing] = np.nan
    z[rng.random(frames) < partial, 1] = np.nan                     # one coordinate only
    return z


def test_streams_with_their_own_missing_patterns_match_the_reference():
    targets = demonstrators.layout(4)
    z = np.stack([_clip(targets, g, seed=g, missing=0.1 * g, partial=0.2) for g in range(4)])
    result = msp.exact(reaching.build(targets)).run({"z": torch.tensor(z)})
    assert len(pattern_classes(~np.isnan(z))[0]) == 4                  # four classes of covariance recursion
    for b in range(4):
        posterior, evidence, means, covs = _reference(z[b], targets)
        mean, cov = _mixture(posterior, means, covs)
        np.testing.assert_allclose(result.marginal("i")[b].numpy(), posterior, rtol=0, atol=1e-10)
        assert abs(float(result.log_evidence[b]) - math.log(np.exp(evidence[-1]).mean())) < 1e-8
        np.testing.assert_allclose(result.mean("x")[b].numpy(), mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(result.cov("x")[b].numpy(), cov, rtol=0, atol=1e-14)


def test_a_frame_with_one_coordinate_missing_conditions_on_the_other():
    targets = demonstrators.layout(3)
    z = _clip(targets, 1, seed=4, missing=0.0, partial=0.4)
    assert np.isnan(z).any() and not np.isnan(z).all(1).any()
    result = msp.exact(reaching.build(targets)).run({"z": torch.tensor(z)})
    posterior, _, _, _ = _reference(z, targets)
    np.testing.assert_allclose(result.marginal("i").numpy(), posterior, rtol=0, atol=1e-10)
    blind = z.copy()
    blind[np.isnan(z).any(1)] = np.nan                                # dropping the whole frame differs
    assert np.abs(msp.exact(reaching.build(targets)).run({"z": torch.tensor(blind)}).marginal("i").numpy()
                  - posterior).max() > 1e-3


def test_goals_with_their_own_gain_form_separate_covariance_classes():
    targets = demonstrators.layout(3)
    gains = [0.8, 1.0, 1.6]
    net = msp.DBN("gains")
    net.node("i", msp.Discrete(3), init=cpd.Table([0.2, 0.3, 0.5]))
    net.node("u", msp.Real(2), cpd=cpd.Attractor(targets, gain=gains, scale=0.3, given=["x[t-1]", "i"]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.02),
             cpd=cpd.Kinematic(0.04, 0.005, given=["x[t-1]", "u"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.01, given=["x"]), observed=True)
    z = _clip(targets, 2, seed=9)
    bank = msp.exact(net)
    assert len(set(bank.model(len(z))[0].class_of.tolist())) == 3
    posterior, _, _, _ = _reference(z, targets, prior=np.array([0.2, 0.3, 0.5]), gains=gains)
    np.testing.assert_allclose(bank.run({"z": torch.tensor(z)}).marginal("i").numpy(), posterior, atol=1e-10)


def test_numpy_and_torch_backends_agree_and_the_fixed_point_changes_nothing():
    targets = demonstrators.layout(5)
    z = np.stack([_clip(targets, g, seed=20 + g, frames=60) for g in range(3)])
    net = reaching.build(targets)
    fast = KalmanBank(net).run({"z": torch.tensor(z)})
    slow = KalmanBank(net, backend="torch").run({"z": torch.tensor(z)})
    for name in ("i", "c"):
        torch.testing.assert_close(fast.marginal(name), slow.marginal(name), rtol=0, atol=1e-12)
    torch.testing.assert_close(fast.cov("u"), slow.cov("u"), rtol=0, atol=1e-15, equal_nan=True)
    bank = KalmanBank(net)
    model, _ = bank.model(z.shape[1])
    values = torch.tensor(np.nan_to_num(z)).transpose(0, 1).numpy()
    patterns, classes = pattern_classes(~np.isnan(z))
    steady = bank_filter(model, values, patterns, classes)
    every_frame = bank_filter(model, values, patterns, classes, steady_tolerance=-1.0)
    np.testing.assert_allclose(steady.log_likelihood, every_frame.log_likelihood, rtol=0, atol=1e-11)
    np.testing.assert_allclose(steady.mean, every_frame.mean, rtol=0, atol=1e-13)


def test_device_argument_keeps_every_tensor_on_the_cpu_and_the_same_bits():
    targets = demonstrators.layout(3)
    z = torch.tensor(_clip(targets, 0, seed=2))
    default = msp.exact(reaching.build(targets)).run({"z": z})
    placed = msp.exact(reaching.build(targets), device="cpu").run({"z": z})
    assert torch.equal(default.marginal("i"), placed.marginal("i"))
    tensors = [*placed.marginals.values(), *placed.means.values(), placed.log_evidence, placed.ess]
    assert all(t.device.type == "cpu" for t in tensors)


def test_log_evidence_gradients_equal_finite_differences_with_missing_frames_and_streams():
    targets = demonstrators.layout(3)
    z = torch.tensor(np.stack([_clip(targets, g, seed=30 + g, frames=20, partial=0.2) for g in range(2)]))

    def log_evidence(sigma_i, sigma_o):
        net = reaching.build(targets, sigma_i=sigma_i, sigma_o=sigma_o)
        return msp.exact(net).run({"z": z}).log_evidence.sum()

    point = [torch.tensor(0.3, dtype=torch.float64, requires_grad=True),
             torch.tensor(0.012, dtype=torch.float64, requires_grad=True)]
    gradients = torch.autograd.grad(log_evidence(*point), point)
    for index, step in ((0, 1e-6), (1, 1e-8)):
        up = [p.detach().clone() for p in point]
        down = [p.detach().clone() for p in point]
        up[index] += step
        down[index] -= step
        numeric = (float(log_evidence(*up)) - float(log_evidence(*down))) / (2 * step)
        assert abs(float(gradients[index]) - numeric) <= 1e-5 * max(1.0, abs(numeric))


def test_log_evidence_by_goal_is_each_goals_own_evidence():
    targets = demonstrators.layout(4)
    prior = np.array([0.1, 0.2, 0.3, 0.4])
    z = _clip(targets, 3, seed=12)
    result = msp.exact(reaching.build(targets, action_prior=prior)).run({"z": torch.tensor(z)})
    _, evidence, _, _ = _reference(z, targets, prior=prior)
    np.testing.assert_allclose(result.log_evidence_by("i").numpy(), evidence, rtol=0, atol=1e-8)
    # Bayes' rule from the per-goal evidence gives the posterior.
    log_joint = result.log_evidence_by("i") + torch.log(torch.tensor(prior))
    torch.testing.assert_close(torch.softmax(log_joint, -1), result.marginal("i"), rtol=0, atol=1e-12)


def test_log_evidence_by_goal_marginalises_the_context_under_its_prior():
    targets = demonstrators.layout(3)
    context, action = [0.3, 0.7], [[0.6, 0.3, 0.1], [0.1, 0.2, 0.7]]
    z = _clip(targets, 1, seed=13)
    result = msp.exact(reaching.build(targets, context_prior=context, action_prior=action)).run(
        {"z": torch.tensor(z)})
    _, evidence, _, _ = _reference(z, targets)          # the context does not touch the real nodes
    np.testing.assert_allclose(result.log_evidence_by("i").numpy(), evidence, rtol=0, atol=1e-8)
    # Given c the goal evidence mixes: p(z | c) = sum_i p(i | c) p(z | i).
    expected = np.log(np.exp(evidence[-1]) @ np.array(action).T)
    np.testing.assert_allclose(result.log_evidence_by("c")[-1].numpy(), expected, rtol=0, atol=1e-8)


def test_smoothing_matches_rts_and_the_static_goal_is_the_final_posterior_at_every_frame():
    targets = demonstrators.layout(4)
    z = np.stack([_clip(targets, g, seed=40 + g, frames=35, partial=0.2) for g in (1, 3)])
    bank = msp.exact(reaching.build(targets))
    smoothed, filtered = bank.smooth({"z": torch.tensor(z)}), bank.run({"z": torch.tensor(z)})
    assert smoothed.method == "kalman_bank_smoothed"
    for b in range(2):
        posterior, _, means, covs = _reference(z[b], targets, smooth=True)
        final = np.broadcast_to(posterior[-1], posterior.shape)
        mean, cov = _mixture(final, means, covs)
        np.testing.assert_allclose(smoothed.marginal("i")[b].numpy(), final, rtol=0, atol=1e-12)
        np.testing.assert_allclose(smoothed.mean("x")[b].numpy(), mean, rtol=0, atol=1e-10)
        np.testing.assert_allclose(smoothed.cov("x")[b].numpy(), cov, rtol=0, atol=1e-10)
    torch.testing.assert_close(smoothed.marginal("i")[:, -1], filtered.marginal("i")[:, -1], rtol=0, atol=1e-14)
    torch.testing.assert_close(smoothed.log_evidence, filtered.log_evidence, rtol=0, atol=0)


def moving_target(frames: int, speed: float = 0.01):
    """A target that moves right one step per frame: phase ``p`` advances deterministically (one-hot shift)."""
    shift = np.eye(frames)[np.minimum(np.arange(frames) + 1, frames - 1)]          # p -> p + 1, last stays
    positions = np.stack([np.arange(frames) * speed, np.full(frames, 0.3)], -1)
    goals = np.stack([positions, positions * [1.0, -1.0]])                          # two goals: above, below
    gain, dt = 1.0, 0.04
    net = msp.DBN("moving")
    net.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))
    net.node("p", msp.Discrete(frames), init=cpd.Table(np.eye(frames)[0]), cpd=cpd.Table(shift, given=["p[t-1]"]))
    # x_t = (1 - dt gain) x_{t-1} + dt gain goal(i, p_t) + noise: the target read through the phase.
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.02),
             cpd=cpd.LinearGaussian([1 - dt * gain], bias=dt * gain * goals, scale=0.015,
                                    given=["x[t-1]", "i", "p"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.01, given=["x"]), observed=True)
    return net, goals, dt * gain


def test_a_deterministic_phase_counter_is_exact_and_matches_the_reference():
    frames = 25
    net, goals, rate = moving_target(frames)
    rng = np.random.default_rng(3)
    x, z = np.zeros(2), np.zeros((frames, 2))
    for t in range(frames):
        if t:
            x = (1 - rate) * x + rate * goals[1, t] + 0.015 * rng.standard_normal(2)
        z[t] = x + 0.01 * rng.standard_normal(2)
    z[[5, 11]] = np.nan
    bank = msp.exact(net)
    assert bank.method == "kalman_bank" and bank.num_configs == 2                  # K stays 2: one path each
    result = bank.run({"z": torch.tensor(z)})
    # Reference: two filters with a time-varying drift.
    log_w, posterior = np.log([0.5, 0.5]), []
    state = [(np.zeros(2), 0.02**2 * np.eye(2)) for _ in range(2)]
    for t in range(frames):
        for k in range(2):
            mean, cov = state[k]
            if t:
                mean, cov = (1 - rate) * mean + rate * goals[k, t], (1 - rate) ** 2 * cov + 0.015**2 * np.eye(2)
            if not np.isnan(z[t]).any():
                S = cov + 0.01**2 * np.eye(2)
                r = z[t] - mean
                log_w[k] += -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(2 * np.pi * S)[1])
                gain = cov @ np.linalg.inv(S)
                mean, cov = mean + gain @ r, cov - gain @ S @ gain.T
            state[k] = (mean, cov)
        posterior.append(np.exp(log_w - np.logaddexp(*log_w)))
    np.testing.assert_allclose(result.marginal("i").numpy(), np.array(posterior), rtol=0, atol=1e-10)
    np.testing.assert_allclose(result.marginal("p").numpy(), np.eye(frames), rtol=0, atol=1e-13)
    assert float(result.marginal("i")[-1, 1]) > 0.99


def test_a_random_transition_is_refused_with_the_reason():
    frames = 6
    net, _, _ = moving_target(frames)
    noisy = msp.DBN("noisy")
    for name, node in net.nodes.items():
        if name == "p":
            noisy.node("p", msp.Discrete(frames), init=cpd.Table(np.eye(frames)[0]),
                       cpd=cpd.Table(np.full((frames, frames), 1 / frames), given=["p[t-1]"]))
        else:
            noisy.node(name, node.space, init=node.init, cpd=node.cpd, observed=node.observed)
    with pytest.raises(msp.ModelError, match="'p' changes over time at random.*exponential in T"):
        msp.exact(noisy)


def test_online_steps_give_the_run_and_resume_from_a_pickle():
    import pickle

    targets = demonstrators.layout(3)
    z = np.stack([_clip(targets, g, seed=50 + g, frames=15, partial=0.2) for g in (0, 2)])
    bank = msp.exact(reaching.build(targets))
    whole = bank.run({"z": torch.tensor(z)})
    state = bank.init()
    for t in range(15):
        if t == 7:
            state = pickle.loads(pickle.dumps(state))
        state = bank.step(state, {"z": torch.tensor(z[:, t])})
        torch.testing.assert_close(state.summary["marginal"]["i"], whole.marginal("i")[:, t], rtol=0, atol=1e-12)
        if t:
            torch.testing.assert_close(state.summary["mean"]["x"], whole.mean("x")[:, t], rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence, whole.log_evidence, rtol=0, atol=1e-9)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_a_device_torch_cannot_see_is_a_model_error():
    with pytest.raises(msp.ModelError, match="device='cuda'.*no CUDA device"):
        msp.exact(reaching.build(demonstrators.layout(2)), device="cuda")
    with pytest.raises(msp.ModelError, match="not a torch device name"):
        msp.exact(reaching.build(demonstrators.layout(2)), device="gpu please")
