"""One frame of the Rao-Blackwellised particle filter as one compiled pass per stream (``kernels="numba"``).

What the torch kernels do in ~25 passes over ``(B, P)`` arrays (``fused_block.apply_block``,
``Buffers.normalise``, ``summarise``, ``square_sum``, ``resample``) runs here stream by stream,
with the stream's 500 particles in cache from the first step to the last:

1. per particle: the Persist copies and the discrete draws from the plan's flat CDFs, in the
   slice's order (``u + 2 r`` counted against row ``r``), the configuration ``k`` of the block's
   discrete parents, the block rows ``y = H[k] + gains z + G m_prev`` (``H``, ``G``, ``gains``
   the stream's ``BlockFrame`` matrices), the latent rows into the value buffer and
   ``log w += -1/2 |r|^2`` from the whitened residual rows;
2. ``log Z = m + log sum_p exp(log w_p - m)``, ``w = exp(log w - log Z)`` (``common.normalise``; a
   stream whose every weight is zero collapses: ``log Z = -inf`` under ``keep``, its weights and latent rows
   those of the frame missing, as the torch kernels give it, else the caller raises);
3. the summaries: ``2 n_k + m_k`` per discrete value (the slab's encoding), the weighted second
   moments of the value rows and the ones row, ``sum w^2``;
4. systematic resampling where ``sum w^2 > limit`` and the stream observed something (the grid
   ``(j + U_b) / P``, ``#{k < P - 1 : cdf_k <= v}`` as ``Buffers.ancestors_of``), gathering the
   rows read at ``[t-1]`` into the spare buffers (the identity for a stream that keeps its
   particles), and ``log w = -log P`` for the resampled streams (``common``'s per-stream steps).

Every random number comes from the engine's torch generator (uniforms drawn into buffers before
the call), so the kernel is deterministic given them.

Shapes: values ``(E + 1, B, P)`` float64 (last row ones), discrete ``(N, B, P)`` int64, log-weights
``(B, P)``, block matrices ``(S, rows, .)`` with ``S`` 1 (shared) or ``B``; ``rows = n_l + n_o``.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import caching, common  # noqa: F401 (caching: before the kernels below)


@njit(cache=True)
def draw_discrete(discrete, cur, prev, uniforms, b, persist, draws, refs, flat, rows) -> None:
    """Stream ``b``'s Persist copies, then its discrete draws from the flat CDFs (``common.discrete_value`` at the
    parents' joint index), a node at a time over the particles in the slice's order (``rows`` ``(P,)`` scratch)."""
    for q in range(persist.shape[0]):
        source, target = discrete[prev if persist[q, 2] else cur, persist[q, 1], b], discrete[cur, persist[q, 0], b]
        for p in range(rows.shape[0]):
            target[p] = source[p]
    for j in range(draws.shape[0]):
        common.joint_index(refs, draws[j, 4], draws[j, 5], discrete, cur, prev, b, rows)
        target, uniform = discrete[cur, draws[j, 0], b], uniforms[draws[j, 1], b]
        for p in range(rows.shape[0]):
            target[p] = common.discrete_value(flat, draws[j, 2], draws[j, 3], rows[p], uniform[p])


@njit(cache=True)
def block_rows(prev_real, cur_real, log_w, b, s, table, configs, G, latent_rows, scratch) -> None:
    """Stream ``b``'s block rows ``H[k] + gains z + G m_prev`` (``table`` holds ``H + gains z`` per configuration),
    a row at a time over the particles: the latent rows into ``cur_real``, each whitened residual row ``r``
    (through ``scratch`` ``(P,)``) into the log-weights as ``-1/2 r^2``."""
    num, n_latent = configs.shape[0], latent_rows.shape[0]
    weights = log_w[b]
    for r in range(table.shape[0]):
        out = cur_real[latent_rows[r], b] if r < n_latent else scratch
        for p in range(num):
            out[p] = table[r, configs[p]]
        for c in range(G.shape[2]):
            weight, values = G[s, r, c], prev_real[c, b]
            for p in range(num):
                out[p] += weight * values[p]
        if r >= n_latent:
            for p in range(num):
                weights[p] -= 0.5 * out[p] * out[p]


@njit(cache=True)
def stream_offsets(table, H, gains, z, s, b) -> None:
    """``table[r, k] = H[s, r, k] + sum_o gains[s, r, o] z[b, o]``: the block's offsets of every configuration."""
    for r in range(table.shape[0]):
        shift = 0.0
        for o in range(gains.shape[2]):
            shift += gains[s, r, o] * z[b, o]
        for c in range(table.shape[1]):
            table[r, c] = H[s, r, c] + shift


