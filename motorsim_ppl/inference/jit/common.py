"""What every method's compiled kernels share, per stream: normalisation, resampling, CDF sampling, summaries.

A method's frame kernel runs one stream ``b`` at a time from propagation to resampling while its
particles are in cache, on the planned engine's buffers (``fused_buffers.Buffers``' layout: values
component-major, real ``(E + 1, B, P)`` with the ones row last, discrete ``(N, B, P)`` int64), so these
take a stream's rows as 1-D views (``log_weights[b]``, a ``(P,)`` weights scratch) or the 3-D values
with ``b``. All are ``@njit(cache=True)``: the first call ever compiles them (seconds), later processes
load them from ``__pycache__``. They are single-threaded: the engine's torch generator draws the
frame's normals and uniforms, these only read them.

The math, per stream with log-weights ``l_p``:

* ``normalise``: ``m = max_p l_p``, ``log Z = m + log sum_p exp(l_p - m)``, ``l_p -= log Z``, ``w_p = exp l_p``,
  and ``sum_p w_p^2`` (``1 / ESS``); a collapsed stream (``m = -inf``, or NaN) returns ``log Z`` non-finite
  and leaves its weights alone.
* ``systematic``: ancestors ``a_j = #{k < P - 1 : C_k <= (j + U) / P}`` with ``C`` the CDF of ``w`` (the
  grid of ``resampling.systematic``; round-off at the top lands on the last particle), by counting;
  it returns how many distinct parents were drawn.
* ``joint_index``: a node's discrete parents as one row index ``sum stride * value`` per particle.
* ``discrete_value``: a row-offset flat CDF (``compiler/fused_plan.discrete_kernels``' layout: row ``r``
  spans ``[2 r, 2 r + 1.5]``, entries from the last value with mass on set to ``2 r + 1.5``) searched for
  the first entry above ``u + 2 r``: the value ``k`` with ``C_{r, k-1} <= u < C_{r, k}``.
* ``add_marginal``: ``2 n_k + m_k`` per value (``n_k`` particles, mass ``m_k``: ``fused_state.Slabs``).
* ``add_moments``: ``sum_p w_p y_p y_p^T`` over the real rows and the ones row, accumulated in float64.

Shapes: ``B`` streams, ``P`` particles, ``E`` real rows; weights ``(P,)`` float64 per stream.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import caching  # noqa: F401 (first: the cache of every kernel below is keyed by the package's sources)

# Sums may be reassociated (so LLVM vectorises them): the same bits from run to run, not those of a serial sum.
# No "nnan"/"ninf": a collapsed stream's NaN and infinities must survive.
REASSOCIATE = {"reassoc", "contract", "nsz", "arcp"}


# exp(y) = 2^k e^r, k = round(y / log 2), r = y - k log 2 (Cody-Waite: log 2 in two parts), |r| <= log(2) / 2,
# e^r by its Taylor polynomial of degree 12 (remainder < 2e-16 relative): within ~2e-15 of math.exp, and a loop
# LLVM vectorises (math.exp is a libm call per particle: 3.4x slower at 500 particles).
LOG2E, LN2_HIGH, LN2_LOW = 1.4426950408889634, 0.6931471803691238, 1.9082149292705877e-10
EXP_FLOOR = -700.0   # exp(y) below it is taken as 0 (the weights are relative to the peak's 1)
TAYLOR = tuple(1.0 / math.factorial(i) for i in range(13))


@njit(cache=True, fastmath=REASSOCIATE)
def exp_below_peak(log_weights, peak, weights, bits) -> float:
    """``weights[p] = exp(log_weights[p] - peak)`` for log-weights at most ``peak``; returns their sum.

    ``bits``: an int64 ``(P,)`` scratch holding ``2^k`` as IEEE bits (0, the float 0, below ``EXP_FLOOR``).
    """
    c = TAYLOR
    for p in range(log_weights.shape[0]):
        y = log_weights[p] - peak
        keep = y > EXP_FLOOR
        y = max(y, EXP_FLOOR)
        k = math.floor(y * LOG2E + 0.5)
        r = (y - k * LN2_HIGH) - k * LN2_LOW
        q = c[12]
        for i in range(11, -1, -1):
            q = q * r + c[i]
        weights[p] = q
        bits[p] = (np.int64(k) + 1023) << 52 if keep else 0
    scale = bits.view(np.float64)
    total = 0.0
    for p in range(log_weights.shape[0]):
        weights[p] *= scale[p]
        total += weights[p]
    return total


@njit(cache=True, fastmath=REASSOCIATE)
def normalise(log_weights, weights, bits):
    """``(log Z, sum w^2)`` of one stream; its log-weights ``(P,)`` normalised in place, ``w`` into ``weights``
    (``bits``: an int64 ``(P,)`` scratch for ``exp_below_peak``)."""
    num = log_weights.shape[0]
    peak = -math.inf
    for p in range(num):
        peak = max(peak, log_weights[p])
    if not (peak > -math.inf) or peak == math.inf:   # every weight zero (or NaN, or an infinite one)
        return (-math.inf if peak == -math.inf else math.nan), math.nan
    total = exp_below_peak(log_weights, peak, weights, bits)
    shift, inverse, squares = peak + math.log(total), 1.0 / total, 0.0
    for p in range(num):
        log_weights[p] -= shift
        weights[p] *= inverse
        squares += weights[p] * weights[p]
    return shift, squares


@njit(cache=True)
def systematic(weights, offset, ancestors, marks, grid) -> int:
    """Systematic ancestors ``(P,)`` for the uniform ``offset`` in ``[0, 1)``; how many distinct parents.

    ``a_j = #{k < P - 1 : C_k <= g_j}`` on the grid ``g_j = (j + offset) / P``, without a merge's branch per step
    (that mispredicts on peaked weights: 9.4 -> 4 ms per 1,000 x 500 frame): ``n_k = #{j : g_j < C_k}`` from
    ``ceil(P C_k - offset)``, corrected against the grid itself so round-off cannot move it; ``marks[n_k] = k + 1``
    keeps the last ``k`` per grid point and ``a_j`` is the last mark at or before ``j`` (the ``n_k`` do not
    decrease, so a later mark is a larger ``k``). ``marks``: an int64 ``(P + 1,)`` scratch, ``grid`` a float64
    ``(P,)`` one; the same ancestors as the merge ``while C_k <= g_j: k += 1``.
    """
    num = weights.shape[0]
    for j in range(num):
        marks[j] = 0
        grid[j] = (j + offset) / num
    marks[num] = 0
    cdf = 0.0
    for k in range(num - 1):
        cdf += weights[k]
        n = min(max(math.ceil(cdf * num - offset), 0), num)
        while n > 0 and grid[n - 1] >= cdf:
            n -= 1
        while n < num and grid[n] < cdf:
            n += 1
        marks[n] = k + 1
    ancestor, distinct = 0, 1 if marks[0] == 0 else 0
    for j in range(num):
        mark = marks[j]
        distinct += mark != 0
        ancestor = mark if mark != 0 else ancestor
        ancestors[j] = ancestor
    return distinct


@njit(cache=True)
def resample_stream(weights, log_weights, offset, ancestors, marks, grid) -> int:
    """Systematic resampling of one stream: ancestors, log-weights ``-log P``; how many distinct parents
    (``marks``, ``grid``: ``systematic``'s scratch)."""
    distinct = systematic(weights, offset, ancestors, marks, grid)
    log_weights[:] = -math.log(log_weights.shape[0])
    return distinct


@njit(cache=True)
def identity(ancestors) -> None:
    for j in range(ancestors.shape[0]):
        ancestors[j] = j


@njit(cache=True)
def gather_rows(source, target, rows, b, ancestors) -> None:
    """``target[r, b, j] = source[r, b, ancestors[j]]`` for the first ``rows`` rows of stream ``b``."""
    for r in range(rows):
        values, out = source[r, b], target[r, b]
        for j in range(ancestors.shape[0]):
            out[j] = values[ancestors[j]]


@njit(cache=True)
def resample_and_carry(resample, weights, log_weights, offset, ancestors, marks, grid, real, discrete, cur, prev,
                       carried_real, b) -> int:
    """Stream ``b``'s end of frame: systematic resampling where ``resample`` (else the identity ancestors), then its
    carried real rows and every discrete row copied by the ancestors from buffer ``cur`` into buffer ``prev``;
    returns how many distinct parents (all ``P`` without resampling)."""
    distinct = ancestors.shape[0]
    if resample:
        distinct = resample_stream(weights, log_weights, offset, ancestors, marks, grid)
    else:
        identity(ancestors)
    gather_rows(real[cur], real[prev], carried_real, b, ancestors)
    gather_rows(discrete[cur], discrete[prev], discrete.shape[1], b, ancestors)
    return distinct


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
def add_marginal(marginal, offset, values, weights, lanes) -> None:
    """``marginal[offset + k] += 2 + w_p`` for each particle ``p`` with value ``k`` (one stream's rows).

    ``lanes``: a ``(4, K)`` float64 scratch: four interleaved partial sums, so consecutive particles with the
    same value do not wait on each other's add (a few values, many particles).
    """
    num, card = weights.shape[0], lanes.shape[1]
    lanes[:] = 0.0
    for p in range(num):
        lanes[p & 3, values[p]] += 2.0 + weights[p]
    for k in range(card):
        marginal[offset + k] += (lanes[0, k] + lanes[1, k]) + (lanes[2, k] + lanes[3, k])


@njit(cache=True, fastmath=REASSOCIATE)
def add_moments(real, b, weights, out) -> None:
    """``out = sum_p w_p y_p y_p^T`` ``(E + 1, E + 1)`` with ``y_p = real[:, b, p]`` (the ones row last gives the
    means): each entry of the upper triangle one dot product over the stream's contiguous rows."""
    rows, num = real.shape[0], weights.shape[0]
    for i in range(rows - 1):
        left = real[i, b]
        for j in range(i, rows - 1):
            right = real[j, b]
            total = 0.0
            for p in range(num):
                total += weights[p] * left[p] * right[p]
            out[i, j] = out[j, i] = total
        total = 0.0
        for p in range(num):
            total += weights[p] * left[p]
        out[i, rows - 1] = out[rows - 1, i] = total
    total = 0.0
    for p in range(num):
        total += weights[p]
    out[rows - 1, rows - 1] = total


__all__ = ["exp_below_peak", "add_marginal", "add_moments", "discrete_value", "gather_rows", "identity", "joint_index",
           "normalise", "resample_and_carry", "resample_stream", "systematic"]
