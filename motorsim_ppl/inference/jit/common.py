"""What every method's compiled kernels share, per stream: normalisation, resampling, CDF sampling, summaries.

Each function works on one stream ``b`` of the planned engine's buffers (``fused_buffers.Buffers``'
layout: values component-major, real ``(E + 1, B, P)`` with the ones row last, discrete ``(N, B, P)``
int64; log-weights ``(B, P)`` float64), so a method's frame kernel runs a stream from propagation to
resampling while its particles are in cache. All are ``@njit(cache=True)``: the first call ever compiles
them (seconds), later processes load them from ``__pycache__``. They are single-threaded: the engine's
torch generator draws the frame's normals and uniforms, these only read them.

The math, per stream with log-weights ``l_p``:

* ``normalise``: ``m = max_p l_p``, ``log Z = m + log sum_p exp(l_p - m)``, ``l_p -= log Z``, ``w_p = exp l_p``;
  a collapsed stream (``m = -inf``, or NaN) returns ``log Z`` non-finite and leaves its weights alone.
* ``systematic``: ancestors ``a_j = #{k < P - 1 : C_k <= (j + U) / P}`` with ``C`` the CDF of ``w`` (the
  grid of ``resampling.systematic``; round-off at the top lands on the last particle), one merge pass.
* ``discrete_value``: a row-offset flat CDF (``compiler/fused_plan.discrete_kernels``' layout: row ``r``
  spans ``[2 r, 2 r + 1.5]``, entries from the last value with mass on set to ``2 r + 1.5``) searched for
  the first entry above ``u + 2 r``: the value ``k`` with ``C_{r, k-1} <= u < C_{r, k}``.
* ``add_marginal``: ``2 n_k + m_k`` per value (``n_k`` particles, mass ``m_k``: ``fused_state.Slabs``).
* ``add_moments``: ``sum_p w_p y_p y_p^T`` over the real rows and the ones row, accumulated in float64.

Shapes: ``B`` streams, ``P`` particles, ``E`` real rows; ``weights`` ``(B, P)`` float64.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# Sums may be reassociated (so LLVM vectorises them): the same bits from run to run, not those of a serial sum.
# No "nnan"/"ninf": a collapsed stream's NaN and infinities must survive.
REASSOCIATE = {"reassoc", "contract", "nsz", "arcp"}


@njit(cache=True)
def normalise(log_weights, weights, b) -> float:
    """``log Z`` of stream ``b``; its log-weights normalised in place and their exponentials into ``weights[b]``."""
    num = log_weights.shape[1]
    row, out = log_weights[b], weights[b]
    peak = -math.inf
    for p in range(num):
        peak = max(peak, row[p])
    if not (peak > -math.inf) or peak == math.inf:   # every weight zero (or NaN, or an infinite one)
        return -math.inf if peak == -math.inf else math.nan
    total = 0.0
    for p in range(num):
        out[p] = math.exp(row[p] - peak)
        total += out[p]
    log_total = math.log(total)
    inverse = 1.0 / total
    for p in range(num):
        row[p] -= peak + log_total
        out[p] *= inverse
    return peak + log_total


@njit(cache=True, fastmath=REASSOCIATE)
def square_sum(weights, b) -> float:
    """``sum_p w_p^2`` of stream ``b`` (``1 / ESS``)."""
    total = 0.0
    for p in range(weights.shape[1]):
        total += weights[b, p] * weights[b, p]
    return total


@njit(cache=True)
def systematic(weights, b, offset, ancestors) -> None:
    """Systematic ancestors of stream ``b`` into ``ancestors[b]``, for the uniform ``offset`` in ``[0, 1)``."""
    num = weights.shape[1]
    k, cdf = 0, weights[b, 0]
    for j in range(num):
        point = (j + offset) / num
        while k < num - 1 and cdf <= point:
            k += 1
            cdf += weights[b, k]
        ancestors[b, j] = k


@njit(cache=True)
def identity(ancestors, b) -> None:
    for j in range(ancestors.shape[1]):
        ancestors[b, j] = j


@njit(cache=True)
def gather_rows(source, target, rows, b, ancestors) -> None:
    """``target[r, b, j] = source[r, b, ancestors[b, j]]`` for the first ``rows`` rows."""
    for r in range(rows):
        for j in range(ancestors.shape[1]):
            target[r, b, j] = source[r, b, ancestors[b, j]]


@njit(cache=True)
def joint_index(refs, start, count, discrete, cur, prev, b, out) -> None:
    """``out[p] = sum stride * value`` at each particle of stream ``b``: the joint index (a flat table's row) of
    the discrete parents in rows ``start:start + count`` of ``refs`` (``(lagged, slot, stride)`` each), read from
    ``discrete`` ``(2, N, B, P)``'s buffer ``prev`` where lagged, ``cur`` otherwise."""
    out[:] = 0
    for i in range(start, start + count):
        values, stride = discrete[prev if refs[i, 0] else cur, refs[i, 1], b], refs[i, 2]
        for p in range(out.shape[0]):
            out[p] += stride * values[p]


@njit(cache=True)
def discrete_value(flat, start, card, row, u) -> int:
    """The value drawn by uniform ``u`` from row ``row`` of the flat CDF at ``flat[start:]`` (``card`` values)."""
    low = start + row * card
    high = low + card - 1          # the row's last entry is 2 row + 1.5 > u + 2 row: always found by then
    point = u + 2.0 * row
    while low < high:
        middle = (low + high) // 2
        if flat[middle] > point:
            high = middle
        else:
            low = middle + 1
    return low - start - row * card


@njit(cache=True)
def add_marginal(marginal, b, offset, values, row, weights) -> None:
    """``marginal[b, offset + k] += 2 + w_p`` for each particle ``p`` of stream ``b`` with value ``k``."""
    for p in range(weights.shape[1]):
        marginal[b, offset + values[row, b, p]] += 2.0 + weights[b, p]


@njit(cache=True, fastmath=REASSOCIATE)
def add_moments(real, b, weights, out, accumulator) -> None:
    """``out[b] = sum_p w_p y_p y_p^T`` with ``y_p = real[:, b, p]`` (the ones row last gives the means).

    ``accumulator``: an ``(E + 1, E + 1)`` float64 scratch. Each entry of the upper triangle is one dot
    product over the stream's contiguous rows (the ones row's products are the weighted sums).
    """
    rows, num = real.shape[0], weights.shape[1]
    w = weights[b]
    for i in range(rows - 1):
        left = real[i, b]
        for j in range(i, rows - 1):
            right = real[j, b]
            total = 0.0
            for p in range(num):
                total += w[p] * left[p] * right[p]
            accumulator[i, j] = total
        total = 0.0
        for p in range(num):
            total += w[p] * left[p]
        accumulator[i, rows - 1] = total
    total = 0.0
    for p in range(num):
        total += w[p]
    accumulator[rows - 1, rows - 1] = total
    for i in range(rows):
        for j in range(i, rows):
            out[b, i, j] = accumulator[i, j]
            out[b, j, i] = accumulator[i, j]


@njit(cache=True)
def resample_stream(weights, log_weights, b, offset, ancestors) -> None:
    """Systematic resampling of stream ``b``: ancestors, and log-weights ``-log P``."""
    systematic(weights, b, offset, ancestors)
    level = -math.log(log_weights.shape[1])
    for p in range(log_weights.shape[1]):
        log_weights[b, p] = level


def scratch_moments(rows: int) -> np.ndarray:
    """The ``(E + 1, E + 1)`` float64 accumulator ``add_moments`` sums into."""
    return np.zeros((rows, rows), dtype=np.float64)


__all__ = ["add_marginal", "add_moments", "discrete_value", "gather_rows", "identity", "joint_index", "normalise",
           "resample_stream", "scratch_moments", "square_sum", "systematic"]
