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

Smoothing (``imm_smooth``) is a backward pass over the filter's per-mode Gaussians, APPROXIMATE
in the same way (it merges each mode's mixture into one Gaussian). With the filtered per-mode
moments ``(m_t^j, P_t^j)``, weights ``w_t(j)`` and the smoothed ones of frame ``t + 1``
(``M_{t+1}(k)``, ``m'^k``, ``P'^k``)::

    a^jk  = F_k m_t^j + f_k,   S^jk = F_k P_t^j F_k^T + Q_k               predicted, latent rows
    J^jk  = P_t^j F_k^T (S^jk)^{-1}                                      one RTS gain per mode pair
    m^jk  = m_t^j + J^jk (m'^k - a^jk),   P^jk = P_t^j + J^jk (P'^k - S^jk) J^jk^T
    p(j | k, z_0:T-1) ~= w_t(j) T_jk N(m'^k; a^jk, S^jk) / (sum over j of the same)
    p(j, k | z_0:T-1) = M_{t+1}(k) p(j | k, z_0:T-1),   M_t(j) = sum_k p(j, k | z_0:T-1)
    (m'^j, P'^j) = moments of sum_k p(k | j, z_0:T-1) N(m^jk, P^jk)

The mode weights are Barber's expectation correction (2006, "mean" approximation: the smoothed
``x_{t+1}`` given ``k`` is taken at its mean ``m'^k``). ``backward="kim"`` drops the Gaussian factor,
Kim's (1994; Murphy 1998, "Switching Kalman filters", §4) assumption that ``k_t`` is independent of
``z_{t+1:}`` given ``k_{t+1}``: wrong when the mode drives the dynamics, as a manoeuvre does. Against
enumeration of every mode path (3 modes, 8 frames, 6 clips of ``models/manoeuvring``) the mean
TV of the smoothed mode marginal is 0.002-0.154 with the correction and 0.026-0.28 with Kim's.

Where the IMM is exact (one mode, or a mode that never switches) this is the bank's RTS smoother.

Shapes: ``B`` streams, ``K`` modes, ``N`` block dims, ``d`` observed, ``n`` latent state dims.
Nothing here imports ``motorsim_ppl.graph``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import InferenceError, ModelError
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


def _log_normalised(log_values: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """``(log sum exp along axis (keepdims), log_values minus it)``; an all ``-inf`` slice stays ``-inf``."""
    top = log_values.max(axis, keepdims=True)
    safe = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        total = np.log(np.exp(log_values - safe).sum(axis, keepdims=True)) + safe
    return total, np.where(np.isfinite(total), log_values - np.where(np.isfinite(total), total, 0.0), -np.inf)


def _pair_gains(mean, cov, transition, offset, noise):
    """Per mode pair ``(j, k)``: ``(a^jk (B, j, k, n), S^jk (B, j, k, n, n), J^jk (B, j, k, n, n))``.

    A singular ``S`` (a deterministic latent) takes the pseudo-inverse, as the bank's RTS does.
    """
    ahead = np.einsum("kac,bjc->bjka", transition, mean) + offset
    spread = np.einsum("kac,bjcd->bjkad", transition, cov)                        # F_k P_t^j
    predicted = np.einsum("bjkad,ked->bjkae", spread, transition) + noise
    predicted = 0.5 * (predicted + predicted.swapaxes(-1, -2))
    try:
        gain = np.linalg.solve(predicted, spread).swapaxes(-1, -2)                # (S^-1 F P)^T = P F^T S^-1
    except np.linalg.LinAlgError:
        gain = (np.linalg.pinv(predicted, hermitian=True) @ spread).swapaxes(-1, -2)
    return ahead, predicted, gain


def _log_density(residual, cov):
    """``log N(residual; 0, cov)`` up to a constant, ``(...)``; zero where ``cov`` is singular (a deterministic
    latent has no density to weigh the modes by: those pairs keep Kim's weights)."""
    sign, log_det = np.linalg.slogdet(cov)
    regular = sign > 0
    safe = np.where(regular[..., None, None], cov, np.eye(cov.shape[-1]))
    solved = np.linalg.solve(safe, residual[..., None])[..., 0]
    return np.where(regular, -0.5 * (residual * solved).sum(-1) - 0.5 * np.where(regular, log_det, 0.0), 0.0)


def _backward_step(log_weights, mean, cov, later, step_maps, log_transition, correct: bool):
    """One frame of the backward pass: ``(log M_t (B, K), m'_t (B, K, n), P'_t (B, K, n, n))``;
    ``correct``: Barber's expectation correction of the mode weights, else Kim's."""
    later_log_weights, later_mean, later_cov = later
    ahead, predicted, gain = _pair_gains(mean, cov, *step_maps)
    pair_mean = mean[:, :, None] + (gain @ (later_mean[:, None] - ahead)[..., None])[..., 0]
    pair_cov = cov[:, :, None] + gain @ (later_cov[:, None] - predicted) @ gain.swapaxes(-1, -2)
    # Kim: p(k_t = j | k_t+1 = k, z_0:t) = w_t(j) T_jk / c_k, then times M_t+1(k).
    log_backward = log_weights[:, :, None] + log_transition[None]
    if correct:
        log_backward = log_backward + _log_density(later_mean[:, None] - ahead, predicted)
    _, backward = _log_normalised(log_backward, 1)
    log_pair = backward + later_log_weights[:, None, :]                            # (B, j, k)
    log_smoothed, log_given = _log_normalised(log_pair, 2)                         # p(k | j, z_0:T-1)
    given = np.exp(log_given)
    # A mode with no smoothed mass gets its own pair's moments (any finite Gaussian serves: weight 0).
    given = np.where(np.isfinite(log_smoothed), given, np.eye(given.shape[-1])[None])
    smoothed_mean = np.einsum("bjk,bjkn->bjn", given, pair_mean)
    centred = pair_mean - smoothed_mean[:, :, None]
    smoothed_cov = np.einsum("bjk,bjknm->bjnm", given, pair_cov + centred[..., None] * centred[..., None, :])
    return log_smoothed[..., 0], smoothed_mean, 0.5 * (smoothed_cov + smoothed_cov.swapaxes(-1, -2))


BACKWARD_PASSES = ("expectation_correction", "kim")


def imm_smooth(filtered: IMMFiltered, step, log_transition, num_observed: int,
               backward: str = "expectation_correction") -> IMMFiltered:
    """The backward pass over an ``imm_filter`` run (APPROXIMATE; see the module docstring).

    Parameters
    ----------
    filtered : what ``imm_filter`` returned.
    step : ``(F (K, N, n), f (K, N), H (K, N, N_h))`` the step maps per mode (observed rows first).
    log_transition : ``(K, K)`` indexed ``[previous, current]``.
    backward : ``"expectation_correction"`` (Barber 2006, the default) or ``"kim"`` (Kim 1994).

    Returns an ``IMMFiltered`` whose ``log_weights`` are the smoothed ``log p(k_t | z_0:T-1)`` and
    ``mean``/``cov`` the smoothed per-mode moments; ``log_increments`` are the filter's.
    Shapes: as ``IMMFiltered``.
    """
    if backward not in BACKWARD_PASSES:
        raise ModelError(f"backward must be one of {BACKWARD_PASSES}, got {backward!r}")
    d = num_observed
    noise = step[2] @ step[2].swapaxes(-1, -2)
    step_maps = (step[0][:, d:], step[1][:, d:], noise[:, d:, d:][None, None])
    later = (filtered.log_weights[-1], filtered.mean[-1], filtered.cov[-1])
    out = [later]
    for t in range(filtered.mean.shape[0] - 2, -1, -1):
        later = _backward_step(filtered.log_weights[t], filtered.mean[t], filtered.cov[t], later, step_maps,
                               log_transition, backward == "expectation_correction")
        out.append(later)
    log_weights, mean, cov = (np.stack([o[i] for o in out[::-1]]) for i in range(3))
    return IMMFiltered(log_weights, filtered.log_increments, mean, cov)


__all__ = ["BACKWARD_PASSES", "IMMFiltered", "imm_filter", "imm_smooth"]
