"""Resampling of the planned-kernel engine's buffers: ancestors, the gather of carried rows, the block's move.

``Resampling`` is the part of ``fused_buffers.Buffers`` that picks ancestors and moves the
particles by them: systematic ancestors on the weights at hand (``ancestors_of``; binary search
on small runs, O(P) counting from ``resampling.COUNTING_MIN_SIZE`` on), any scheme of
``inference/resampling.py`` (``resample``), SQMC in Hilbert order (``sqmc_resample``,
``inference/qmc.py``), the gather of the rows read at ``[t-1]`` into the spare buffers
(``gather_carried``), the count of distinct parents, and the optimal proposal's block draw
after resampling (``draw_block``). It reads the buffers ``Buffers.__init__`` sets up.

Shapes: weights and log-weights ``(B, P)`` float64, ancestors ``(B, P)`` int64.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from . import qmc
from .resampling import COUNTING_MIN_SIZE


class Resampling:
    """Ancestors and the moves by them, on the buffers of ``fused_buffers.Buffers`` (which inherits this)."""

    defer_distinct = False   # one CPU stream's systematic ancestors: leave the count of parents to the caller
    counted = None   # a large frame's count of parents (B,), made from the offspring histogram (``ancestors_of``)

    def distinct_sorted(self, ancestors: torch.Tensor) -> torch.Tensor:
        """How many different parents each stream's non-decreasing ancestors ``(B, P)`` name: ``(B,)``."""
        if self.counted is not None and ancestors is self.ancestors:
            return self.counted
        changes = torch.ne(ancestors[:, 1:], ancestors[:, :-1], out=self.changes)
        return changes.sum(1).add_(1)

    def ancestors_of(self, weights: torch.Tensor, generator) -> torch.Tensor:
        """Systematic ancestors ``(B, P)`` into ``self.ancestors``: grid ``v_j = (j + U) / P`` on the CDF.

        The scheme of ``resampling.systematic`` on the weights already at hand (they sum to 1
        within ~1e-15). Below ``COUNTING_MIN_SIZE`` particles in all: ``searchsorted`` over the
        first ``P - 1`` CDF steps (round-off at the top lands on the last particle); from there, and for
        one stream on the CPU at any size (in NumPy, on views of the same buffers),
        O(P) counting: ``a_j = #{k : m_k <= j}`` with ``m_k = #{j : v_j < cdf_k} = ceil(P cdf_k - U)``
        (the same ancestors but where a grid point falls exactly on a CDF step).
        """
        streams, num = weights.shape
        offsets = self.offsets.uniform_(generator=generator)   # torch.rand's own draw, into a kept buffer
        if self.search_numpy is not None:   # one stream on the CPU: NumPy's O(P) counting, on views of the buffers
            counts, ancestors = self.search_numpy[2], self.ancestors_numpy
            # (torch's running sum of 500 doubles takes half NumPy's, in the same order: the same bits; the
            # integer one is NumPy's ``add.accumulate``, without ``np.cumsum``'s Python wrapper)
            torch.cumsum(weights, 1, out=self.cdf)
            np.multiply(self.cdf_numpy, num, out=counts)
            np.add(counts, 1.0 - float(offsets), out=counts)
            # m_k = floor(P cdf_k + 1 - U) (see below); its histogram's running sum is the ancestors. Branch-free,
            # where a binary search mispredicts about half its branches on fresh weights (1.3x slower here).
            offspring = np.bincount(counts.astype(np.int64), minlength=num + 2)
            np.add.accumulate(offspring[:num], out=ancestors)
            np.minimum(ancestors, num - 1, out=ancestors)
            if not self.defer_distinct:   # (a run copies the ancestors and counts every frame's at the end)
                self.distinct = count_distinct(ancestors)
            return self.ancestors
        cdf = torch.cumsum(weights, 1, out=self.cdf)
        if streams * num < COUNTING_MIN_SIZE:
            grid = torch.add(self.grid, offsets, alpha=1.0 / num)
            ancestors = torch.searchsorted(self.cdf_head, grid, right=True, out=self.ancestors)
            return ancestors if streams == 1 else ancestors.clamp_max_(num - 1)
        # m_k = ceil(P cdf_k - U) = floor(P cdf_k + 1 - U) (they differ only where P cdf_k - U is an exact
        # integer, a grid point on a CDF step), and P cdf_k + 1 - U >= 1 - U > 0, so the conversion to
        # integers (which truncates) floors it: one pass and the conversion instead of four passes. Round-off
        # can give P + 1 at the top, which the histogram's spare last bin absorbs (bins 0..P-1 are summed).
        counts = torch.add(torch.sub(1.0, offsets), cdf, alpha=num, out=cdf)
        first = self.first_child.copy_(counts) if self.large else counts.long()
        offspring = self.offspring.zero_().scatter_add_(1, first, self.ones)
        ancestors = torch.cumsum(offspring[:, :num], 1, out=self.ancestors)
        # a_j = P only where every m_k <= j < P, i.e. where the last particle's m_{P-1} < P (round-off at the top);
        # a large run looks at that column (a thousand values) before a pass over all of them. Without that clamp,
        # a_j > a_{j-1} exactly where the histogram's bin j is not empty: the count of parents is read there, one
        # pass over integers instead of a comparison of the ancestors with their shift and a sum of booleans.
        if self.large and not bool((first[:, -1] < num).any()):
            self.counted = offspring[:, 1:num].clamp_max_(1).sum(1).add_(1)
            return ancestors
        return ancestors.clamp_max_(num - 1)

    def resample(self, log_weights, weights, resample, every: bool, generator, scheme=None) -> torch.Tensor:
        """Resampling of the flagged streams, gathered into the spare buffers; the ancestors. Systematic, or
        ``scheme(log_weights, generator) -> (B, P)`` ancestors (``resampling.get_scheme``: the per-node engine's
        multinomial, stratified, residual or a user callable). A scheme may return ``(ancestors, log-weights)``
        (``resampling.preserving``): the offspring then carry those weights instead of ``1 / P``."""
        num = log_weights.shape[1]
        new_log_weights = None
        self.counted = None
        if scheme is None:
            ancestors = self.ancestors_of(weights, generator)
        else:
            chosen = scheme(log_weights, generator)
            chosen, new_log_weights = chosen if isinstance(chosen, tuple) else (chosen, None)
            ancestors = self.ancestors.copy_(chosen)
        kept = None
        if not every and self.large:   # the few streams that keep their particles, row by row (a fifth of a pass)
            kept = torch.logical_not(resample).nonzero().squeeze(1)
            ancestors.index_copy_(0, kept, self.identity.expand(len(kept), num))
            if self.counted is not None:   # (every particle its own parent)
                self.counted.index_fill_(0, kept, num)
        elif not every:
            keep = torch.arange(num, device=ancestors.device).expand_as(ancestors)
            torch.where(resample.unsqueeze(-1), ancestors, keep, out=ancestors)
        self.gather_carried()
        self.sorted_ancestors = scheme is None   # systematic, or the identity where a stream kept its particles
        if new_log_weights is not None and every:
            log_weights.copy_(new_log_weights)
        elif new_log_weights is not None:
            torch.where(resample.unsqueeze(-1), new_log_weights, log_weights, out=log_weights)
        elif every:
            log_weights.fill_(-math.log(num))
        elif kept is not None:   # fill every row, then put back those of the streams that kept their particles
            held = log_weights.index_select(0, kept)
            log_weights.fill_(-math.log(num)).index_copy_(0, kept, held)
        else:
            log_weights.masked_fill_(resample.unsqueeze(-1), -math.log(num))
        return ancestors

    def gather_carried(self) -> None:
        """Gather the rows read at ``[t-1]`` by ``self.ancestors`` into the spare buffers and swap to them."""
        real, discrete, index = self.carried_real, self.carried_discrete, self.index
        rows = real[0].shape[0], discrete[0].shape[0]
        if self.carried_numpy is not None:   # one stream on the CPU: np.take, on views of the same buffers
            (real, discrete), ancestors = self.carried_numpy, self.ancestors_numpy
            for kind, count, at in ((real, rows[0], index[0]), (discrete, rows[1], index[1])):
                if count:   # ("clip": the ancestors are in range; NumPy then writes into out without a buffer.
                    # The method, not ``np.take``: its Python wrapper costs as much as the gather.)
                    kind[at].take(ancestors, axis=2, out=kind[1 - at], mode="clip")
        else:
            if rows[0]:
                torch.gather(real[index[0]], 2, self.ancestors_real, out=real[1 - index[0]])
            if rows[1]:
                torch.gather(discrete[index[1]], 2, self.ancestors_discrete, out=discrete[1 - index[1]])
        self.index = [1 - index[0] if rows[0] else index[0], 1 - index[1] if rows[1] else index[1]]
        self.resampled, self.flipped = True, bool(rows[0])
        if self.cov is not None and self.cov.ndim == 4 and self.particle_cov:   # each offspring takes its ancestor's
            self.cov = np.take_along_axis(self.cov, self.ancestors.cpu().numpy()[:, :, None, None], 1)

    def draw_block(self, block, generator) -> None:
        """The optimal proposal's draw of the block latents read at ``[t-1]``: mean plus ``chol(P') eps``."""
        factor = self.posterior.draw_factor
        if factor is None:
            return
        streams, num = self.ones.shape
        size = factor.shape[-1]
        shape = (size, streams, num) if factor.shape[0] == 1 or block.varies else (streams, size, num)
        if self.move_noise is None or tuple(self.move_noise.shape) != shape:
            self.move_noise = torch.empty(shape, dtype=torch.float64, device=factor.device)
        noise = self.move_noise.normal_(generator=generator)
        if self.posterior.arrays is not None and on_arrays(self):   # (never a varying block: it has no arrays)
            self.move_array(block, noise.numpy()[:, 0])
            return
        if block.varies:   # each particle's configuration's factor (its ancestor's configuration)
            step = varying_step(factor, self.configs_after(self.resampled), noise)
        elif factor.shape[0] == 1:   # shared by the streams: one product over (d, B P)
            step = (factor[0] @ noise.view(size, -1)).view(shape)
        else:
            step = torch.bmm(factor, noise).transpose(0, 1)
        self.real[self.index[0]].index_add_(0, block.carried_tensor, step.to(self.real.dtype))

    def move_array(self, block, noise: np.ndarray) -> None:
        """One CPU stream's block draw in NumPy: the carried rows ``+= chol(P') eps`` for ``eps`` ``(d, P)``."""
        step = self.posterior.arrays.draw_factor @ noise
        rows, values = block.carried_rows, self.real_numpy[self.index[0]]
        if rows == list(range(rows[0], rows[-1] + 1)):   # consecutive rows (the usual layout): a view
            target = values[rows[0]:rows[-1] + 1]
            np.add(target, step, out=target, casting="same_kind")
        else:
            values[rows] += step

    def configs_after(self, moved: bool) -> torch.Tensor:
        """A varying block's configurations ``(B, P)`` after this frame's resampling (``moved``): the ancestors'."""
        return torch.gather(self.block_configs, 1, self.ancestors) if moved else self.block_configs

    def sqmc_resample(self, log_weights, weights, resample, block, generator) -> torch.Tensor:
        """SQMC (``inference/qmc.py``): Hilbert-ordered resampling and the block's draw from one randomised
        Sobol set per stream; streams not flagged keep their particles, in Hilbert order. The ancestors.

        Offspring ``n`` takes the ancestor at ``U[n, 0]`` of the weights' CDF in Hilbert order and moves with
        ``Phi^-1(U[n, 1:])``. The points stay in Sobol order (``qmc.coordinate_points``): the offspring are
        ``sorted_points``' pairs numbered differently. One stream on the CPU orders and inverts in NumPy on
        views of the buffers (``sqmc_resample_array``: the same bits, a fraction of the dispatch cost).
        """
        if ARRAY_PATH and self.real_numpy is not None:
            return self.sqmc_resample_array(log_weights, weights, resample, block, generator)
        streams, num = log_weights.shape
        rows = block.carried_rows
        points = qmc.coordinate_points(streams, num, 1 + len(rows), generator)   # (1 + d, B, P)
        # (self.ancestors_numpy: one stream on the CPU; NumPy has no bfloat16 for the rows it sorts by)
        labels, coords, bound = self.sort_keys(rows)
        if ARRAY_PATH and self.ancestors_numpy is not None and self.real.dtype != torch.bfloat16:
            self.sqmc_ancestors_array(None if labels is None else labels.numpy(),
                                      None if coords is None else coords.numpy(), bound, weights,
                                      qmc.first_coordinate_order(qmc.row_shift(points[0].numpy()[0]), num,
                                                                 len(points)), resample, log_weights)
        else:
            self.sqmc_ancestors(labels, coords, bound, weights, points[0], resample, log_weights)
        self.gather_carried()
        factor = self.posterior.draw_factor if self.posterior is not None else None
        if factor is not None and self.posterior.arrays is not None and on_arrays(self):
            self.move_array(block, torch.special.ndtri(points[1:]).numpy()[:, 0])
        elif factor is not None:
            self.move_by(block, factor, torch.special.ndtri(points[1:]))
        return self.ancestors

    def sqmc_resample_array(self, log_weights, weights, resample, block, generator) -> torch.Tensor:
        """``sqmc_resample`` of one CPU stream whose values have NumPy views: the points drawn into kept buffers
        (``qmc.StreamPoints``), the order and the inverse CDF in NumPy. The bits of the tensor path."""
        rows = block.carried_rows
        points = self.stream_points
        if points is None or points.dim != 1 + len(rows):
            points = self.stream_points = qmc.StreamPoints(log_weights.shape[1], 1 + len(rows))
        points.draw(generator, self.points_ahead)
        self.points_ahead = max(1, self.points_ahead - 1)
        labels, coords, bound = self.array_sort_keys(block)
        self.sqmc_ancestors_array(labels, coords, bound, weights, (points.rank, points.scaled, points.bits),
                                  resample, log_weights)
        self.gather_carried()
        factor = self.posterior.draw_factor if self.posterior is not None else None
        if factor is not None and self.posterior.arrays is not None and on_arrays(self):
            self.move_array(block, points.normal_rows)
        elif factor is not None:
            self.move_by(block, factor, points.normals())
        return self.ancestors

    def move_by(self, block, factor, normals) -> None:
        """The SQMC block move of the carried rows: ``chol(P') eps`` for the normals ``eps`` ``(d, B, P)``."""
        size, streams, num = normals.shape
        noise = normals.reshape(size, -1)                                         # (d, B P)
        if block.varies:   # (SQMC reorders every stream, resampled or not)
            step = varying_step(factor, self.configs_after(True), noise.view(size, streams, num))
        elif factor.shape[0] == 1:
            step = (factor[0] @ noise).view(-1, streams, num)
        else:
            step = torch.bmm(factor, noise.view(size, streams, num).transpose(0, 1)).transpose(0, 1)
        self.real[self.index[0]].index_add_(0, block.carried_tensor, step.to(self.real.dtype))

    def sqmc_move_resample(self, log_weights, weights, resample, block, generator) -> torch.Tensor:
        """Bootstrap / Rao-Blackwellised SQMC: Hilbert-ordered resampling (labels, then the real rows read at
        ``[t-1]``: sampled values, or the Kalman means of the ``block``) at coordinate 0 of a fresh randomised
        Sobol set of dimension ``1 + D``, ``D`` the next frame's uniforms and normals; its digital shift is kept
        (``self.qmc_shift``) for that frame's move (``Buffers.draw_points``). Streams not flagged keep their
        particles, in Hilbert order. The ancestors."""
        streams, num = log_weights.shape
        rows = block.carried_rows if block is not None else list(range(self.program.carried_rows[0]))
        shift = qmc.digital_shift(streams, 1 + self.move_dim("step"), generator)
        first = qmc.shifted_points(shift, num, stop=1)[0]                           # (B, P)
        labels, coords, bound = self.sort_keys(rows)
        keyed = labels is not None or coords is not None   # (nothing to order by: the torch path keeps the order)
        if ARRAY_PATH and keyed and self.ancestors_numpy is not None and self.real.dtype != torch.bfloat16:
            self.sqmc_ancestors_array(None if labels is None else labels.numpy(),
                                      None if coords is None else coords.numpy(), bound, weights,
                                      qmc.first_coordinate_order(qmc.row_shift(first.numpy()[0]), num,
                                                                 shift.shape[0]), resample, log_weights)
        else:
            self.sqmc_ancestors(labels, coords, bound, weights, first, resample, log_weights)
        self.gather_carried()
        self.qmc_shift = shift
        return self.ancestors

    def array_sort_keys(self, block):
        """``sort_keys`` of the block's rows as NumPy views of the buffers, made once per buffer pair where they
        are views (at most one label, consecutive rows; the usual case), else read each frame."""
        key = (id(block), self.index[0], self.index[1])
        keys = self.key_views.get(key)
        if keys is None:
            rows = block.carried_rows
            keys = self.sort_keys(rows, self.real_numpy[:, :, None], self.discrete_numpy[:, :, None])
            program = self.program
            labels = sum(name in program.discrete_slots for name in program.discrete_cards)
            if labels <= 1 and (not rows or rows == list(range(rows[0], rows[-1] + 1))):
                self.key_views[key] = keys
        return keys

    def sort_keys(self, rows, real=None, discrete=None):
        """``(labels (B, P) or None, carried block rows (d, B, P) or None, bound on the labels)``: what the Hilbert
        order sorts by (the discrete labels, one mixed-radix number, then the curve of the block's rows); read
        from the buffers, or from ``real`` / ``discrete``, their NumPy views ``(2, E + 1, B, P)`` / ``(2, N, B, P)``."""
        program = self.program
        real, discrete = (self.real, self.discrete) if real is None else (real, discrete)
        labels, bound = None, 1
        for name, card in program.discrete_cards.items():
            if name in program.discrete_slots:
                value = discrete[self.index[1], program.discrete_slots[name]]
                labels = value if labels is None else labels * card + value
                bound *= card
        coords = None
        if rows:   # consecutive rows (the usual layout) as a view: no advanced-indexing copy
            consecutive = rows == list(range(rows[0], rows[-1] + 1))
            coords = real[self.index[0], rows[0]:rows[-1] + 1] if consecutive else real[self.index[0], rows]
        return labels, coords, bound

    def sqmc_ancestors(self, labels, coords, bound, weights, first, resample, log_weights) -> None:
        """Hilbert order, then the inverse CDF of the weights in that order at ``first`` ``(B, P)``, into
        ``self.ancestors``; the log-weights of resampled streams set to ``-log P``, the others' permuted."""
        streams, num = weights.shape
        moved = None if coords is None else coords.permute(1, 2, 0)
        order = qmc.hilbert_order(labels, moved, streams, num, finite=True, label_bound=bound)  # Gaussian means: finite
        # The inverse CDF on the weights at hand (normalised to ~1e-15): the first coordinates scaled onto
        # [0, cdf[-1]); round-off at the top lands on the last particle.
        cdf = torch.cumsum(torch.gather(weights, 1, order), 1)
        picks = torch.searchsorted(cdf, first.mul(cdf[:, -1:]), right=True).clamp_max_(num - 1)
        if isinstance(resample, torch.Tensor):
            flag = resample.unsqueeze(-1)
            torch.where(flag, torch.gather(order, 1, picks), order, out=self.ancestors)
            log_weights.copy_(torch.where(flag, torch.full_like(log_weights, -math.log(num)),
                                          torch.gather(log_weights, 1, order)))
        elif resample:
            torch.gather(order, 1, picks, out=self.ancestors)
            log_weights.fill_(-math.log(num))
        else:
            self.ancestors.copy_(order)
            log_weights.copy_(torch.gather(log_weights, 1, order))

    def sqmc_ancestors_array(self, labels, coords, bound, weights, rising, resample, log_weights) -> None:
        """``sqmc_ancestors`` of one stream on the CPU, in NumPy on views of the same tensors: the same bits.
        ``labels`` ``(1, P)`` and ``coords`` ``(d, 1, P)`` are NumPy arrays (or ``None``); ``rising`` the points'
        first coordinates in rising order, ``(rank, scaled, m)`` (``qmc.first_coordinate_order``)."""
        num = weights.shape[1]
        order = qmc.hilbert_order_array(labels, coords, bound)[0]
        ancestors = self.ancestors_numpy
        log_weights_row = self.row_numpy(log_weights)   # (the rows' views kept by the buffers)
        if resample:
            kept = self.weights_numpy
            weights_row = kept[1] if kept is not None and kept[0] is weights else weights.numpy()[0]
            cdf = np.add.accumulate(weights_row.take(order))   # (np.cumsum's sum, one wrapper fewer)
            # The search in the order of the points' first coordinates, where each search starts from the last
            # one and its branches are predictable: 2x faster than searching the points in Sobol order, the
            # same pick for every offspring. That order is read off the shift (``qmc.first_coordinate_order``),
            # and the needles U[rank, 0] cdf[-1] are scaled (2^-m cdf[-1]): the same product, rounded once
            # (2^-m is exact).
            rank, scaled, bits = rising
            needles = np.multiply(scaled.reshape(-1), 2.0 ** -bits * cdf[-1])
            # Every needle is below cdf[-1] (the points are below 1 - 2^-31), so each pick is a particle; take's
            # "clip" is the tensor path's clamp at no extra pass, should round-off ever reach the top.
            picks = cdf.searchsorted(needles, side="right")   # (the method: np.searchsorted's wrapper is ~1 us)
            ancestors[rank.reshape(-1)] = order.take(picks, mode="clip")
            self.distinct = count_distinct(picks)   # (``order`` is one-to-one: as many parents as picks)
            log_weights_row.fill(-math.log(num))
        else:
            self.distinct = num
            ancestors[:] = order
            log_weights_row[:] = log_weights_row.take(order)


