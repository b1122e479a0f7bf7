"""A bank of Kalman filters run as one batched recursion over configurations and streams.

Every configuration ``k`` of the discrete latents (a goal, a context, a clock
value ...) makes the real nodes a linear-Gaussian state-space model. Stacking the
real nodes of one slice into ``y_t`` (observed components first, then the latent
state ``s_t``)::

    y_t = F_t s_{t-1} + f_t + e_t,     e_t ~ N(0, Q_t),     y_t = (z_t, s_t)

The filter for configuration ``k`` is the textbook recursion in covariance form
with a Cholesky-factored innovation (Grewal & Andrews 2015, §6; no explicit
inverse of a covariance)::

    Sigma_t = F_t P_{t-1} F_t^T + Q_t               joint predictive covariance of y_t
    L_t L_t^T = Sigma_zz                             innovation covariance, Cholesky
    W_t = L_t^{-1} Sigma_zs                          (triangular solve)
    P_t = Sigma_ss - W_t^T W_t                       filtered covariance of s_t
    r_t = z_t - F_z m_{t-1} - f_z,   w_t = L_t^{-1} r_t
    m_t = F_s m_{t-1} + f_s + W_t^T w_t              filtered mean of s_t
    log p(z_t | z_0:t-1, k) = -1/2 (|w_t|^2 + 2 log|diag L_t| + d_t log 2 pi)

Why it is fast: the covariance half (``Sigma``, ``L``, ``W``, ``P``) does not
depend on the data. It is computed once per *class* -- configurations with the
same ``(F_t, Q_t)`` sequence times streams with the same missing pattern
(``G x U`` filters; one for the reaching model with a shared gain) -- and stops
being recomputed once it reaches its fixed point (a time-invariant model with an
unchanged missing pattern converges geometrically; ``steady_tolerance``). The mean
half is then linear, ``m_t = A_t m_{t-1} + c_t``, with every ``c_t`` formed for all
frames at once: each frame costs one batched matrix product over ``(B, K)``.

Missing components (``present`` false) get unit innovation variance and no
correlation, so they add exactly zero to the log-likelihood and to the update.
Frame 0 has no previous slice: ``F_0 = 0`` and ``f_0, Q_0`` hold the slice-0 prior.

The same code runs on numpy (``backend="numpy"``: float64 on the CPU, the fastest
for small problems, no gradients) and on torch (``backend="torch"``: any device,
differentiable by autograd with respect to every input). Nothing here imports
``motorsim_ppl.graph``; ``motorsim_ppl.compiler.exact`` plans the matrices from a declaration. The primitives
of each backend are in ``bank_ops.py``.

Shapes: ``T`` frames, ``B`` streams, ``K`` configurations, ``G`` covariance
classes of configurations, ``U`` missing-pattern classes of streams, ``N`` block
dims, ``d`` observed components (the first ``d`` of ``N``), ``n = N - d`` latent
state dims.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from .bank_ops import NumpyOps, TorchOps, backend_ops, lq_lower  # noqa: F401 (importable here)

LOG_2PI = math.log(2 * math.pi)
# Floor on |diag L_t| (as inference/gaussian.py): a zero-variance observed component gets a vanishing width.
DIAGONAL_FLOOR = 1e-150


class BankModel(NamedTuple):
    """Per-frame linear-Gaussian maps of a bank (see the module docstring).

    ``transition`` ``(T, G, N, n)`` and ``noise_factor`` ``(T, G, N, N)`` per covariance class, or
    ``(T, U, G, N, n)``, ``(T, U, G, N, N)`` per stream class too (a discrete input picks the maps
    stream by stream: the classes ``U`` are then (input sequence, missing pattern) pairs);
    ``offset`` ``(T, B|1, K, N)`` per configuration (and stream, with inputs); ``class_of`` ``(K,)`` int,
    the class of each configuration; ``num_observed`` ``d``.
    """

    transition: object
    noise_factor: object
    offset: object
    class_of: np.ndarray
    num_observed: int
    repeats: np.ndarray | None = None   # (T,) bool: frame t has the same F, Q as t - 1 (None: work it out)
    first_absent: np.ndarray | None = None   # (n,) bool: latent dims with no slice-0 value


class BankFiltered(NamedTuple):
    """What ``bank_filter`` returns (arrays of the backend used).

    ``log_likelihood`` ``(T, B, K)``: ``log p(z_t | z_0:t-1, k)``; ``mean`` ``(T, B, K, n)``
    filtered means; ``cov`` ``(T, U, G, n, n)`` filtered covariances; ``predicted_cov``
    ``(T, U, G, n, n)`` the latent block of ``Sigma_t`` (for smoothing); ``stream_class``
    ``(B,)`` the missing-pattern class of each stream.
    """

    log_likelihood: object
    mean: object
    cov: object
    predicted_cov: object
    stream_class: np.ndarray


def per_stream(maps):
    """``(T, U|1, G, ...)``: a ``BankModel``'s ``transition`` or ``noise_factor`` with its stream-class axis."""
    return maps if maps.ndim == 5 else maps[:, None]


