"""E-step of EM for linear-Gaussian parameters: RTS-smoothed two-slice moments from the Kalman bank.

For every configuration ``k`` of the discrete latents the bank's maps make the
real nodes a linear-Gaussian state-space model (``inference/kalman_bank.py``)::

    y_t = F_t s_{t-1} + f_t + e_t,   e_t ~ N(0, Q_t),   y_t = (z_t, s_t)  (observed components first).

The M-step needs the posterior second moments of each CPD's family (child,
real parents at lag 0 and 1, inputs, 1), all of which are components of

    a_t = (s_{t-1}, y_t, u_t, 1)      (u_t: the real inputs the CPDs read, lag 0 then lag 1).

Forward: the joint of ``(s_{t-1}, y_t)`` given ``z_0:t-1`` is Gaussian with mean
``(m, F m + f)`` and covariance ``[[P, P F^T], [F P, F P F^T + Q]]``; conditioning
it on the present components of ``z_t`` gives the filtered joint ``N(mu_t, V_t)``
(its ``s_t`` block is the Kalman filter's ``m_t, P_t``). Backward (Rauch, Tung and
Striebel 1965, in the form of Shumway and Stoffer 1982): the frames after ``t``
depend on ``a_t`` only through ``s_t``, so with the smoothed ``s_t ~ N(m^_t, P^_t)``

    J = V_t[:, s_t] P_t^+,   mu^_t = mu_t + J (m^_t - m_t),   V^_t = V_t + J (P^_t - P_t) J^T,

whose ``s_{t-1}`` block is the smoothed ``s_{t-1}`` of the next step back. This
gives ``E[x_t]``, ``E[x_t x_t^T]`` and the lag-one ``E[x_t x_{t-1}^T]`` in one pass,
missing components included (they are simply not conditioned on). The moments of
every configuration are weighted by its posterior ``p(k | z_b)`` (a static
discrete latent: the posterior over configurations), and pooled per *mode* (the
joint discrete value the real nodes read; ``bank_plan.BankPlan.trajectories``):

    S_m = sum_b sum_{t, k: mode(t, k) = m} p(k | z_b) E[a_t a_t^T | z_b, k],   n_m = the same sum of weights.

Frames after a demonstration's last observed frame are left out: the evidence
does not depend on them (they marginalise out), and their moments would only pull
the parameters back towards the current ones.

Shapes: ``T`` frames, ``B`` streams, ``K`` configurations, ``n`` latent dims, ``N``
block dims (``d`` observed first), ``A = n + N + U + 1`` the width of ``a_t``.
"""
from __future__ import annotations

from typing import NamedTuple

import torch


class SmoothedStatistics(NamedTuple):
    """Pooled moments of one group of demonstrations (one network; see the module docstring).

    ``step`` ``(M, A, A)`` and ``step_count`` ``(M,)`` per step mode (frames ``t >= 1``);
    ``first`` ``(K, A, A)`` and ``first_count`` ``(K,)`` per configuration (frame 0);
    ``config_weight`` ``(K,)``: ``sum_b p(k | z_b)``; ``input_keys``: the ``(input, lag)`` order in ``a_t``;
    ``mode_values`` ``{name: (M,)}`` each step mode's discrete values; ``log_evidence``: ``sum_b log p(z_b)`` (float).
    """

    step: torch.Tensor
    step_count: torch.Tensor
    first: torch.Tensor
    first_count: torch.Tensor
    config_weight: torch.Tensor
    input_keys: tuple
    mode_values: dict
    log_evidence: float


