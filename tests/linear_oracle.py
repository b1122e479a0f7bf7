"""An independent numpy Kalman bank: one filter per configuration of a linear-Gaussian state-space model.

Each configuration ``c`` is ``s_0 ~ N(m0, P0)``, ``s_t = F[c, t] s_{t-1} + b[c, t] + N(0, Q[c])``,
``y_t = H s_t + N(0, R)``, with prior weight ``prior[c]``. Nothing here reads
the package's engines: the models under test are re-derived by hand as
``(F, b, Q, m0, P0)`` and filtered with textbook predict/update steps in float64.

Shapes: observations ``(B, T, D_y)``; ``F`` ``(C, T, n, n)``, ``b`` ``(C, T, n)``,
``Q`` ``(C, n, n)``, ``m0`` ``(C, n)``, ``P0`` ``(C, n, n)``; returns the
per-frame log-likelihood increments ``(B, T, C)``.
"""
from __future__ import annotations

import numpy as np


def increments(y, F, b, Q, m0, P0, H, R) -> np.ndarray:
    """``log p(y_t | y_<t, c)`` ``(B, T, C)`` by one Kalman filter per stream and configuration."""
    y = np.asarray(y, dtype=np.float64)
    num_streams, frames, _ = y.shape
    num_configs = F.shape[0]
    mean = np.broadcast_to(m0, (num_streams, num_configs, m0.shape[-1])).copy()
    cov = P0.copy()
    out = np.zeros((num_streams, frames, num_configs))
    for t in range(frames):
        if t > 0:
            mean = np.einsum("cij,bcj->bci", F[:, t], mean) + b[None, :, t]
            cov = F[:, t] @ cov @ np.swapaxes(F[:, t], -1, -2) + Q
        S = H @ cov @ H.T + R                                            # (C, Dy, Dy)
        residual = y[:, t, None, :] - np.einsum("ij,bcj->bci", H, mean)
        solved = np.linalg.solve(S[None], residual[..., None])[..., 0]
        _, log_det = np.linalg.slogdet(S)
        out[:, t] = -0.5 * ((residual * solved).sum(-1) + log_det + y.shape[-1] * np.log(2 * np.pi))
        gain = cov @ H.T @ np.linalg.inv(S)                              # (C, n, Dy)
        mean = mean + np.einsum("cij,bcj->bci", gain, residual)
        cov = cov - gain @ H @ cov
    return out


def posterior(increments_, log_prior, groups) -> np.ndarray:
    """Filtering marginal ``(B, T, G)`` of a discrete label: ``groups[c]`` is configuration ``c``'s label."""
    log_joint = np.cumsum(increments_, 1) + log_prior
    log_joint -= log_joint.max(-1, keepdims=True)
    weights = np.exp(log_joint)
    groups = np.asarray(groups)
    out = np.stack([weights[..., groups == g].sum(-1) for g in range(groups.max() + 1)], -1)
    return out / out.sum(-1, keepdims=True)


def second_order(targets, frames, stiffness, damping, sigma_u, sigma_f, sigma_start, x0, sigma_0, dt):
    """State ``(x, u)`` of the second-order controller, one configuration per target."""
    num_targets, dim = targets.shape
    eye = np.eye(dim)
    keep, pull = 1 - dt * damping, dt * stiffness
    transition = np.block([[eye * (1 - dt * pull), eye * dt * keep], [-eye * pull, eye * keep]])
    F = np.broadcast_to(transition, (num_targets, frames, 2 * dim, 2 * dim)).copy()
    b = np.concatenate([dt * pull * targets, pull * targets], -1)[:, None].repeat(frames, 1)
    Q = np.block([[eye * (dt**2 * sigma_u**2 + sigma_f**2), eye * dt * sigma_u**2],
                  [eye * dt * sigma_u**2, eye * sigma_u**2]])
    m0 = np.concatenate([x0, np.zeros(dim)])
    P0 = np.diag(np.r_[np.full(dim, sigma_0**2), np.full(dim, sigma_start**2)])
    return F, b, np.broadcast_to(Q, (num_targets, *Q.shape)).copy(), \
        np.broadcast_to(m0, (num_targets, 2 * dim)).copy(), np.broadcast_to(P0, (num_targets, *P0.shape)).copy()


