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
