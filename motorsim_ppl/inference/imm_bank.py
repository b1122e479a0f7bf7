"""The IMM filter (APPROXIMATE) on the Kalman bank's planned maps, batched over streams and modes, in numpy.

The same recursion as ``inference/imm.py`` (Blom & Bar-Shalom 1988), with
``w_i = p(k_{t-1} = i | z_0:t-1)`` and mode ``j``'s maps ``F_j, f_j, H_j`` (``Q_j = H_j H_j^T``)::

    c_j   = sum_i T_ij w_i,   mu_ij = T_ij w_i / c_j                      mixing
    m0_j  = sum_i mu_ij m_i,  P0_j = sum_i mu_ij (P_i + (m_i - m0_j)(m_i - m0_j)^T)
    one square-root Kalman step per mode from N(m0_j, P0_j)               (as ``kalman_bank``)
    w'_j  ∝ c_j p(z_t | j),   log p(z_t | z_0:t-1) ≈ log sum_j c_j p(z_t | j)

in square-root form: ``P0_j``'s factor is the LQ factor of the columns
``[sqrt(mu_ij) R_i, sqrt(mu_ij) (m_i - m0_j)]_i``, never a covariance sum. The mixing makes
the covariances depend on the data, so nothing is shared across streams here (unlike the
exact bank); a frame is a handful of batched operations over ``(B, K)``. A mode no previous
mode can reach (``c_j = 0``) keeps its own Gaussian.

Shapes: ``B`` streams, ``K`` modes, ``N`` block dims, ``d`` observed, ``n`` latent state dims.
Nothing here imports ``motorsim_ppl.graph``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import InferenceError
from .kalman_bank import lq_lower

LOG_2PI = math.log(2 * math.pi)


class IMMFiltered(NamedTuple):
    """``log_weights`` ``(T, B, K)`` normalised mode posteriors; ``log_increments`` ``(T, B)``;
    ``mean`` ``(T, B, K, n)`` and ``cov`` ``(T, B, K, n, n)`` per-mode filtered moments."""

    log_weights: np.ndarray
    log_increments: np.ndarray
    mean: np.ndarray
    cov: np.ndarray


def _mix(log_weights, mean, factor, log_transition):
    """IMM interaction: ``(log c (B, K), m0 (B, K, n), factor of P0 (B, K, n, n))``."""
    log_joint = log_weights[:, :, None] + log_transition[None]                     # (B, i, j)
    top = log_joint.max(1, keepdims=True)
    safe_top = np.where(np.isfinite(top), top, 0.0)
    scaled = np.exp(log_joint - safe_top)
    total = scaled.sum(1, keepdims=True)
    with np.errstate(divide="ignore"):
        log_predicted = (np.log(total) + safe_top)[:, 0]                            # (B, j)
    reachable = total[:, 0] > 0
    mix = np.where(reachable[:, None, :], scaled / np.where(total > 0, total, 1.0),
                   np.eye(scaled.shape[-1])[None])                                  # (B, i, j)
    mixed = np.einsum("bij,bin->bjn", mix, mean)
    root = np.sqrt(mix)                                                             # (B, i, j)
    spread = mean[:, :, None, :] - mixed[:, None, :, :]                             # (B, i, j, n)
    # Columns of P0_j's factor: sqrt(mu_ij) R_i and sqrt(mu_ij) (m_i - m0_j), for every i.
    blocks = root[..., None, None] * factor[:, :, None]                             # (B, i, j, n, n)
    shifts = (root[..., None] * spread)[..., None]                                  # (B, i, j, n, 1)
    columns = np.concatenate([blocks, shifts], -1).transpose(0, 2, 3, 1, 4)         # (B, j, n, i, n + 1)
    columns = columns.reshape(*columns.shape[:3], -1)
    return log_predicted, mixed, lq_lower([columns])


def imm_filter(first, step, log_prior, log_transition, values, present, num_observed, first_absent=None):
    """Run the IMM filter on planned maps.

    Parameters
    ----------
    first, step : ``(F (K, N, n), f (K, N), H (K, N, N_h))`` slice-0 and step maps per mode (observed
        rows first; ``F`` of slice 0 is unused).
    log_prior : ``(K,)``; ``log_transition`` ``(K, K)`` indexed ``[previous, current]``.
    values : ``(T, B, d)`` observations (zero where missing); ``present`` ``(T, B, d)`` bool.
    first_absent : ``(n,)`` bool, latent dims with no slice-0 value (unit rows at frame 0).
    """
    d = num_observed
    frames, streams = values.shape[:2]
    num_latent = step[0].shape[-1]
    eye = np.eye(d + num_latent)
    absent = np.zeros(d + num_latent, dtype=bool)
    if first_absent is not None:
        absent[d:] = first_absent
    log_weights = np.broadcast_to(log_prior, (streams, len(log_prior)))
    mean = factor = None
    out = []
    for t in range(frames):
        maps = first if t == 0 else step
        if t == 0:
            log_predicted = log_weights
            prior_mean = np.broadcast_to(maps[1], (streams, *maps[1].shape))           # (B, K, N)
            pieces = [np.broadcast_to(maps[2], (streams, *maps[2].shape))]
        else:
            log_predicted, mixed, mixed_factor = _mix(log_weights, mean, factor, log_transition)
            prior_mean = (maps[0][None] @ mixed[..., None])[..., 0] + maps[1][None]
            pieces = [maps[0][None] @ mixed_factor, np.broadcast_to(maps[2], (streams, *maps[2].shape))]
        seen = np.concatenate([present[t], np.ones((streams, num_latent), dtype=bool)], -1)
        if t == 0:
            seen = seen & ~absent
        if not seen.all():
            rows = seen[:, None, :, None]
            unit = np.broadcast_to((~seen)[:, None, :, None] * eye, (*pieces[0].shape[:-1], len(eye)))
            pieces = [p * rows for p in pieces] + [unit]
        lower = lq_lower(pieces)                                          # (B, K, N, N)
        observed = lower[..., :d, :d]
        residual = (values[t][:, None, :] - prior_mean[..., :d]) * present[t][:, None, :]
        whitened = np.linalg.solve(observed, residual[..., None])[..., 0] if d else residual
        log_likelihood = -0.5 * (whitened * whitened).sum(-1) - np.log(np.abs(
            np.diagonal(observed, axis1=-2, axis2=-1))).sum(-1) - 0.5 * LOG_2PI * present[t].sum(-1)[:, None]
        mean = prior_mean[..., d:] + (lower[..., d:, :d] @ whitened[..., None])[..., 0]
        factor = lower[..., d:, d:]
        log_joint = log_predicted + log_likelihood
        top = log_joint.max(-1, keepdims=True)
        if not np.isfinite(top).all():
            stream = int(np.flatnonzero(~np.isfinite(top[:, 0]))[0])
            raise InferenceError(f"frame {t}: no mode of the IMM filter explains the observation of stream "
                                 f"{stream}; check the observation at frame {t} or widen the noise")
        increment = (np.log(np.exp(log_joint - top).sum(-1, keepdims=True)) + top)[:, 0]
        log_weights = log_joint - increment[:, None]
        out.append((log_weights, increment, mean, factor @ factor.swapaxes(-1, -2)))
    return IMMFiltered(*(np.stack([o[i] for o in out]) for i in range(4)))


__all__ = ["IMMFiltered", "imm_filter"]