def minimum_jerk(targets, frames, durations, onsets, sigma_u, sigma_v, sigma_a, sigma_f, sigma_start, x0, sigma_0,
                 dt):
    """State ``(x, v, a)`` of the minimum-jerk controller; configurations ``(goal, duration, onset)`` in C order.

    Per axis the plan maps ``(p, v, a, g)`` to the next ``(p, v, a)``
    (``controllers.minimum_jerk_step``, itself checked against the closed-form
    Flash-Hogan path); the position's noise is the command's ``dt sigma_u`` plus ``sigma_f``.
    """
    from motorsim_ppl.models.controllers import minimum_jerk_step

    num_targets, dim = targets.shape
    eye = np.eye(dim)
    configs = [(g, d, o) for g in range(num_targets) for d in range(len(durations)) for o in range(len(onsets))]
    F = np.zeros((len(configs), frames, 3 * dim, 3 * dim))
    b = np.zeros((len(configs), frames, 3 * dim))
    for c, (g, d, o) in enumerate(configs):
        for t in range(1, frames):
            step = minimum_jerk_step((t - 1) * dt - onsets[o], durations[d], dt)
            F[c, t] = np.kron(step[:, :3], eye)
            b[c, t] = np.kron(step[:, 3], targets[g])
    Q = np.diag(np.r_[np.full(dim, dt**2 * sigma_u**2 + sigma_f**2), np.full(dim, sigma_v**2),
                      np.full(dim, sigma_a**2)])
    m0 = np.r_[x0, np.zeros(2 * dim)]
    P0 = np.diag(np.r_[np.full(dim, sigma_0**2), np.full(2 * dim, sigma_start**2)])
    count = len(configs)
    return (F, b, np.broadcast_to(Q, (count, *Q.shape)).copy(), np.broadcast_to(m0, (count, 3 * dim)).copy(),
            np.broadcast_to(P0, (count, *P0.shape)).copy(), np.array([g for g, _, _ in configs]))


def switching_posterior(y, modes, Q, m0, P0, H, R, prior, transition):
    """Exact filtering ``p(m_t | y_0:t)`` ``(T, M)`` of a switching linear-Gaussian model by enumerating every
    mode path (``M^T`` Kalman filters); ``modes`` ``(M, n, n)``, step ``t`` uses ``modes[m_t]``.

    Also returns the log-evidence. A path's prior is ``prior[m_0] prod transition[m_{t-1}, m_t]``;
    the filtering weight at ``t`` multiplies it by the increments up to ``t`` only (future modes sum out).
    """
    import itertools

    frames, count = y.shape[0], modes.shape[0]
    paths = np.array(list(itertools.product(range(count), repeat=frames)))               # (C, T)
    F = modes[paths]                                                                      # (C, T, n, n)
    b = np.zeros(F.shape[:-1])
    num = paths.shape[0]
    inc = increments(y[None], F, b, np.broadcast_to(Q, (num, *Q.shape)).copy(),
                     np.broadcast_to(m0, (num, m0.shape[-1])).copy(), np.broadcast_to(P0, (num, *P0.shape)).copy(),
                     H, R)[0]                                                             # (T, C)
    log_prior = np.log(prior[paths[:, 0]]) + np.log(transition[paths[:, :-1], paths[:, 1:]]).sum(-1)
    log_joint = np.cumsum(inc, 0) + log_prior
    weights = np.exp(log_joint - log_joint.max(-1, keepdims=True))
    marginal = np.array([[weights[t, paths[:, t] == k].sum() for k in range(count)] for t in range(frames)])
    return marginal / marginal.sum(-1, keepdims=True), np.logaddexp.reduce(log_joint[-1])