def pattern_classes(present: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group streams by missing pattern: ``(patterns (U, T, d) bool, stream_class (B,))``."""
    streams = present.shape[0]
    flat = present.reshape(streams, -1)
    if streams == 1 or bool((flat == flat[:1]).all()):
        return present[:1], np.zeros(streams, dtype=np.int64)
    patterns, stream_class = np.unique(flat, axis=0, return_inverse=True)
    return patterns.reshape(-1, *present.shape[1:]), stream_class.reshape(-1)


def with_offset(model: BankModel, offset) -> BankModel:
    """``model`` with another ``offset`` (a run's inputs add to the planned one)."""
    return BankModel(model.transition, model.noise_factor, offset, model.class_of, model.num_observed, model.repeats,
                     model.first_absent)


def repeated_maps(model: BankModel) -> np.ndarray:
    """``(T,)`` bool: frame ``t`` has the same ``F, Q`` as frame ``t - 1`` (frame 0: false)."""
    frames = model.transition.shape[0]
    same = np.zeros(frames, dtype=bool)
    if frames < 2:
        return same
    transition = model.transition
    if isinstance(transition, torch.Tensor):
        transition, noise = transition.detach(), model.noise_factor.detach()
        equal_f = (transition[1:] == transition[:-1]).flatten(1).all(1).cpu().numpy()
        equal_q = (noise[1:] == noise[:-1]).flatten(1).all(1).cpu().numpy()
    else:
        noise = model.noise_factor
        equal_f = (transition[1:] == transition[:-1]).reshape(frames - 1, -1).all(1)
        equal_q = (noise[1:] == noise[:-1]).reshape(frames - 1, -1).all(1)
    same[1:] = equal_f & equal_q
    return same


def _same_inputs(model: BankModel, patterns: np.ndarray) -> np.ndarray:
    """``(T,)`` bool: frame ``t`` has the same ``F, Q`` and missing pattern as frame ``t - 1``."""
    same = repeated_maps(model) if model.repeats is None else model.repeats.copy()
    same[1:] &= (patterns[:, 1:] == patterns[:, :-1]).all(axis=(0, 2))
    return same


def covariance_recursion(model: BankModel, patterns: np.ndarray, ops, steady_tolerance: float = 1e-15,
                         initial=None):
    """The data-independent half: ``(L, W, P, Sigma_ss)`` per frame, each ``(T, U, G, ...)``, and the last ``R``.

    Square-root (array) form, as ``inference/gaussian.py``'s kernels: with ``P_{t-1} = R R^T`` and
    the noise factor ``H_t`` (``Q_t = H_t H_t^T``), the LQ factorisation of ``[F_t R, H_t]``
    (observed rows first) is

        [F_t R, H_t] = [[L_t, 0], [W_t^T, R_t]] Q,     P_t = R_t R_t^T,

    so ``L_t L_t^T = Sigma_zz``, ``W_t^T = Sigma_sz L_t^{-T}`` and ``R_t R_t^T = Sigma_ss - W_t^T W_t``
    without forming a covariance: rounding acts on factors, whose condition number is the
    square root of the covariance's (a prior sd of 1e6 seen by sensors of sd 0.1 keeps full
    precision). Missing components become private unit rows (they decouple and whiten to
    zero). ``patterns`` ``(U, T, d)`` bool. Once ``R`` changes by less than ``steady_tolerance``
    (relative, max norm) between two frames with the same inputs, the recursion is at its
    fixed point and the frames that follow with the same inputs reuse it. ``initial``: the
    factor ``R`` before frame 0 of ``model`` ``(U, G, n, n)`` (online steps; ``None``: none).
    """
    frames, d = patterns.shape[1], model.num_observed
    num_latent = model.transition.shape[-1]
    like = model.noise_factor
    full = np.concatenate([patterns, np.ones((*patterns.shape[:2], num_latent), dtype=bool)], -1)
    present = ops.asarray(full.transpose(1, 0, 2), like)                           # (T, U, N)
    private = (1 - present)[..., None] * ops.asarray(np.eye(d + num_latent), like)  # (T, U, N, N)
    any_missing = ~patterns.all(axis=(0, 2))
    # Latent dims with no slice-0 value get a private unit row at frame 0: nothing reads them,
    # and the factorisation stays full rank (its gradient is then defined).
    if initial is None and model.first_absent is not None and model.first_absent.any():
        absent = np.concatenate([np.zeros(d, dtype=bool), model.first_absent])
        private[0] = private[0] + ops.asarray(np.diag(absent.astype(float)), like)
        present[0] = present[0] * ops.asarray((~absent).astype(float), like)
        any_missing[0] = True
    same = _same_inputs(model, patterns)
    noise_all = per_stream(model.noise_factor)                                       # (T, U|1, G, N, K)
    factor = initial if initial is not None else ops.zeros(
        (patterns.shape[0], model.transition.shape[-3], num_latent, num_latent), like)
    out, steady, t = [], False, 0
    changes = np.append(np.flatnonzero(~same), frames)                            # frames with new inputs
    while t < frames:
        if steady and same[t]:
            until = int(changes[np.searchsorted(changes, t)])
            out[-1][1] += until - t                  # the fixed point serves the whole run of frames
            t, steady = until, False
            continue
        spread = model.transition[t] @ factor                                       # F R (U, G, N, n)
        noise = noise_all[t]
        if any_missing[t]:
            rows = present[t][:, None, :, None]
            shape = (*spread.shape[:-1], private.shape[-1])
            unit = (private[t][:, None].expand(shape) if ops is TorchOps else
                    np.broadcast_to(private[t][:, None], shape))
            pieces = [spread * rows, noise * rows, unit]
        else:
            if noise.shape[0] != spread.shape[0]:               # several missing-pattern classes
                noise = (noise.expand(*spread.shape[:-1], noise.shape[-1]) if ops is TorchOps else
                         np.broadcast_to(noise, (*spread.shape[:-1], noise.shape[-1])))
            pieces = [spread, noise]
        lower = ops.lower_factor(pieces)
        previous, factor = factor, lower[..., d:, d:]
        out.append([lower, 1])
        steady = bool(same[t]) and ops.max_abs(factor - previous) <= steady_tolerance * ops.max_abs(factor)
        t += 1
    lower = ops.repeat_cat(out)
    last, factor = factor, lower[..., d:, d:]
    observed = lower[..., :d, :d]
    floor = ops.abs(ops.diagonal(observed)) < DIAGONAL_FLOOR
    if bool(floor.any()):
        # A noiseless sensor of a deterministic quantity: a finite, vanishing width, not a division by 0.
        observed = observed + ops.diag_embed(floor * DIAGONAL_FLOOR)
    cross = lower[..., d:, :d]
    cov = factor @ factor.swapaxes(-1, -2)
    return observed, cross.swapaxes(-1, -2), cov, cross @ cross.swapaxes(-1, -2) + cov, last


def _pairs(x, stream_class, class_of, streams: int, configs: int):
    """Index ``(T, U, G, ...)`` by each stream's and configuration's class -> broadcastable to ``(T, B, K, ...)``."""
    if x.shape[1] > 1:
        x = x[:, stream_class]
    if x.shape[2] > 1:
        x = x[:, :, class_of]
    return x


def apply_classes(matrix, vectors, stream_class, class_of):
    """``matrix[t, u(b), g(k)] @ vectors[t, b, k]``: ``(T, U, G, r, c)`` x ``(T, B, K, c)`` -> ``(T, B, K, r)``.

    Shared matrices (one class of each kind) become one ``(B K, c) @ (c, r)`` product per
    frame, the common case, instead of ``B K`` tiny ones.
    """
    frames, streams, configs, width = vectors.shape
    U, G = matrix.shape[1], matrix.shape[2]
    if U == 1 and G == 1:
        return (vectors.reshape(frames, streams * configs, width) @ matrix[:, 0, 0].swapaxes(-1, -2)).reshape(
            frames, streams, configs, -1)
    if G == 1:
        return vectors @ matrix[:, stream_class, 0].swapaxes(-1, -2)               # per (t, b): (K, c) @ (c, r)
    if U == 1:
        out = vectors.swapaxes(1, 2) @ matrix[:, 0, class_of].swapaxes(-1, -2)     # per (t, k): (B, c) @ (c, r)
        return out.swapaxes(1, 2)
    return (matrix[:, stream_class][:, :, class_of] @ vectors[..., None])[..., 0]


class BankGains(NamedTuple):
    """The data-independent half of a run, each ``(T, U, G, ...)``: ``lower`` ``L_t``, ``cov`` ``P_t``,
    ``predicted`` the latent block of ``Sigma_t``, ``whiten`` ``L_t^{-1}``, ``kalman`` ``W_t^T L_t^{-1}``
    ``(n, d)`` and ``mean_map`` ``A_t = F_s - K_t F_z`` ``(n, n)``."""

    lower: object
    cov: object
    predicted: object
    whiten: object
    kalman: object
    mean_map: object
    factor: object = None   # (U, G, n, n) the square-root factor R of the last frame's P (None: covariance form)


class BankBlock(NamedTuple):
    """Frames ``start:stop`` of a run: ``log_likelihood`` ``(C, B, K)``, filtered ``mean`` ``(C, B, K, n)``."""

    start: int
    stop: int
    log_likelihood: object
    mean: object


def bank_gains(model: BankModel, patterns: np.ndarray, ops, steady_tolerance: float = 1e-15,
               initial=None) -> BankGains:
    """``covariance_recursion`` plus the gains and mean maps derived from it, for every frame at once."""
    d = model.num_observed
    lower, gain, cov, predicted, factor = covariance_recursion(model, patterns, ops, steady_tolerance, initial)
    eye = ops.asarray(np.eye(d), lower)
    whiten = ops.solve_lower(lower, eye.expand(lower.shape) if ops is TorchOps else eye)
    kalman = gain.swapaxes(-1, -2) @ whiten
    transition = per_stream(model.transition)                                         # (T, U|1, G, N, n)
    return BankGains(lower, cov, predicted, whiten, kalman, transition[..., d:, :] - kalman @ transition[..., :d, :],
                     factor)


def bank_blocks(model: BankModel, gains: BankGains, values, patterns: np.ndarray, stream_class: np.ndarray, ops,
                block_elements: int = 1 << 16, last=None):
    """The mean half, a block of frames at a time (yields ``BankBlock``).

    Within a block every step but the scan ``m_t = A_t m_{t-1} + c_t`` is one batched
    operation over its frames; blocks hold about ``block_elements`` numbers per array, so
    a run over many streams and configurations stays in cache instead of streaming
    ``(T, B, K, n)`` temporaries through memory.
    """
    d, class_of = model.num_observed, model.class_of
    frames, streams = values.shape[0], values.shape[1]
    configs, width = model.offset.shape[2], model.transition.shape[-1]
    present_all = ops.asarray(patterns.transpose(1, 0, 2), values)[:, stream_class][:, :, None]   # (T, B, 1, d)
    complete = bool(patterns.all())                 # nothing missing: the masks multiply by one, skip them
    log_det_all = ops.log(ops.abs(ops.diagonal(gains.lower))).sum(-1)                  # (T, U, G); missing: log 1
    # The per-frame constant of the log-likelihood: -(log det L_t + d_t log(2 pi) / 2), (T, B|1, K|1).
    constant = -(_pairs(log_det_all[..., None], stream_class, class_of, 0, 0)[..., 0]
                 + 0.5 * LOG_2PI * present_all.sum(-1))
    size = max(1, block_elements // max(1, streams * configs * width))
    for start in range(0, frames, size):
        stop = min(frames, start + size)
        frame = slice(start, stop)
        present = present_all[frame]
        # z_t - f_z, zero where missing; then c_t = f_s + K_t (z_t - f_z).
        innovation = values[frame, :, None, :] - model.offset[frame][..., :d]
        if not complete:
            innovation = innovation * present
        drive = model.offset[frame][..., d:] + apply_classes(gains.kalman[frame], innovation, stream_class,
                                                                 class_of)
        previous, mean = _mean_scan(gains.mean_map[frame], drive, last, stream_class, class_of, ops)
        # r_t = z_t - F_z m_{t-1} - f_z, whitened by L_t^-1 (frame 0: F_z = 0, no previous mean).
        predicted = apply_classes(per_stream(model.transition)[frame][..., :d, :], previous, stream_class,
                                  class_of)
        residual = innovation - (predicted if complete else predicted * present)
        whitened = apply_classes(gains.whiten[frame], residual, stream_class, class_of)
        log_likelihood = constant[frame] - 0.5 * ops.sum_squares(whitened)
        last = mean[-1]
        yield BankBlock(start, stop, log_likelihood, mean)


def bank_filter(model: BankModel, values, patterns: np.ndarray, stream_class: np.ndarray, backend: str = "numpy",
                steady_tolerance: float = 1e-15, block_elements: int = 1 << 16) -> BankFiltered:
    """Filter every configuration of every stream (all frames' means kept).

    Parameters
    ----------
    model : the per-frame maps (arrays of the backend).
    values : ``(T, B, d)`` observations, zero where missing (arrays of the backend).
    patterns, stream_class : from ``pattern_classes`` of the ``(B, T, d)`` presence mask.

    Shapes: see ``BankFiltered``.
    """
    ops = backend_ops(backend)
    gains = bank_gains(model, patterns, ops, steady_tolerance)
    blocks = list(bank_blocks(model, gains, values, patterns, stream_class, ops, block_elements))
    cat = np.concatenate if ops is NumpyOps else torch.cat
    log_likelihood = cat([b.log_likelihood for b in blocks]) if len(blocks) > 1 else blocks[0].log_likelihood
    mean = cat([b.mean for b in blocks]) if len(blocks) > 1 else blocks[0].mean
    return BankFiltered(log_likelihood, mean, gains.cov, gains.predicted, stream_class)


def _mean_scan(mean_map, drive, last, stream_class, class_of, ops):
    """``m_t = A_t m_{t-1} + c_t`` over a block: ``(previous means, means)``, each ``(C, B, K, n)``.

    ``last`` is the mean before the block (``None`` at frame 0, where ``m_0 = c_0``). numpy
    writes into one buffer whose shifted views are both results; torch stacks (autograd).
    """
    frames, streams, configs, width = drive.shape
    shared = mean_map.shape[1] == 1 and mean_map.shape[2] == 1
    if shared:
        drive = drive.reshape(frames, streams * configs, width)
        maps = mean_map[:, 0, 0].swapaxes(-1, -2)
        last = None if last is None else last.reshape(streams * configs, width)

    def step(t, previous):
        if shared:
            return previous @ maps[t] + drive[t]
        return apply_classes(mean_map[t:t + 1], previous[None], stream_class, class_of)[0] + drive[t]

    if ops is NumpyOps:
        buffer = np.empty((frames + 1, *drive.shape[1:]))
        buffer[0] = 0.0 if last is None else last
        for t in range(frames):
            if t == 0 and last is None:
                buffer[1] = drive[0]
            elif shared:                                 # in place: no temporaries of (B K, n)
                np.matmul(buffer[t], maps[t], out=buffer[t + 1])
                buffer[t + 1] += drive[t]
            else:
                buffer[t + 1] = step(t, buffer[t])
        previous, mean = buffer[:-1], buffer[1:]
    else:
        means = [drive[0] if last is None else step(0, last)]
        for t in range(1, frames):
            means.append(step(t, means[-1]))
        mean = torch.stack(means)
        first = torch.zeros_like(mean[:1]) if last is None else last.unsqueeze(0)
        previous = torch.cat([first, mean[:-1]])
    if shared:
        previous, mean = (x.reshape(frames, streams, configs, width) for x in (previous, mean))
    return previous, mean


def logsumexp(x, axis: int, ops):
    """``log sum exp`` along ``axis`` for either backend, ``-inf`` rows kept."""
    if ops is TorchOps:
        return torch.logsumexp(x, axis)
    top = np.max(x, axis=axis, keepdims=True)
    safe = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(divide="ignore"):
        return (np.log(np.exp(x - safe).sum(axis, keepdims=True)) + safe).squeeze(axis)


__all__ = ["BankBlock", "BankFiltered", "BankGains", "BankModel", "apply_classes", "backend_ops", "bank_blocks",
           "bank_filter", "bank_gains", "covariance_recursion", "logsumexp",
           "lq_lower", "pattern_classes", "per_stream", "repeated_maps", "with_offset"]
