"""One CPU stream's frames with their decisions taken once per run: the planned engine's fast path (issue 13).

At one stream and 500 particles a bootstrap frame makes a dozen torch calls and a dozen NumPy ones
(~40 us); ``FusedEngine.advance`` and the loop of ``FusedEngine.run`` around it spent half as long
again asking, frame after frame, what the run knew at its start: no Gaussian block, no user
proposal, no detector, no recorder, systematic resampling, the summary history's rows and the
buffers' NumPy views. ``OneStreamFrames`` asks once, keeps the answers and the views, and runs each
frame as four named steps::

    propagate   draw the frame's normals and uniforms, run the slice's kernels
    reweight    log_w += log p(z_t | particles) (each observed node's density)
    normalise   log_w -= log Z_t, w = exp(log_w) into the history's row; record the values
    resample    systematic, where 1 / sum w^2 < tau P: ancestors, gather of the [t-1] rows, log_w = -log P,
                and the count of distinct parents, read off the offspring histogram the ancestors came from

They are the same torch and NumPy calls, on the same buffers and in the same order, as ``advance`` makes
for such a run (``Buffers.draw``, ``FusedSlice.reweight``, ``Buffers.normalise``, ``SummaryHistory.record``,
``Buffers.square_sum``, ``Resampling.ancestors_of`` and ``gather_carried``), so the same bits: the tests
hold ``run`` to ``init``/``step``, which go through ``advance``, with ``torch.equal``. Any other run
(several streams, a GPU, a block, a proposal, a detector, other schemes, ``on_collapse="continue"``, a
gradient's recorder) takes ``advance``; ``applies`` says which.

Shapes: one stream ``B = 1``, ``P`` particles; values ``(E + 1, 1, P)`` / ``(N, 1, P)``, log-weights ``(1, P)``
float64.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from . import fused_buffers
from .fused_program import observed_value
from .fused_resampling import count_distinct


class PlannedSlice(NamedTuple):
    """What a frame of one slice runs: ``FusedSlice``'s kernels, its swaps, inputs and fed-back nodes, with
    the draws as bound ``normal_`` / ``uniform_`` calls on the frame's noise buffers (``noise``: their views by
    node) and each observed node's ``(name, log_prob, of_array or None)`` (``densities``)."""

    kernels: list
    draws: tuple
    noise: dict
    swap_real: bool
    swap_discrete: bool
    inputs: tuple
    fed_back: tuple
    densities: tuple


def applies(engine, buffers, track, progress: bool) -> bool:
    """Whether a run of ``engine`` on ``buffers`` takes ``OneStreamFrames``: one CPU stream with a summary history
    and NumPy views, the bootstrap kernels, systematic resampling, nothing that watches or changes a frame."""
    program = engine.program
    history = buffers.history
    return (buffers.one_cpu_stream and not buffers.large and history is not None and history.numpy is not None
            and buffers.search_numpy is not None and buffers.carried_numpy is not None and track is None
            and not progress and engine.recorder is None and program.proposal is None and not engine.qmc
            and engine.resample_fn is None and engine.preserve is None and engine.on_collapse == "raise"
            and program.first.block is None and program.step.block is None)