def _path_filter(y, F, Q, m0, P0, H, R):
    """Kalman filter of every path: filtered and predicted moments ``(C, T, n[, n])`` and increments ``(T, C)``.

    ``F`` ``(C, T, n, n)`` (frame 0 unused); a frame with any ``NaN`` predicts without updating.
    """
    count, frames, n = F.shape[0], y.shape[0], m0.shape[-1]
    mean, cov = np.broadcast_to(m0, (count, n)).copy(), np.broadcast_to(P0, (count, n, n)).copy()
    filtered_mean, filtered_cov = np.zeros((count, frames, n)), np.zeros((count, frames, n, n))
    predicted_mean, predicted_cov = np.zeros_like(filtered_mean), np.zeros_like(filtered_cov)
    increments_ = np.zeros((frames, count))
    for t in range(frames):
        if t > 0:
            mean = np.einsum("cij,cj->ci", F[:, t], mean)
            cov = F[:, t] @ cov @ np.swapaxes(F[:, t], -1, -2) + Q
        predicted_mean[:, t], predicted_cov[:, t] = mean, cov
        if not np.isnan(y[t]).any():
            S = H @ cov @ H.T + R
            residual = y[t] - mean @ H.T
            solved = np.linalg.solve(S, residual[..., None])[..., 0]
            increments_[t] = -0.5 * ((residual * solved).sum(-1) + np.linalg.slogdet(S)[1]
                                     + len(y[t]) * np.log(2 * np.pi))
            gain = cov @ H.T @ np.linalg.inv(S)
            mean = mean + np.einsum("cij,cj->ci", gain, residual)
            cov = cov - gain @ H @ cov
        filtered_mean[:, t], filtered_cov[:, t] = mean, cov
    return filtered_mean, filtered_cov, predicted_mean, predicted_cov, increments_


def switching_smoother(y, modes, Q, m0, P0, H, R, prior, transition):
    """Exact smoothing of a switching linear-Gaussian model by enumerating every mode path (``M^T`` RTS smoothers).

    Returns ``p(m_t | y_0:T-1)`` ``(T, M)`` and the smoothed mixture mean ``(T, n)`` and covariance
    ``(T, n, n)`` of the state; step ``t`` uses ``modes[m_t]`` as in ``switching_posterior``.
    """
    import itertools

    frames, count = y.shape[0], modes.shape[0]
    paths = np.array(list(itertools.product(range(count), repeat=frames)))               # (C, T)
    F = modes[paths]
    mean, cov, ahead, spread, inc = _path_filter(y, F, Q, m0, P0, H, R)
    smoothed_mean, smoothed_cov = mean.copy(), cov.copy()
    for t in range(frames - 2, -1, -1):
        gain = cov[:, t] @ np.swapaxes(F[:, t + 1], -1, -2) @ np.linalg.inv(spread[:, t + 1])
        smoothed_mean[:, t] = mean[:, t] + np.einsum("cij,cj->ci", gain, smoothed_mean[:, t + 1] - ahead[:, t + 1])
        smoothed_cov[:, t] = cov[:, t] + gain @ (smoothed_cov[:, t + 1] - spread[:, t + 1]) @ np.swapaxes(gain, -1, -2)
    log_prior = np.log(prior[paths[:, 0]]) + np.log(transition[paths[:, :-1], paths[:, 1:]]).sum(-1)
    log_joint = inc.sum(0) + log_prior
    weights = np.exp(log_joint - log_joint.max())
    weights /= weights.sum()
    marginal = np.stack([np.bincount(paths[:, t], weights=weights, minlength=count) for t in range(frames)])
    total = np.einsum("c,ctn->tn", weights, smoothed_mean)
    centred = smoothed_mean - total
    total_cov = np.einsum("c,ctnm->tnm", weights, smoothed_cov + centred[..., None] * centred[..., None, :])
    return marginal, total, total_cov