@njit(cache=True)
def rao_blackwell_frame(prev_real, cur_real, spare_real, discrete, prev, cur, spare, uniforms, persist, draws, refs,
                        flat, config, latent_rows, G, H, gains, z, log_w, observed, offsets, limit, keep, moments,
                        marginal_slots, marginals, carried_real, carried_disc, ancestors, log_normaliser, square_sum,
                        flags, missing_G, missing_H, missing_gains, no_z):
    """One frame for every stream (module docstring); returns how many streams resampled (``-1``: one collapsed
    and ``keep`` is off: the caller raises, nothing after the normalisation was done for it). ``discrete``
    ``(2, N, B, P)`` with buffers ``prev``, ``cur`` and ``spare`` (the one resampling gathers into);
    ``marginal_slots`` ``(M, 3)``: each summarised node's slot, first column in ``marginals`` and cardinality.
    ``missing_G``, ``missing_H``, ``missing_gains`` ``(1, rows, .)``: the block's matrices with nothing observed,
    ``no_z`` ``(B, n_o)`` zeros: a collapsed stream's latent rows are those of the frame missing (its weights too)."""
    streams, num = log_w.shape
    table = np.empty((H.shape[1], H.shape[2]))
    configs, scratch, weights = np.zeros(num, dtype=np.int64), np.empty(num), np.empty(num)
    bits, saved = np.empty(num + 1, dtype=np.int64), np.empty(num)
    lanes = np.zeros((4, max(1, marginal_slots[:, 2].max() if marginal_slots.shape[0] else 1)))
    resampled = 0
    for b in range(streams):
        s = b if G.shape[0] > 1 else 0
        stream_offsets(table, H, gains, z, s, b)
        draw_discrete(discrete, cur, prev, uniforms, b, persist, draws, refs, flat, configs)
        common.joint_index(refs, config[0], config[1], discrete, cur, prev, b, configs)
        if keep:   # the weights before the frame's residuals, restored if they zero every weight
            saved[:] = log_w[b]
        block_rows(prev_real, cur_real, log_w, b, s, table, configs, G, latent_rows, scratch)
        log_normaliser[b], square_sum[b] = common.normalise(log_w[b], weights, bits)
        if not math.isfinite(log_normaliser[b]):   # every weight zero: the caller raises, or it stays at -inf
            if not keep:
                return -1
            log_normaliser[b], square_sum[b] = -np.inf, 0.0
            log_w[b] = saved
            # The frame counts as missing for the stream: its latent rows too (else the outlier stays in its
            # means). With nothing observed the residual rows are zero: the weights keep their bits.
            stream_offsets(table, missing_H, missing_gains, no_z, 0, b)
            block_rows(prev_real, cur_real, log_w, b, 0, table, configs, missing_G, latent_rows, scratch)
            for p in range(num):
                weights[p] = math.exp(log_w[b, p])
                square_sum[b] += weights[p] * weights[p]
        common.add_moments(cur_real, b, weights, moments[b])
        marginals[b] = 0.0
        for m in range(marginal_slots.shape[0]):
            common.add_marginal(marginals[b], marginal_slots[m, 1], discrete[cur, marginal_slots[m, 0], b], weights,
                                lanes[:, :marginal_slots[m, 2]])
        flags[b] = square_sum[b] > limit and observed[b] and math.isfinite(log_normaliser[b])   # (collapsed: missing)
        resampled += flags[b]
        if flags[b]:
            common.resample_stream(weights, log_w[b], offsets[b], ancestors[b], bits, saved)
        else:
            common.identity(ancestors[b])
        common.gather_rows(cur_real, spare_real, carried_real, b, ancestors[b])
        common.gather_rows(discrete[cur], discrete[spare], carried_disc, b, ancestors[b])
    return resampled
