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