def imm_reference_filter(y, modes, Q, m0, P0, H, R, prior, transition):
    """The IMM filter as plain loops: weights ``(T, M)``, per-mode means ``(T, M, n)`` and covariances."""
    frames, count, n = y.shape[0], modes.shape[0], m0.shape[-1]
    weights, means, covs = np.zeros((frames, count)), np.zeros((frames, count, n)), np.zeros((frames, count, n, n))
    for t in range(frames):
        for j in range(count):
            if t == 0:
                prior_weight, mean, cov = prior[j], m0.copy(), P0.copy()
            else:
                mixing = weights[t - 1] * transition[:, j]
                prior_weight = mixing.sum()
                mixing = mixing / prior_weight
                mixed = sum(mixing[i] * means[t - 1, i] for i in range(count))
                spread = [means[t - 1, i] - mixed for i in range(count)]
                mixed_cov = sum(mixing[i] * (covs[t - 1, i] + np.outer(spread[i], spread[i])) for i in range(count))
                mean, cov = modes[j] @ mixed, modes[j] @ mixed_cov @ modes[j].T + Q
            likelihood = 1.0
            if not np.isnan(y[t]).any():
                S = H @ cov @ H.T + R
                residual = y[t] - H @ mean
                likelihood = np.exp(-0.5 * residual @ np.linalg.solve(S, residual)) / np.sqrt(
                    np.linalg.det(2 * np.pi * S))
                gain = cov @ H.T @ np.linalg.inv(S)
                mean, cov = mean + gain @ residual, cov - gain @ H @ cov
            weights[t, j], means[t, j], covs[t, j] = prior_weight * likelihood, mean, cov
        weights[t] /= weights[t].sum()
    return weights, means, covs


def imm_kim_reference(y, modes, Q, m0, P0, H, R, prior, transition, correct=True):
    """The IMM filter (Blom & Bar-Shalom 1988) and its backward pass, written as plain loops: Kim's smoother
    (Kim 1994) with Barber's expectation correction (2006, mean approximation) of the mode weights, or,
    ``correct=False``, without it.

    Returns ``(filtered weights (T, M), smoothed weights (T, M), smoothed per-mode means (T, M, n),
    smoothed per-mode covariances (T, M, n, n))``; a frame with any ``NaN`` predicts only.
    """
    count, n = modes.shape[0], m0.shape[-1]
    weights, means, covs = imm_reference_filter(y, modes, Q, m0, P0, H, R, prior, transition)
    frames = y.shape[0]
    smoothed, smoothed_mean, smoothed_cov = weights.copy(), means.copy(), covs.copy()
    for t in range(frames - 2, -1, -1):
        pair = np.zeros((count, count))
        pair_mean, pair_cov = np.zeros((count, count, n)), np.zeros((count, count, n, n))
        for k in range(count):
            backward = weights[t] * transition[:, k]
            for j in range(count):
                ahead = modes[k] @ means[t, j]
                spread = modes[k] @ covs[t, j] @ modes[k].T + Q
                gain = covs[t, j] @ modes[k].T @ np.linalg.inv(spread)
                pair_mean[j, k] = means[t, j] + gain @ (smoothed_mean[t + 1, k] - ahead)
                pair_cov[j, k] = covs[t, j] + gain @ (smoothed_cov[t + 1, k] - spread) @ gain.T
                if correct:
                    residual = smoothed_mean[t + 1, k] - ahead
                    backward[j] *= np.exp(-0.5 * residual @ np.linalg.solve(spread, residual)) / np.sqrt(
                        np.linalg.det(spread))
            pair[:, k] = backward / backward.sum() * smoothed[t + 1, k]
        smoothed[t] = pair.sum(1)
        for j in range(count):
            given = pair[j] / smoothed[t, j]
            smoothed_mean[t, j] = given @ pair_mean[j]
            centred = pair_mean[j] - smoothed_mean[t, j]
            smoothed_cov[t, j] = np.einsum("k,knm->nm", given, pair_cov[j] + centred[:, :, None] * centred[:, None, :])
    return weights, smoothed, smoothed_mean, smoothed_cov
