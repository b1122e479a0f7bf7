"""The bootstrap particle filter as one numba pass per frame (``msp.compile(..., kernels="numba")``).

``JitBootstrap`` is the planned engine (``inference/fused.py``'s ``FusedEngine``: ``run``, ``init``/``step``,
results, state and collapse handling are its own) with its ``advance`` replaced: the engine's torch
generator draws the frame's normals and uniforms into the buffers (``Buffers.draw``, the same draws as
``kernels="torch"``) and the resampling offsets, then ``frame`` runs, stream by stream while the stream's
particles are in cache: every node's kernel in topological order (``plan.py``'s op rows), the
observation log-densities (NaN / ``-1`` missing), normalisation in float64, the summaries (discrete
marginals, weighted real moments), ``sum w^2`` and, where ``ESS < tau P`` on a frame with evidence,
systematic resampling; every stream's carried rows are copied (by its ancestors, or the identity) into the
other buffer, which the next frame reads as ``[t-1]``.

Math per particle: ``x = b[k] + sum_p W_p[k] x_p + s[k] eps`` (real), ``i = min{v : C_k(v) > u}``
(discrete), ``log w += sum_d (-(z_d - m_d)^2 / (2 s_d^2) - log s_d) + c`` over the observed coordinates.

Shapes: real values ``(2, E + 1, B, P)``, discrete ``(2, N, B, P)`` int64, noise ``(R, B, P)``, uniforms
``(U, B, P)`` float64, log-weights ``(B, P)`` float64, a frame's packed observations ``(V, B)`` float64.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from ..fused import Collapsed, FusedEngine
from ..fused_novelty import NoveltyPlan, novelty_step
from ..fused_state import Slabs
from . import caching, codegen, common  # noqa: F401 (caching: before the kernels below)
from .plan import (
    ALLOCATED,
    BIAS_INDEXED,
    CONFIGS,
    COPY_DISCRETE,
    COPY_REAL,
    INPUT_DISCRETE,
    INPUT_REAL,
    KIND,
    LAG,
    LOG_TABLE,
    OBSERVE_DISCRETE,
    OBSERVE_REAL,
    PARENT_COUNT,
    PARENTS,
    REF_COUNT,
    REFS,
    SAMPLE_DISCRETE,
    SAMPLE_REAL,
    SCALE,
    SCALE_INDEXED,
    SIZE,
    SOURCE,
    TABLE,
    TARGET,
    JitProgram,
)


@njit(cache=True)
def configurations(ops, n, refs, discrete, cur, prev, b, out) -> None:
    """``out[p] = k``, the joint index ``sum stride * value`` of op ``n``'s discrete parents at each particle. A real
    op without discrete parents leaves it as it is (its tables have one row, read without ``k``); a discrete one
    gets row 0."""
    if ops[n, REF_COUNT] or ops[n, KIND] == SAMPLE_DISCRETE or ops[n, KIND] == OBSERVE_DISCRETE:
        common.joint_index(refs, ops[n, REFS], ops[n, REF_COUNT], discrete, cur, prev, b, out)


@njit(cache=True)
def linear_mean(ops, n, parents, floats, real, cur, prev, b, d, config, mean) -> None:
    """``mean[p]``: coordinate ``d`` of ``b[k] + sum_q W_q[k] x_q`` at each particle (zero weights skipped; a shared
    bias is folded into the first product's pass)."""
    dim, num = ops[n, SIZE], mean.shape[0]
    base = ops[n, TABLE] + d
    pending = math.nan   # a shared bias not yet written
    if ops[n, BIAS_INDEXED]:
        for p in range(num):
            mean[p] = floats[base + config[p] * dim]
    else:
        pending = floats[base]
    for q in range(ops[n, PARENTS], ops[n, PARENTS] + ops[n, PARENT_COUNT]):
        source, start, width, offset = prev if parents[q, 0] else cur, parents[q, 1], parents[q, 2], parents[q, 3]
        for e in range(width):
            values = real[source, start + e, b]
            if parents[q, 4]:   # mode-indexed weights: each particle's configuration's row
                if pending == pending:
                    mean[:] = pending
                    pending = math.nan
                for p in range(num):
                    mean[p] += floats[offset + config[p] * dim * width + d * width + e] * values[p]
                continue
            weight = floats[offset + d * width + e]
            if weight == 0.0:
                continue
            if pending == pending:
                for p in range(num):
                    mean[p] = pending + weight * values[p]
                pending = math.nan
            else:
                for p in range(num):
                    mean[p] += weight * values[p]
    if pending == pending:
        mean[:] = pending


@njit(cache=True)
def propagate(ops, refs, parents, floats, allocated, real, discrete, cur, prev, noise, uniform, packed,
              log_weights, b, config, mean) -> bool:
    """Every op of the slice on stream ``b``; whether the stream saw evidence this frame."""
    num = log_weights.shape[1]
    seen = False
    for n in range(ops.shape[0]):
        kind, target, size, source = ops[n, KIND], ops[n, TARGET], ops[n, SIZE], ops[n, SOURCE]
        if kind == SAMPLE_DISCRETE:
            configurations(ops, n, refs, discrete, cur, prev, b, config)
            out, draws, table = discrete[cur, target, b], uniform[source, b], ops[n, TABLE]
            for p in range(num):
                out[p] = common.discrete_value(floats, table, size, config[p], draws[p])
        elif kind == COPY_DISCRETE:
            discrete[cur, target, b] = discrete[prev if ops[n, LAG] else cur, source, b]
        elif kind == ALLOCATED:
            discrete[cur, target, b] = allocated[source:source + num]
        elif kind == SAMPLE_REAL:
            configurations(ops, n, refs, discrete, cur, prev, b, config)
            for d in range(size):
                linear_mean(ops, n, parents, floats, real, cur, prev, b, d, config, mean)
                out, draws = real[cur, target + d, b], noise[source + d, b]
                if ops[n, SCALE_INDEXED]:
                    for p in range(num):
                        out[p] = mean[p] + floats[ops[n, SCALE] + config[p] * size + d] * draws[p]
                else:
                    scale = floats[ops[n, SCALE] + d]
                    for p in range(num):
                        out[p] = mean[p] + scale * draws[p]
        elif kind == COPY_REAL:
            real[cur, target:target + size, b] = real[prev if ops[n, LAG] else cur, source:source + size, b]
        elif kind == INPUT_REAL:
            for d in range(size):
                real[cur, target + d, b] = packed[source + d, b]
        elif kind == INPUT_DISCRETE:
            discrete[cur, target, b] = int(packed[source, b])
        elif kind == OBSERVE_REAL:
            seen |= observe_real(ops, n, refs, parents, floats, real, discrete, cur, prev, packed, log_weights, b,
                                 config, mean)
        elif kind == OBSERVE_DISCRETE:
            value = packed[source, b]
            if value >= 0:
                seen = True
                configurations(ops, n, refs, discrete, cur, prev, b, config)
                start = ops[n, LOG_TABLE] + int(value)
                for p in range(num):
                    log_weights[b, p] += floats[start + config[p] * size]
    return seen


@njit(cache=True)
def observe_real(ops, n, refs, parents, floats, real, discrete, cur, prev, packed, log_weights, b, config,
                 mean) -> bool:
    """``log w += log N(z; mean, s^2)`` over the observed coordinates (less the run's constant); whether any."""
    size, source, num = ops[n, SIZE], ops[n, SOURCE], log_weights.shape[1]
    indexed, scales, configs = ops[n, SCALE_INDEXED], ops[n, SCALE], ops[n, CONFIGS]
    block = size * (configs if indexed else 1)   # the pool holds the scales, then their logs, then inverses
    constant, seen = floats[ops[n, LOG_TABLE]], False
    configurations(ops, n, refs, discrete, cur, prev, b, config)
    weights = log_weights[b]
    for d in range(size):
        z = packed[source + d, b]
        if z != z:   # NaN: this coordinate is missing
            continue
        seen = True
        linear_mean(ops, n, parents, floats, real, cur, prev, b, d, config, mean)
        if indexed:
            for p in range(num):
                row = scales + config[p] * size + d
                difference = (z - mean[p]) * floats[row + 2 * block]
                weights[p] += constant - floats[row + block] - 0.5 * difference * difference
        else:
            shift, inverse = constant - floats[scales + block + d], floats[scales + 2 * block + d]
            for p in range(num):
                difference = (z - mean[p]) * inverse
                weights[p] += shift - 0.5 * difference * difference
    return seen


@njit(cache=True)
def frame(ops, refs, parents, floats, allocated, real, discrete, cur, prev, noise, uniform, packed, offsets,
          log_weights, weights, before, limit, keep, marginal_plan, marginal, moments, carried_real, ancestors,
          out_normaliser, out_square_sum, out_resampled, out_distinct, config, mean, bits, lanes) -> None:
    """One frame of the bootstrap filter on every stream, the ops interpreted (``codegen.py`` writes them out).

    ``weights``, ``before``, ``config``, ``mean``: ``(P,)`` scratch, ``bits`` ``(P + 1,)``, ``lanes`` ``(4, K)``;
    ``marginal`` ``(B, K)`` and ``moments`` ``(B, E + 1, E + 1)``: this frame's rows of the summaries
    (``moments`` empty without real latents).
    """
    for b in range(log_weights.shape[0]):
        if keep:
            before[:] = log_weights[b]
        seen = propagate(ops, refs, parents, floats, allocated, real, discrete, cur, prev, noise, uniform, packed,
                         log_weights, b, config, mean)
        finish_stream(b, seen, real, discrete, cur, prev, offsets, log_weights, weights, before, limit, keep,
                      marginal_plan, marginal, moments, carried_real, ancestors, out_normaliser, out_square_sum,
                      out_resampled, out_distinct, bits, lanes)


@njit(cache=True)
def finish_stream(b, seen, real, discrete, cur, prev, offsets, log_weights, weights, before, limit, keep,
                  marginal_plan, marginal, moments, carried_real, ancestors, out_normaliser, out_square_sum,
                  out_resampled, out_distinct, bits, lanes) -> None:
    """Stream ``b`` after its nodes: normalise, summarise, resample where ``ESS < tau P`` on a frame with
    evidence, and copy the carried rows by the ancestors (or the identity) into the other buffer."""
    num = log_weights.shape[1]
    row = log_weights[b]
    log_normaliser, squares = common.normalise(row, weights, bits)
    if not math.isfinite(log_normaliser):
        if not keep:   # the engine raises (on_collapse="raise"): leave the stream as it is
            out_normaliser[b], out_square_sum[b], out_resampled[b], out_distinct[b] = log_normaliser, math.nan, \
                False, num
            common.identity(ancestors[b])
            return
        log_normaliser, squares = -math.inf, 0.0   # on_collapse="continue": the weights from before the frame
        row[:] = before
        for p in range(num):
            weights[p] = math.exp(before[p])
            squares += weights[p] * weights[p]
    for j in range(marginal_plan.shape[0]):
        common.add_marginal(marginal[b], marginal_plan[j, 0], discrete[cur, marginal_plan[j, 1], b], weights,
                            lanes[:, :marginal_plan[j, 2]])
    if moments.shape[0]:
        common.add_moments(real[cur], b, weights, moments[b])
    resample = seen and squares > limit
    distinct = common.resample_and_carry(resample, weights, row, offsets[b, 0], ancestors[b], bits, before, real,
                                         discrete, cur, prev, carried_real, b)
    out_normaliser[b], out_square_sum[b], out_resampled[b], out_distinct[b] = log_normaliser, squares, resample, \
        distinct


@njit(cache=True)
def resample_after_detection(real, discrete, cur, prev, log_weights, weights, fired, seen, limit, offsets, ancestors,
                             carried_real, marginal_plan, marginal, moments, out_square_sum, out_resampled,
                             out_distinct, bits, grid, lanes) -> None:
    """``finish_stream``'s resampling, run after a detector (``JitBootstrap.detect_then_resample``): the frame's
    pass ran with no resampling (its limit infinite) and left the values in buffer ``cur``; a stream the detector
    ``fired`` on is summarised again (its marginals and moments from zero, ``sum w^2`` anew) from its log-weights,
    normalised by the injection; then every stream resamples where ``ESS < tau P`` on a frame with evidence
    (``seen``), and its carried rows are copied by the ancestors (or the identity) into buffer ``prev``."""
    streams, num = log_weights.shape
    for b in range(streams):
        row = log_weights[b]
        squares = 0.0
        for p in range(num):
            weights[p] = math.exp(row[p])
            squares += weights[p] * weights[p]
        if fired[b]:
            marginal[b, :] = 0.0
            for j in range(marginal_plan.shape[0]):
                common.add_marginal(marginal[b], marginal_plan[j, 0], discrete[cur, marginal_plan[j, 1], b], weights,
                                    lanes[:, :marginal_plan[j, 2]])
            if moments.shape[0]:
                moments[b] = 0.0
                common.add_moments(real[cur], b, weights, moments[b])
            out_square_sum[b] = squares
        resample = seen[b] and out_square_sum[b] > limit
        distinct = common.resample_and_carry(resample, weights, row, offsets[b, 0], ancestors[b], bits, grid, real,
                                             discrete, cur, prev, carried_real, b)
        out_resampled[b], out_distinct[b] = resample, distinct


GENERATED = True   # run the generated kernels (codegen.py); False: interpret the op rows (``frame``)


class JitViews:
    """NumPy views of a ``Buffers``' arrays and the kernel's scratch, made once per buffers."""

    def __init__(self, buffers, jit: JitProgram):
        streams, num = buffers.ancestors.shape
        program = jit.fused
        self.real, self.discrete = buffers.real.numpy(), buffers.discrete.numpy()
        empty = np.zeros((0, streams, num), dtype=self.real.dtype)
        self.noise = {k: empty if v is None else v.numpy() for k, v in buffers.noise.items()}
        self.uniform = {k: np.zeros((0, streams, num)) if v is None else v.numpy() for k, v in buffers.uniform.items()}
        self.offsets, self.ancestors = buffers.offsets.numpy(), buffers.ancestors.numpy()
        self.weights, self.before, self.mean = np.empty(num), np.empty(num), np.empty(num)
        self.config, self.bits = np.empty(num, dtype=np.int64), np.empty(num + 1, dtype=np.int64)
        self.distinct = torch.empty(streams, dtype=torch.long)   # this frame's distinct parents per stream
        size = program.real_size + 1
        self.no_moments = np.zeros((0, size, size), dtype=self.real.dtype)
        self.no_marginal = np.zeros((streams, 0))
        self.lanes = np.zeros((4, max((card for _, _, card, _ in jit.marginals), default=1)))
        self.packed = np.empty((jit.packed_size, streams))


class JitBootstrap(FusedEngine):
    """The planned engine's bootstrap filter on numba kernels (``kernels="numba"``); its ``run`` / ``init`` /
    ``step`` and results are ``FusedEngine``'s. ``jit``: the ``JitProgram`` (``compiler/jit_plan.py``)."""

    records_history = False   # the kernel summarises every frame as it goes
    kernels = "numba"

    def __init__(self, jit: JitProgram, num_particles: int, ess_threshold: float = 0.5, seed: int = 0,
                 on_collapse: str = "raise", novelty: NoveltyPlan | None = None):
        super().__init__(jit.fused, num_particles, ess_threshold, seed, on_collapse=on_collapse, novelty=novelty)
        if novelty is not None and not (novelty.fast and novelty.blocks is None and not novelty.hooks):
            raise ValueError("the numba bootstrap runs the planned KLNovelty score only (NoveltyPlan.fast)")
        self.jit = jit
        self.generated = None   # (frame_first, frame_step) of ``codegen.kernels``, loaded at the first frame
        self.marginal_plan = np.asarray([[offset, row, card] for _, offset, card, row in jit.marginals],
                                        dtype=np.int64).reshape(-1, 3)

    def __getstate__(self):
        return {**super().__getstate__(), "generated": None}   # (functions of a generated module: loaded again)

    def make_slabs(self, frames: int, streams: int, start: int = 0) -> Slabs:
        """The summaries' slabs with every discrete marginal a view of one ``(T, B, K)`` array (the kernel's)."""
        program = self.program
        packed = torch.zeros(frames, streams, self.jit.marginal_size, dtype=torch.float64)
        marginal = {name: packed[:, :, offset:offset + card] for name, offset, card, _ in self.jit.marginals}
        size = program.real_size + 1
        moments = torch.zeros(frames, streams, size, size, dtype=program.dtype) if program.real_dims else None
        slabs = Slabs(marginal, moments, frames, streams, start, None)
        slabs.packed_marginal = packed.numpy()
        slabs.moments_numpy = moments.numpy() if moments is not None else None
        return slabs

    def distinct_of(self, buffers, ancestors, sorted_ancestors: bool) -> torch.Tensor:
        """The kernel counted each stream's distinct parents as it drew them (``common.systematic``); after an
        injection the parents are the hosts composed with them, counted as the torch kernels count them."""
        if not sorted_ancestors:
            return FusedEngine.distinct_of(buffers, ancestors, sorted_ancestors)
        return buffers.jit_views.distinct

    def advance(self, buffers, t, data, log_weights, generator, slabs, row, track=None):
        """One frame on every stream by ``frame`` (one numba call); returns what ``FusedEngine.advance`` does."""
        views = getattr(buffers, "jit_views", None)
        if views is None:
            views = buffers.jit_views = JitViews(buffers, self.jit)
        key = "first" if t == 0 else "step"
        part = self.jit.first if t == 0 else self.jit.step
        prev = buffers.index[0] if t else 1
        buffers.draw(key, generator)
        buffers.offsets.uniform_(generator=generator)
        packed = self.pack(views.packed, data)
        streams = log_weights.shape[0]
        normaliser, squares = np.empty(streams), np.empty(streams)
        resampled = np.empty(streams, dtype=np.bool_)
        moments = slabs.moments_numpy[row] if slabs.moments_numpy is not None else views.no_moments
        marginal = slabs.packed_marginal[row] if self.jit.marginals else views.no_marginal
        arrays = (views.real, views.discrete, 1 - prev, prev, views.noise[key], views.uniform[key], packed,
                  views.offsets, log_weights.numpy(), views.weights, views.before,
                  self.limit if track is None else math.inf,   # a detector comes before resampling
                  self.on_collapse == "continue", self.marginal_plan, marginal, moments, self.program.carried_rows[0],
                  views.ancestors, normaliser, squares, resampled, views.distinct.numpy())
        if GENERATED:   # the slice's nodes written out as one pass per particle (codegen.py)
            if self.generated is None:
                marginals = [(offset, card, row) for _, offset, card, row in self.jit.marginals]
                self.generated = codegen.kernels(self.jit.first, self.jit.step, self.program.real_size, marginals)
            self.generated[t != 0](part.floats, part.allocated.reshape(-1), *arrays, views.bits, views.lanes)
        else:
            frame(part.ops, part.refs, part.parents, part.floats, part.allocated.reshape(-1), *arrays, views.config,
                  views.mean, views.bits, views.lanes)
        buffers.index = [prev, prev]
        buffers.resampled = buffers.flipped = buffers.sorted_ancestors = True
        if not np.isfinite(normaliser).all() and self.on_collapse == "raise":
            raise Collapsed(torch.from_numpy(normaliser).unsqueeze(1))
        if track is not None:
            self.detect_then_resample(buffers, t, data, log_weights, generator, slabs, row, track, views,
                                      normaliser, squares, resampled, 1 - prev, prev)
        any_resampled = bool(resampled.any())
        ancestors = buffers.ancestors if any_resampled else None
        if streams == 1:
            return float(normaliser[0]), float(squares[0]), bool(resampled[0]), ancestors
        return (torch.from_numpy(normaliser).unsqueeze(1), torch.from_numpy(squares), torch.from_numpy(resampled),
                ancestors)

    def detect_then_resample(self, buffers, t, data, log_weights, generator, slabs, row, track, views, normaliser,
                             squares, resampled, cur, prev) -> None:
        """The planned ``KLNovelty`` between the frame's pass, which ran without resampling (buffer ``cur`` holds the
        frame's values, its summaries in ``slabs[row]``), and ``resample_after_detection``: the torch kernels'
        ``novelty_step`` on the same buffers (its score from the pass's moments and ``sum w^2``; where it fires, the
        injection's draws from the engine's generator, after the frame's own), then resampling in place of the
        pass's. ``squares``, ``resampled``: the pass's, rewritten."""
        buffers.index = [cur, cur]   # the frame's values, for the detector (the pass copied them to ``prev`` too)
        collapsed = ~torch.from_numpy(np.isfinite(normaliser))
        track.missing = collapsed if bool(collapsed.any()) else None   # a collapsed frame: no verdict
        weights = torch.exp(log_weights)
        moments = slabs.moments[row] if slabs.moments is not None else None
        square_sum = float(squares[0]) if log_weights.shape[0] == 1 else torch.from_numpy(squares)
        novelty_step(self.novelty_plan, buffers, t, data, log_weights, None, weights, None, generator, track,
                     moments, square_sum)
        fired = np.asarray(track.fired[-1], dtype=np.bool_).reshape(-1) & np.isfinite(normaliser)
        seen = data.observed.numpy() if log_weights.shape[0] > 1 else np.array([data.observed_any])
        seen = seen & np.isfinite(normaliser)
        moments = slabs.moments_numpy[row] if slabs.moments_numpy is not None else views.no_moments
        marginal = slabs.packed_marginal[row] if self.jit.marginals else views.no_marginal
        resample_after_detection(views.real, views.discrete, cur, prev, log_weights.numpy(), views.weights,
                                 np.broadcast_to(fired, normaliser.shape).copy(), seen, self.limit, views.offsets,
                                 views.ancestors, self.program.carried_rows[0], self.marginal_plan, marginal, moments,
                                 squares, resampled, views.distinct.numpy(), views.bits, views.before, views.lanes)
        buffers.index = [prev, prev]

    def pack(self, packed: np.ndarray, data) -> np.ndarray:
        """The frame's observed and input values ``(V, B)`` float64: NaN (real) or ``-1`` (discrete) where missing."""
        streams = packed.shape[1]
        for name, offset, size, real in self.jit.packed:
            value = data.values.get(name)
            rows = packed[offset:offset + size]
            if value is None:
                rows.fill(math.nan if real else -1.0)
                continue
            rows[:] = value.numpy().reshape(size, streams)
            if real:
                present = data.present.get(name)
                if present is not None and not present.all():
                    rows[~present.T] = math.nan
            else:
                absent = data.absent.get(name)
                if absent is not None:
                    rows[0, absent.numpy()[:, 0]] = -1.0
        return packed


ENGINE = JitBootstrap

__all__ = ["ENGINE", "JitBootstrap", "frame"]