def _solve_psd(matrix: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """``matrix^+ right`` for symmetric PSD ``matrix`` (Cholesky; the pseudo-inverse where it is singular)."""
    lower, info = torch.linalg.cholesky_ex(matrix)
    if not bool((info > 0).any()):
        return torch.cholesky_solve(right, lower)
    return torch.linalg.pinv(matrix, hermitian=True) @ right


def _condition(mean, cov, value, present, offset: int):
    """Condition ``N(mean, cov)`` ``(B, K, W)`` on components ``offset : offset + d`` equal to ``value`` ``(B, d)``.

    Missing components (``present`` ``(B, d)`` false) get zero gain: the innovation
    covariance has a private unit row there and the innovation is zeroed.
    """
    d = value.shape[-1]
    if d == 0:
        return mean, cov
    mask = present.to(cov.dtype)[:, None, :]                                   # (B, 1, d)
    rows = slice(offset, offset + d)
    cross = cov[..., :, rows] * mask.unsqueeze(-2)                             # (B, K, W, d)
    innovation = cov[..., rows, rows] * mask.unsqueeze(-1) * mask.unsqueeze(-2)
    innovation = innovation + torch.diag_embed(1 - mask).expand_as(innovation)
    residual = (torch.nan_to_num(value)[:, None, :] - mean[..., rows]) * mask
    gain = _solve_psd(innovation, cross.transpose(-1, -2)).transpose(-1, -2)  # (B, K, W, d)
    mean = mean + (gain @ residual.unsqueeze(-1)).squeeze(-1)
    cov = cov - gain @ cross.transpose(-1, -2)
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


def filtered_joints(model, z: torch.Tensor, present: torch.Tensor) -> list:
    """Forward pass: ``[(mu_t, V_t)]`` of ``(s_{t-1}, y_t)`` given ``z_0:t``, each ``(B, K, n + N[, n + N])``.

    ``model``: the bank's ``BankModel`` (torch); ``z`` ``(T, B, d)``; ``present`` ``(B, T, d)`` bool.
    """
    frames, streams = z.shape[0], z.shape[1]
    transition = model.transition[:, torch.as_tensor(model.class_of)]            # (T, K, N, n)
    noise = model.noise_factor[:, torch.as_tensor(model.class_of)]
    noise = noise @ noise.transpose(-1, -2)                                        # (T, K, N, N)
    configs, width, n = transition.shape[1], transition.shape[2], transition.shape[3]
    d = model.num_observed
    if model.first_absent is not None and bool(model.first_absent.any()):
        # Latent dims with no slice-0 value: unit variance at frame 0, as the bank gives them (nothing
        # reads them, and the smoother's gains stay those of a full-rank covariance).
        absent = torch.zeros(width, dtype=z.dtype)
        absent[d:] = torch.as_tensor(model.first_absent, dtype=z.dtype)
        noise = torch.cat([(noise[0] + torch.diag(absent)).unsqueeze(0), noise[1:]])
    mean = torch.zeros(streams, configs, n, dtype=z.dtype)
    cov = torch.zeros(streams, configs, n, n, dtype=z.dtype)
    joints = []
    for t in range(frames):
        F = transition[t]
        offset = model.offset[t].expand(streams, configs, width)
        joint_mean = torch.cat([mean, (F @ mean.unsqueeze(-1)).squeeze(-1) + offset], -1)
        spread = F @ cov                                                           # (B, K, N, n)
        joint_cov = torch.cat([torch.cat([cov, spread.transpose(-1, -2)], -1),
                               torch.cat([spread, spread @ F.transpose(-1, -2) + noise[t]], -1)], -2)
        joint_mean, joint_cov = _condition(joint_mean, joint_cov, z[t], present[:, t], n)
        joints.append((joint_mean, joint_cov))
        mean, cov = joint_mean[..., n + d:], joint_cov[..., n + d:, n + d:]
    return joints


def smoothed_joints(joints: list, n: int, d: int) -> list:
    """Backward pass: ``[(mu^_t, V^_t)]`` of ``(s_{t-1}, y_t)`` given all frames (see the module docstring)."""
    state = slice(n + d, None)
    mean, cov = joints[-1][0][..., state], joints[-1][1][..., state, state]
    out = [None] * len(joints)
    for t in range(len(joints) - 1, -1, -1):
        joint_mean, joint_cov = joints[t]
        filtered_mean, filtered_cov = joint_mean[..., state], joint_cov[..., state, state]
        gain = _solve_psd(filtered_cov, joint_cov[..., state, :]).transpose(-1, -2)   # (B, K, W, n)
        smooth_mean = joint_mean + (gain @ (mean - filtered_mean).unsqueeze(-1)).squeeze(-1)
        smooth_cov = joint_cov + gain @ (cov - filtered_cov) @ gain.transpose(-1, -2)
        smooth_cov = 0.5 * (smooth_cov + smooth_cov.transpose(-1, -2))
        out[t] = (smooth_mean, smooth_cov)
        mean, cov = smooth_mean[..., :n], smooth_cov[..., :n, :n]
    return out


def _input_columns(inputs: dict, keys: tuple, t: int, streams: int, dtype) -> torch.Tensor:
    """The inputs' values in ``a_t`` ``(B, U)``: ``(name, 0)`` reads frame ``t``, ``(name, 1)`` frame ``t - 1``."""
    parts = []
    for name, lag in keys:
        value = inputs[name]
        parts.append(value[:, t - lag] if t - lag >= 0 else torch.zeros_like(value[:, 0]))
    return torch.cat(parts, -1).to(dtype) if parts else torch.zeros(streams, 0, dtype=dtype)


def second_moments(smoothed: list, inputs: dict, keys: tuple) -> torch.Tensor:
    """``E[a_t a_t^T]`` ``(T, B, K, A, A)`` with ``a_t = (s_{t-1}, y_t, u_t, 1)``."""
    out = []
    for t, (mean, cov) in enumerate(smoothed):
        streams, configs = mean.shape[:2]
        known = _input_columns(inputs, keys, t, streams, mean.dtype)
        known = torch.cat([known, torch.ones(streams, 1, dtype=mean.dtype)], -1)[:, None].expand(
            streams, configs, -1)
        full_mean = torch.cat([mean, known], -1)
        pad = known.shape[-1]
        full_cov = torch.nn.functional.pad(cov, (0, pad, 0, pad))
        out.append(full_cov + full_mean.unsqueeze(-1) * full_mean.unsqueeze(-2))
    return torch.stack(out)


def pooled(moments: torch.Tensor, weights: torch.Tensor, counted: torch.Tensor, mode: torch.Tensor,
           num_modes: int) -> tuple:
    """``(S_step (M, A, A), n_step (M,), S_first (K, A, A), n_first (K,))`` from ``E[a a^T]`` ``(T, B, K, A, A)``.

    ``weights`` ``(B, K)`` = ``p(k | z_b)``; ``counted`` ``(T, B)`` bool (frames up to the last observed one);
    ``mode`` ``(T, K)`` the step mode of each configuration at each frame.
    """
    weight = weights[None] * counted[..., None].to(weights.dtype)                  # (T, B, K)
    per_frame = torch.einsum("tbk,tbkij->tkij", weight, moments)                  # (T, K, A, A)
    count = weight.sum(1)                                                          # (T, K)
    width = moments.shape[-1]
    step = torch.zeros(num_modes, width, width, dtype=moments.dtype)
    step_count = torch.zeros(num_modes, dtype=moments.dtype)
    index = mode[1:].reshape(-1).long()
    step.index_add_(0, index, per_frame[1:].reshape(-1, width, width))
    step_count.index_add_(0, index, count[1:].reshape(-1))
    return step, step_count, per_frame[0], count[0]


def last_observed(present: torch.Tensor) -> torch.Tensor:
    """``(T, B)`` bool: frame ``t`` is at or before stream ``b``'s last frame with an observed component."""
    any_present = present.any(-1)                                                  # (B, T)
    frames = any_present.shape[1]
    index = torch.arange(frames)
    last = torch.where(any_present, index, torch.full_like(index, -1)).amax(-1)   # (B,)
    return (index[:, None] <= last[None, :])


__all__ = ["SmoothedStatistics", "filtered_joints", "last_observed", "pooled", "second_moments",
           "smoothed_joints"]