class OneStreamFrames:
    """A run's frames on one CPU stream (``applies``): ``run`` fills the run's ``record`` as ``FusedEngine.run``'s
    loop does. Made per run: it holds that run's buffers, history and views."""

    def __init__(self, engine, buffers, log_weights: torch.Tensor, generator: torch.Generator):
        self.buffers, self.log_weights, self.generator = buffers, log_weights, generator
        self.history = history = buffers.history
        self.num = num = engine.num_particles
        self.limit, self.log_uniform = engine.limit, -math.log(num)
        self.log_weights_row = log_weights.numpy()[0]
        self.slices = (self.planned(engine.program.first, "first"), self.planned(engine.program.step, "step"))
        # The history's rows as NumPy views: the frame's values are copied there (``SummaryHistory.record``).
        history_real, history_discrete, real, discrete = history.numpy
        self.copies = []
        if history.real is not None:
            self.copies.append((history_real, real, 0))
        if history.discrete is not None:
            self.copies.append((history_discrete, discrete, 1))
        # Resampling's buffers (``Resampling.ancestors_of``) and the rows read at [t-1] (``gather_carried``).
        self.cdf_numpy, (_, _, self.counts) = buffers.cdf_numpy, buffers.search_numpy
        self.ancestors_numpy, self.offset = buffers.ancestors_numpy, buffers.offsets.numpy()[0]
        self.carried = [(views, kind) for kind, (views, rows) in
                        enumerate(zip(buffers.carried_numpy, engine.program.carried_rows)) if rows]

    def planned(self, part, key: str) -> PlannedSlice:
        """A slice's frame as data (``PlannedSlice``); a large noise buffer is drawn in chunks (``Buffers.draw``:
        ``DRAW_CHUNK`` read now, as tests move it)."""
        buffers = self.buffers
        noise, uniform = buffers.noise[key], buffers.uniform[key]
        draws = []
        if noise is not None:
            chunked = noise.numel() > fused_buffers.DRAW_CHUNK and noise.numel() % 16 == 0
            draws += [chunk.normal_ for chunk in (noise.view(-1).split(fused_buffers.DRAW_CHUNK) if chunked
                                                  else [noise])]
        if uniform is not None:
            draws.append(uniform.uniform_)
        densities = tuple((name, fn, getattr(fn, "of_array", None)) for name, fn, _ in part.observations)
        return PlannedSlice(part.kernels, tuple(draws), buffers.noise_views[key], part.swap_real, part.swap_discrete,
                            part.inputs, part.fed_back, densities)

    def run(self, data, slabs, record: dict) -> None:
        """Filter every frame of ``data`` (``fused_state.Frames``) into ``slabs`` (through the history), appending
        to ``record`` as ``FusedEngine.run``'s loop does; a resampled frame's count of distinct parents goes
        straight into ``record["distinct"]`` (no lineage to count at the end)."""
        distinct = record["distinct"].numpy()[0]
        buffers, history = self.buffers, self.history
        normalisers, square_sums, flags = record["log_normaliser"], record["square_sum"], record["resampled"]
        views, index = buffers.views, list(buffers.index)
        count, first = history.count, history.first
        previous = {}
        for t, frame in enumerate(data):
            part = self.slices[t > 0]
            if t:
                previous = views[index[0], index[1]]
                index[0] ^= part.swap_real
                index[1] ^= part.swap_discrete
            current = views[index[0], index[1]]
            self.propagate(part, current, previous, frame)
            self.reweight(part.densities, current, previous, frame)
            if count == 0:
                first = t
            log_normaliser, square_sum, weights = self.normalise(count, frame.observed_any, index)
            count += 1
            if count == history.size:   # (the flush reads the rows; the weights stay where they are)
                history.count, history.first = count, first
                history.flush(slabs)
                count = 0
            resample = square_sum > self.limit and frame.observed_any
            if resample:
                distinct[t] = self.resample(weights, index)
            normalisers.append(log_normaliser)
            square_sums.append(square_sum)
            flags.append(resample)
        buffers.index = index
        history.count, history.first = count, first

    def propagate(self, part: PlannedSlice, current: dict, previous: dict, frame) -> None:
        """The frame's draws (normals, then uniforms: ``Buffers.draw``), its inputs and fed-back nodes, its kernels."""
        generator = self.generator
        for draw in part.draws:
            draw(generator=generator)
        for name in part.inputs:   # (D, 1, 1) or (1, 1): the stream's value, the same for every particle
            current[name].copy_(frame.values[name])
        for name in part.fed_back:   # read by the node's kernel (``compiler/fused_observed.py``); NaN / -1: missing
            current[name, "observed"] = observed_value(frame, name)
        noise = part.noise
        for kernel in part.kernels:
            kernel(current, previous, noise)

    def reweight(self, densities: tuple, current: dict, previous: dict, frame) -> None:
        """``log_w += log p(obs_t | particles)`` for each observed node the stream saw (``FusedSlice.reweight``)."""
        log_weights, seen, masks, arrays = self.log_weights, frame.seen, frame.masks, frame.arrays
        for name, fn, of_array in densities:
            if not seen[name]:
                continue
            mask = masks.get(name)
            array = arrays.get(name)
            found = of_array(current, previous, array) if of_array is not None and array is not None \
                and mask is None else None
            if found is None:
                value = frame.values[name]
                found = fn(current, previous, value) if mask is None else fn(current, previous, value, mask)
            log_weights.add_(found[0], alpha=found[1])

    def normalise(self, count: int, evidence: bool, index: list) -> tuple[float, float, torch.Tensor]:
        """``Buffers.normalise`` into the history's row ``count``, the frame's values copied beside it; returns
        ``(log Z_t, sum w^2, weights (1, P))``, the two sums as floats (``Buffers.square_sum``)."""
        history, log_weights, row = self.history, self.log_weights, self.log_weights_row
        out = history.weight_rows[count]
        if evidence:   # ``Buffers.normalise``'s one-stream steps: argmax, log_softmax in place, exp
            top = int(row.argmax())
            peak = float(row[top])
            torch.log_softmax(log_weights, 1, out=log_weights)
            log_normaliser = peak - float(row[top])
            torch.exp(log_weights, out=out)
        else:
            log_normaliser, _ = self.buffers.normalise(log_weights, evidence=False, out=out)
        for target, source, kind in self.copies:
            np.copyto(target[count], source[index[kind]])
        weights = history.weight_rows_numpy[count]
        return log_normaliser, float(weights @ weights), out

    def resample(self, weights: torch.Tensor, index: list) -> int:
        """Systematic ancestors by O(P) counting (``Resampling.ancestors_of``), the [t-1] rows gathered into the
        spare buffers (``gather_carried``), then equal weights; returns how many distinct parents they name."""
        buffers, num, counts, ancestors = self.buffers, self.num, self.counts, self.ancestors_numpy
        buffers.offsets.uniform_(generator=self.generator)
        torch.cumsum(weights, 1, out=buffers.cdf)
        np.multiply(self.cdf_numpy, num, out=counts)
        np.add(counts, 1.0 - float(self.offset[0]), out=counts)
        offspring = np.bincount(counts.astype(np.int64), minlength=num + 2)
        np.add.accumulate(offspring[:num], out=ancestors)
        if ancestors[-1] >= num:   # (round-off at the top; the ancestors rise, so the last is the largest)
            np.minimum(ancestors, num - 1, out=ancestors)
            parents = count_distinct(ancestors)
        else:   # a_j = a_{j-1} + (children of bin j): a new parent wherever bin j (j >= 1) is not empty
            parents = np.count_nonzero(offspring[1:num]) + 1
        for views, kind in self.carried:
            at = index[kind]
            views[at].take(ancestors, axis=2, out=views[1 - at], mode="clip")
            index[kind] = 1 - at
        self.log_weights_row.fill(self.log_uniform)   # (on the NumPy view: the same constant, a tenth of fill_)
        return parents