ARRAY_PATH = True   # one stream on the CPU: sqmc_ancestors_array (tests turn it off to compare the two)
# One stream on the CPU applies the Gaussian block and its draw in NumPy (``fused_block.apply_block_array``,
# ``Resampling.move_array``); tests turn it off to compare with the tensor path.
ARRAY_BLOCK = True


def count_distinct(values: np.ndarray) -> int:
    """How many different values a non-decreasing ``(P,)`` array holds (one more than its steps)."""
    return int(np.count_nonzero(values[1:] != values[:-1])) + 1


def on_arrays(buffers) -> bool:
    """Whether the block runs in NumPy: one stream on the CPU in a dtype NumPy has (``Buffers.real_numpy``)."""
    return ARRAY_BLOCK and buffers.real_numpy is not None


def varying_step(factor: torch.Tensor, configs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The optimal proposal's move ``chol(P'_k) eps`` ``(d, B, P)`` of a varying block: every configuration's
    factor ``(B or 1, C, d, d)`` on the noise ``(d, B, P)``, gathered by each particle's configuration ``k``."""
    size, streams, num = noise.shape
    every = factor @ noise.transpose(0, 1).unsqueeze(1)                          # (B, C, d, P)
    index = configs[:, None, None, :].expand(streams, 1, size, num)
    return torch.gather(every.expand(streams, -1, size, num), 1, index)[:, 0].transpose(0, 1)
