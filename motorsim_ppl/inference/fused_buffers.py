"""The planned-kernel engine's working memory: its double buffers and the workspaces of large runs.

``Buffers`` holds a run's particle values (two of each buffer, swapped per frame, so a step and a
resampling gather write into the spare one instead of allocating), their per-node views, the
frame's noise, and the steps that read and write them in place: draw, summarise, normalise, and
copy a ``FusedState`` in and out. Its resampling steps come from ``fused_resampling.Resampling``.
From ``LARGE`` values per ``(B, P)`` array on a run is bound by passes over those arrays, so the
engine (here, in ``fused_block.py`` and in ``compiler/fused_plan.py``) keeps its ``Workspace``
buffers from frame to frame and draws a large noise buffer in L2-sized chunks of ``DRAW_CHUNK``.

Shapes: real values ``(2, E + 1, B, P)`` (last row ones), discrete ``(2, N, B, P)`` int64,
noise ``(R, B, P)``; log-weights and weights ``(B, P)`` float64.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from . import qmc
from .fused_resampling import Resampling
from .fused_state import FusedState, ParticleView, Slabs

LARGE = 1 << 16         # values per (B, P) array from which the engine works in its workspaces
DRAW_CHUNK = 1 << 16    # normals per call when drawing a large noise buffer (256 KiB of float32: in L2)
MOMENT_CHUNK_BYTES = 1 << 19   # weighted values per block of streams when summarising a large run (in L2)
LOG2_E = math.log2(math.e)
SPREAD = 8              # partial sums per label when a large run adds up its marginals (``spread_marginal``)


def is_large(values: int) -> bool:
    """Whether a ``(B, P)`` array of ``values`` goes through the workspaces (read at call time: tests move it)."""
    return values >= LARGE


class Workspace:
    """A kernel's ``(R, B, P)`` and ``(B, P)`` buffers, kept from frame to frame for the last shape asked for."""

    def __init__(self):
        self.key, self.buffers, self.wide = None, None, None

    def get(self, shape, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        if self.key != (tuple(shape), dtype, device):
            self.key = (tuple(shape), dtype, device)
            self.buffers = (torch.empty(shape, dtype=dtype, device=device),
                            torch.empty(shape[1:], dtype=dtype, device=device))
            self.wide = None
        return self.buffers

    def float64(self) -> torch.Tensor:
        """A float64 buffer shaped as ``get``'s ``(B, P)`` one (asked for after ``get``), kept with it."""
        if self.wide is None:
            self.wide = torch.empty(self.key[0][1:], dtype=torch.float64, device=self.key[2])
        return self.wide


class Buffers(Resampling):
    """Double buffers of the particle values and their per-node views, for ``B`` streams x ``P`` particles."""

    def __init__(self, program, streams: int, num_particles: int):
        self.program = program
        shape, device = (streams, num_particles), program.device
        self.real = torch.zeros(2, program.real_size + 1, *shape, dtype=program.dtype, device=device)
        self.real[:, -1] = 1.0     # the ones row: weighted means come out of the second-moment matmul
        self.real_views = self.real.unbind(0)
        self.discrete = torch.zeros(2, len(program.discrete_slots), *shape, dtype=torch.long, device=device)
        self.index = [0, 0]        # which real / discrete buffer holds the current values
        self.cov = self.posterior = None   # a block's covariance (B, [C,] E, E) NumPy: carried (RB) / to draw
        self.block_configs = None          # a varying block's configuration per particle (B, P), this frame
        step_block = program.step.block
        self.particle_cov = step_block is not None and step_block.per_particle   # cov (B, P, E, E), resampled
        self.move_noise = None
        self.qmc_shift = None      # bootstrap / RB SQMC: the point set whose coordinates 1: move the next frame
        self.stream_points = None  # one CPU stream's optimal-proposal SQMC: its points (qmc.StreamPoints)
        self.points_ahead = 1      # how many frames from this one draw nothing but those points (FusedEngine.run)
        self.key_views = {}        # its Hilbert sort keys' NumPy views per (block, buffer pair): array_sort_keys
        self.resampled = self.flipped = False   # this frame: some stream resampled / the real buffer swapped
        self.sorted_ancestors = False           # this frame's ancestors rise along each stream (systematic)
        self.distinct = None
        constant = torch.zeros(shape, dtype=torch.long, device=device)
        # Ancestors are written into one buffer whose expansions over the rows are made once.
        self.ancestors = torch.empty(shape, dtype=torch.long, device=device)
        real_rows, discrete_rows = program.carried_rows
        self.ancestors_real = self.ancestors.expand(real_rows, *shape)
        self.ancestors_discrete = self.ancestors.expand(discrete_rows, *shape)
        self.carried_real = [self.real[0, :real_rows], self.real[1, :real_rows]]
        self.carried_discrete = [self.discrete[0, :discrete_rows], self.discrete[1, :discrete_rows]]
        self.offspring = torch.empty(streams, num_particles + 2, dtype=torch.long, device=device)
        self.ones = torch.ones(shape, dtype=torch.long, device=device)
        self.weights_plus_two = torch.empty(shape, dtype=torch.float64, device=device)
        self.cdf = torch.empty(shape, dtype=torch.float64, device=device)
        # One stream: the first P - 1 CDF steps as a contiguous view (see ``ancestors_of``).
        self.cdf_head = self.cdf[:, :-1] if streams == 1 else self.cdf
        self.grid = torch.arange(num_particles, dtype=torch.float64, device=device) / num_particles
        self.offsets = torch.empty(streams, 1, dtype=torch.float64, device=device)
        # One stream on the CPU: NumPy views for the systematic search (``Resampling.ancestors_of``).
        self.search_numpy = self.ancestors_numpy = self.carried_numpy = self.real_numpy = self.discrete_numpy = None
        # (read per frame: a tensor's ``shape`` and ``device`` each build a Python object, ~0.3 us a look)
        self.one_cpu_stream = streams == 1 and self.cdf.device.type == "cpu"
        if streams == 1 and self.cdf.device.type == "cpu" and num_particles > 1:
            self.cdf_numpy = self.cdf.numpy()[0]
            self.search_numpy = (self.cdf_numpy[:-1], self.grid.numpy(), np.empty(num_particles))
            self.ancestors_numpy = self.ancestors.numpy()[0]
            if program.dtype != torch.bfloat16:   # (NumPy has no bfloat16) the gather of carried rows, by np.take
                self.carried_numpy = ([v.numpy() for v in self.carried_real],
                                      [v.numpy() for v in self.carried_discrete])
            if program.dtype in (torch.float32, torch.float64):   # the values (2, E + 1, P), for the block's NumPy
                self.real_numpy = self.real.numpy()[:, :, 0]
                self.discrete_numpy = self.discrete.numpy()[:, :, 0]   # (2, N, P)
        # Workspaces reused every frame: from ``LARGE`` values on, a run is bound by passes over the (B, P)
        # arrays, and a fresh multi-megabyte tensor adds its page faults (as much again as the pass).
        self.large = is_large(streams * num_particles)
        if self.large:   # (one stream steps online with a fresh Buffers per frame: no allocations it never uses)
            self.weights = torch.empty(shape, dtype=torch.float64, device=device)
            self.first_child = torch.empty(shape, dtype=torch.long, device=device)
            self.changes = torch.empty(streams, max(num_particles - 1, 0), dtype=torch.bool, device=device)
            self.identity = torch.arange(num_particles, device=device).unsqueeze(0)   # (1, P): own ancestors
        # Summaries: weights x values into one buffer, then (B, E + 1, P) @ (B, P, E + 1) with no copies. A large
        # run does it a block of streams at a time through an L2-sized stream-major workspace, so the bmm reads
        # the weighted values while they are in cache instead of after a round trip through memory (the same
        # products per stream, so the same bits; 1.3x at 1,000 x 500 in float64).
        if self.large:
            rows = program.real_size + 1
            self.moment_streams = max(1, MOMENT_CHUNK_BYTES // (rows * num_particles * self.real.element_size()))
            self.weighted = torch.empty(min(self.moment_streams, streams), rows, num_particles,
                                        dtype=program.dtype, device=device)
            # The blocks' views, made once (slicing them every frame cost ~1 ms a frame at 1,000 x 500): per
            # block, the workspace (b, E + 1, P), its weights row and value rows, and each buffer's value rows
            # (E, b, P) and stream-major values (b, P, E + 1).
            sizes = [min(self.moment_streams, streams - start) for start in range(0, streams, self.moment_streams)]
            work = [self.weighted[:size] for size in sizes]
            self.moment_blocks = [
                list(zip(work, [w.transpose(0, 1)[-1] for w in work], [w.transpose(0, 1)[:-1] for w in work],
                         self.real[r, :-1].split(self.moment_streams, 1),
                         self.real[r].permute(1, 2, 0).split(self.moment_streams, 0))) for r in (0, 1)]
            self.weight_blocks = self.weights.split(self.moment_streams, 0)   # (the normalised weights' blocks)
        else:
            self.weighted = torch.empty_like(self.real[0])
            self.weighted_by_stream = self.weighted.transpose(0, 1)
        self.real_by_stream = [self.real[0].permute(1, 2, 0), self.real[1].permute(1, 2, 0)]
        self.spread_key = None   # (K, P) of the workspaces of ``spread_marginal``, made at the first large frame
        self.history = None   # a SummaryHistory while a small run records its frames (``FusedEngine.run``)
        self.weights_numpy = self.log_weights_numpy = None   # (tensor, its NumPy row): views kept for one stream
        self.kept_history = None   # the last one, for the next run of as many frames (``summary_history``)
        self.views = {}
        for r in (0, 1):
            for d in (0, 1):
                views = {n: self.real[r, a:b] for n, (a, b) in program.real_slots.items()}
                # (name, "flat"): the same rows as (D, B P), for kernels that write with index_select.
                views.update({(n, "flat"): self.real[r, a:b].view(b - a, -1) for n, (a, b) in
                              program.real_slots.items()})
                views.update({n: self.discrete[d, j] for n, j in program.discrete_slots.items()})
                views.update({(n, "flat"): self.discrete[d, j].view(-1) for n, j in program.discrete_slots.items()})
                views.update({n: constant for n in program.constants})
                views.update({(n, "flat"): constant.view(-1) for n in program.constants})
                if streams == 1 and device == "cpu" and program.dtype == torch.float32:   # (name, "numpy"): the
                    # same rows as NumPy views, for kernels that take one float32 stream's arithmetic (or copies) to
                    # NumPy: real (D, 1, P), discrete (1, P)
                    views.update({(n, "numpy"): self.real[r, a:b].numpy() for n, (a, b) in program.real_slots.items()})
                    views.update({(n, "numpy"): self.discrete[d, j].numpy() for n, j in program.discrete_slots.items()})
                    views.update({(n, "numpy"): constant.numpy() for n in program.constants})
                self.views[r, d] = views
        self.noise, self.noise_views, self.uniform = {}, {}, {}
        for key, part in (("first", program.first), ("step", program.step)):
            rows = max((stop for _, stop in part.noise_rows.values()), default=0)
            self.noise[key] = torch.empty(rows, *shape, dtype=program.dtype, device=device) if rows else None
            views = {n: self.noise[key][a:b] for n, (a, b) in part.noise_rows.items()}
            count = len(part.uniform_rows)
            self.uniform[key] = torch.empty(count, *shape, dtype=torch.float64, device=device) if count else None
            views.update({n: self.uniform[key][j] for n, j in part.uniform_rows.items()})
            self.noise_views[key] = views

    # -- state in and out ---------------------------------------------------------------
    def load(self, state: FusedState) -> None:
        """Start from ``state``'s particles (copied into buffer 0)."""
        self.real[0].copy_(state.real)
        self.discrete[0].copy_(state.discrete)
        self.cov = None if state.block_cov is None else state.block_cov.numpy().copy()
        self.qmc_shift = state.qmc_shift

    def store(self, state: FusedState, *, summary: Slabs, **changes) -> FusedState:
        """A new ``FusedState`` holding copies of the current particles and this frame's summaries.

        Resampling gathers only the rows read at ``[t-1]``; the state gets every row resampled (from the
        frame's values before resampling), so ``state.values`` are this frame's particles.
        """
        real, discrete = self.real[self.index[0]].clone(), self.discrete[self.index[1]].clone()
        carried = self.program.carried_rows[0]
        if self.resampled and carried < real.shape[0] - 1:
            before = self.real[1 - self.index[0]] if self.flipped else self.real[self.index[0]]
            full = torch.gather(before, 2, self.ancestors.expand(real.shape[0], *self.ancestors.shape))
            full[:carried] = real[:carried]
            real = full
        marginals, active, means, covs = summary.read(self.program)
        readout = {"marginal": {n: v[:, 0] for n, v in marginals.items()},
                   "active": {n: v[:, 0] for n, v in active.items()},
                   "mean": {n: v[:, 0] for n, v in means.items()}, "cov": {n: v[:, 0] for n, v in covs.items()}}
        values = {n: discrete[j] for n, j in self.program.discrete_slots.items()}
        values.update({n: torch.zeros_like(real[0], dtype=torch.long) for n in self.program.constants})
        if self.program.method != "rao_blackwell":
            values.update({n: real[a:b].permute(1, 2, 0) for n, (a, b) in self.program.real_slots.items()
                           if isinstance(n, str)})   # (not an input's second slot, (name, "[t]"))
        return FusedState(t=changes["t"], streams=changes["streams"], num_particles=state.num_particles,
                          squeeze=changes["squeeze"], log_evidence=changes["log_evidence"],
                          generator_state=changes["generator_state"], real=real, discrete=discrete,
                          log_weights=changes["log_weights"], summary=readout, info=changes["info"],
                          particles=ParticleView(values),
                          block_cov=None if self.cov is None else torch.from_numpy(self.cov.copy()),
                          qmc_shift=None if self.qmc_shift is None else self.qmc_shift.clone())

    def reset(self) -> Buffers:
        """Back to the state of new buffers (zero values, the ones row, buffer 0, no block covariance)."""
        self.real.zero_()
        self.real[:, -1] = 1.0
        self.discrete.zero_()
        self.index = [0, 0]
        self.cov = self.posterior = self.qmc_shift = self.block_configs = None
        self.resampled = self.flipped = False
        self.points_ahead = 1
        if self.stream_points is not None:
            self.stream_points.discard()
        return self

    def summary_history(self, frames: int, limit: int) -> SummaryHistory:
        """A ``SummaryHistory`` for a run of ``frames``: the last run's (reset) when it had as many, else a new one
        (kept with these buffers: a run overwrites every row it reads, and runs never share buffers)."""
        kept = self.kept_history
        if kept is None or kept.key != (frames, limit):
            kept = self.kept_history = SummaryHistory(self, frames, limit)
            kept.key = (frames, limit)
        kept.count = kept.first = 0
        return kept

    # -- one frame ------------------------------------------------------------------------
    def begin_frame(self) -> None:
        self.resampled = self.flipped = self.sorted_ancestors = False
        self.counted = None
        self.distinct = None   # one CPU stream: the frame's count of distinct parents, where resampling made it

    def current(self) -> dict:
        return self.views[tuple(self.index)]

    def swap(self, real: bool, discrete: bool) -> None:
        self.index = [self.index[0] ^ real, self.index[1] ^ discrete]

    def draw(self, key: str, generator) -> dict:
        noise = self.noise[key]
        if noise is not None:
            # torch draws the uniforms of a whole call, then maps them to normals in blocks of 16: chunks of a
            # multiple of 16 give the same bits as one call, and from L2 instead of memory (1.1-1.5x). (A GPU
            # draws a whole buffer in one launch.)
            if noise.numel() > DRAW_CHUNK and noise.numel() % 16 == 0 and noise.device.type == "cpu":
                for chunk in noise.view(-1).split(DRAW_CHUNK):
                    chunk.normal_(generator=generator)
            else:
                noise.normal_(generator=generator)
        if self.uniform[key] is not None:
            self.uniform[key].uniform_(generator=generator)
        return self.noise_views[key]

    def draw_points(self, key: str, generator) -> dict:
        """The frame's uniforms and normals from quasi-random points (bootstrap / Rao-Blackwellised SQMC): the
        uniforms are the points' first coordinates (discrete kernels invert their flat CDFs there), the
        normals ``Phi^-1`` of the rest. Frame 0 draws a fresh set; later frames take coordinates ``1:`` of the
        set the previous frame resampled with (``Resampling.sqmc_move_resample``), so offspring ``n`` moves
        with the point whose coordinate 0 picked its ancestor."""
        noise, uniform = self.noise[key], self.uniform[key]
        counts = (0 if uniform is None else uniform.shape[0], 0 if noise is None else noise.shape[0])
        if not sum(counts):
            return self.noise_views[key]
        num = self.ones.shape[1]
        if key == "first" or self.qmc_shift is None:
            points = qmc.shifted_points(qmc.digital_shift(self.ones.shape[0], sum(counts), generator), num)
        else:
            points = qmc.shifted_points(self.qmc_shift, num, start=1)
        if counts[0]:
            uniform.copy_(points[:counts[0]])
        if counts[1]:
            noise.copy_(torch.special.ndtri(points[counts[0]:]))
        return self.noise_views[key]

    def move_dim(self, key: str = "step") -> int:
        """How many quasi-random coordinates the slice's kernels take (uniform rows and normal rows)."""
        return sum(0 if part is None else part.shape[0] for part in (self.uniform[key], self.noise[key]))

    def summarise(self, slabs: Slabs, row: int, current: dict, weights: torch.Tensor) -> None:
        """Marginals and value counts of discrete latents; weighted first and second moments of real ones.

        With a ``history`` (a small run), the frame's values are copied there and summarised with the frames
        around them (``SummaryHistory.flush``); the weights are already in it (``weights_out``).
        """
        if self.history is not None:
            self.history.record(self, slabs, row, weights)
            return
        weights_plus_two = None
        for name, rows in slabs.marginal_rows.items():
            # One scatter of w + 2 gives 2 n_k + m_k (n_k particles, mass m_k <= 1): both
            # are read back exactly enough (n_k = floor(s / 2); m_k to ~1e-13 absolute).
            if weights_plus_two is None:
                weights_plus_two = torch.add(weights, 2.0, out=self.weights_plus_two)
            if self.large:
                self.spread_marginal(rows[row], current[name], weights_plus_two)
            else:
                rows[row].scatter_add_(1, current[name], weights_plus_two)
        if slabs.moments is not None:
            if self.large:
                self.moments_by_blocks(slabs.moment_rows[row], weights)
            else:
                torch.mul(self.real_views[self.index[0]], weights.to(self.program.dtype), out=self.weighted)
                torch.bmm(self.weighted_by_stream, self.real_by_stream[self.index[0]], out=slabs.moment_rows[row])

    def spread_marginal(self, out: torch.Tensor, labels: torch.Tensor, weights_plus_two: torch.Tensor) -> None:
        """``out[b, k] += sum_p [labels_bp = k] (w_bp + 2)`` ``(B, K)`` for a large run, over ``SPREAD`` partial sums.

        A stream's particles mostly share one label, and one scatter into ``K`` bins then adds each value to the
        same bin as the last: a chain of dependent additions (4x slower than scattering distinct bins). Particle
        ``p`` goes to bin ``k + K (p mod SPREAD)`` of a ``(B, SPREAD K)`` workspace instead, whose ``SPREAD``
        groups are summed into ``out``: the same sums in another order (~1e-13 absolute at 500 particles)."""
        streams, num = labels.shape
        card = out.shape[1]
        key = (card, num)
        if self.spread_key != key:
            self.spread_key = key
            self.spread_offsets = (torch.arange(num, device=labels.device) % SPREAD * card).unsqueeze(0)
            self.spread_index = torch.empty(streams, num, dtype=torch.long, device=labels.device)
            self.spread_bins = torch.empty(streams, SPREAD * card, dtype=torch.float64, device=labels.device)
        index = torch.add(labels, self.spread_offsets, out=self.spread_index)
        bins = self.spread_bins.zero_().scatter_add_(1, index, weights_plus_two)
        out.add_(bins.view(streams, SPREAD, card).sum(1))

    def moments_by_blocks(self, out: torch.Tensor, weights: torch.Tensor) -> None:
        """``out[b] = sum_p w_bp y_bp y_bp^T`` ``(B, E + 1, E + 1)`` (``y`` the values and the ones row), for
        ``moment_streams`` streams at a time through the ``(b, E + 1, P)`` workspace. The ones row times ``w``
        is ``w``: the weights are converted into that row and only the value rows are multiplied."""
        blocks = zip(self.moment_blocks[self.index[0]],
                     self.weight_blocks if weights is self.weights else weights.split(self.moment_streams, 0),
                     out.split(self.moment_streams, 0))
        for (work, weight_row, value_rows, values, by_stream), block_weights, block_out in blocks:
            torch.mul(values, weight_row.copy_(block_weights), out=value_rows)
            torch.bmm(work, by_stream, out=block_out)

    def weights_out(self) -> torch.Tensor | None:
        """Where this frame's weights go: the summary history's row on a small run (no copy later), else None."""
        if self.history is None:
            return None
        history = self.history
        row = history.weight_rows[history.count]   # the row ``record`` fills next, with this frame's values
        if history.weight_rows_numpy is not None:   # its NumPy view, for ``square_sum`` (made once per run)
            self.weights_numpy = (row, history.weight_rows_numpy[history.count])
        return row

    def row_numpy(self, log_weights: torch.Tensor) -> np.ndarray:
        """One stream's log-weights ``(1, P)`` as a NumPy row, the view kept while the run passes the same tensor
        (``.numpy()`` and the indexing cost as much as the ``argmax`` that reads it)."""
        kept = self.log_weights_numpy
        if kept is None or kept[0] is not log_weights:
            kept = self.log_weights_numpy = (log_weights, log_weights.numpy()[0])
        return kept[1]

    def normalise(self, log_weights: torch.Tensor, evidence: bool = True, out: torch.Tensor | None = None):
        """``log_w -= log sum_p exp log_w`` in place: ``(log normaliser (B, 1), weights exp log_w (B, P))``.

        Below ``LARGE``, ``torch.logsumexp``'s own steps (so the same bits). A large run takes one exponential
        instead of two, and as ``exp2``: the weights are ``2^((log_w - m) log2 e) / S`` from the terms of ``S``
        (``m`` the peak), ``m + log S`` the normaliser, both within a few ulps of ``logsumexp``'s steps.
        One small stream on the CPU, where each torch call costs more than its arithmetic: ``log_softmax``
        in place gives ``log_w - m - log S`` (``m`` the peak log-weight, ``S = sum_p exp(log_w_p - m)``),
        whose largest entry is exactly ``-log S``, so ``log Z = m + log S`` comes back with two host reads:
        three calls (``argmax``, ``log_softmax``, ``exp``) where ``logsumexp``, the subtraction and ``exp``
        make eleven, and ``logsumexp``'s formula (its sum in another order: the same value to ~1e-16). The
        normaliser is then a Python float; a collapsed stream's is NaN instead of ``-inf`` (both caught as
        non-finite). A frame without ``evidence`` keeps ``logsumexp`` itself,
        which adds exactly 0 to normalised weights.
        """
        if self.large:   # one exp: w = exp(log_w - m) / S, and log_w -= m + log S
            peak = log_weights.amax(1, keepdim=True)
            peak.nan_to_num_(nan=math.nan, posinf=0.0, neginf=0.0)   # (an infinite peak: 0, as logsumexp takes it)
            # exp(d) as 2^(d log2 e): torch's float64 exp2 is vectorised where its exp is not (0.25 vs 0.86 ms at
            # 500,000 values); d = log_w - m is exact near the peak, so the product rounds once (~1e-16 relative
            # where the weights matter, 6e-15 at d = -60).
            weights = torch.sub(log_weights, peak, out=self.weights).mul_(LOG2_E).exp2_()
            total = weights.sum(1, keepdim=True)
            # times 1 / S rather than divided by S: a vectorised multiply where a divide is 2-3x slower (within an
            # ulp of the quotient)
            weights.mul_(torch.reciprocal(total))
            log_normaliser = total.log_().add_(peak)
            log_weights.sub_(log_normaliser)
            return log_normaliser, weights
        if evidence and self.one_cpu_stream:
            row = self.row_numpy(log_weights)   # the peak by NumPy, on a view (a max is exact: the same value)
            # ``log_softmax`` is non-decreasing in each entry, so the peak's entry is the output's largest: one
            # ``argmax`` (a C method, where ``max`` goes through Python) reads both maxima at the same index.
            top = int(row.argmax())
            peak = float(row[top])
            # In place: the kernel reduces each row before it writes it (checked against a copy in the tests).
            torch.log_softmax(log_weights, 1, out=log_weights)
            log_normaliser = peak - float(row[top])
            return log_normaliser, torch.exp(log_weights, out=out) if out is not None else torch.exp(log_weights)
        log_normaliser = torch.logsumexp(log_weights, 1, keepdim=True)
        log_weights.sub_(log_normaliser)
        return log_normaliser, torch.exp(log_weights, out=out) if out is not None else torch.exp(log_weights)

    def square_sum(self, weights: torch.Tensor) -> torch.Tensor:
        """``sum_p w_p^2`` ``(B,)`` (``1 / ESS``), as a squared norm when large; one stream on the CPU sums with
        NumPy (a float, as that stream uses it)."""
        # One stream on the CPU sums with NumPy whether or not a history holds the weights: a run (history)
        # and init/step (none) must round alike, since at equal weights the sum sits on SQMC's limit 1 / P.
        if self.one_cpu_stream and not self.large:
            kept = self.weights_numpy   # the history row's view when ``weights`` is that row (``weights_out``)
            row = kept[1] if kept is not None and kept[0] is weights else weights.numpy()[0]
            return float(row @ row)
        if not self.large:
            return torch.linalg.vecdot(weights, weights)
        # The 2-norm squared: one pass over the weights where ``vecdot`` (or a product and a sum) makes two at this
        # size; the same sum of squares to its last bit or two (the root and its square round once each).
        return torch.linalg.vector_norm(weights, dim=1).square_()


class SummaryHistory:
    """A small run's last ``size`` frames of values and weights, summarised a block of frames at a time.

    At one stream and 500 particles a frame is bound by torch calls: recording its values is two
    copies, where summarising it is five calls (``w + 2``, the marginal's scatter, the weights' cast,
    the weighted values, the moments' ``bmm``); ``flush`` makes those five over ``size`` frames at
    once. The scatter adds each frame's particles in the same order, and ``bmm`` multiplies the same
    matrices, so the summaries are the bits of a frame-by-frame run (``init``/``step``).

    Shapes: ``weights`` ``(S, B, P)`` float64, ``real`` ``(S, E + 1, B, P)``, ``discrete`` ``(S, N, B, P)``.
    """

    def __init__(self, buffers: Buffers, frames: int, limit: int):
        streams, num = buffers.real.shape[-2:]
        self.size = max(1, min(frames, limit // (streams * num)))
        self.first = 0   # the slab row of history row 0
        program, device = buffers.program, buffers.real.device
        self.weights = torch.empty(self.size, streams, num, dtype=torch.float64, device=device)
        self.weight_rows = self.weights.unbind(0)   # each frame's row as a view made once
        self.weight_rows_numpy = list(self.weights.numpy()[:, 0]) if streams == 1 and device.type == "cpu" else None
        self.real = torch.empty(self.size, *buffers.real.shape[1:], dtype=buffers.real.dtype, device=device) \
            if program.real_dims else None
        self.discrete = torch.empty(self.size, *buffers.discrete.shape[1:], dtype=torch.long, device=device) \
            if len(program.discrete_slots) else None
        self.slots = {name: program.discrete_slots[name] for name in program.discrete_slots}
        self.count = 0   # frames recorded since the last flush: the next row of every buffer
        # One stream on the CPU: the value rows as NumPy views, for the copies in ``record``.
        self.numpy = None
        if streams == 1 and device.type == "cpu" and buffers.real.dtype != torch.bfloat16:
            self.numpy = tuple(None if v is None else v.numpy() for v in (self.real, self.discrete, buffers.real,
                                                                          buffers.discrete))

    def record(self, buffers: Buffers, slabs: Slabs, row: int, weights: torch.Tensor) -> None:
        """Copy frame ``row``'s values (its weights are already in ``self.weights``); flush a full block."""
        if self.count == 0:
            self.first = row
        numpy = self.numpy
        if self.real is not None:
            if numpy is None:
                self.real[self.count].copy_(buffers.real[buffers.index[0]])
            else:   # one stream on the CPU: a NumPy copy between views (a third of a torch call's time)
                np.copyto(numpy[0][self.count], numpy[2][buffers.index[0]])
        if self.discrete is not None and slabs.marginal:
            if numpy is None:
                self.discrete[self.count].copy_(buffers.discrete[buffers.index[1]])
            else:
                np.copyto(numpy[1][self.count], numpy[3][buffers.index[1]])
        self.count += 1
        if self.count == self.size:
            self.flush(slabs)

    def flush(self, slabs: Slabs) -> None:
        """Summarise the recorded frames into their slab rows (what ``Buffers.summarise`` writes per frame)."""
        count, rows = self.count, slice(self.first, self.first + self.count)
        if not count:
            return
        weights = self.weights[:count]
        if slabs.marginal:
            plus_two = weights + 2.0
            for name, slab in slabs.marginal.items():
                slab[rows].scatter_add_(2, self.discrete[:count, self.slots[name]], plus_two)
        if slabs.moments is not None:
            weighted = self.real[:count] * weights.to(self.real.dtype).unsqueeze(1)    # (S, E + 1, B, P)
            left = weighted.permute(0, 2, 1, 3).reshape(-1, *weighted.shape[1:2], weighted.shape[-1])
            right = self.real[:count].permute(0, 2, 3, 1).reshape(-1, weighted.shape[-1], weighted.shape[1])
            torch.bmm(left, right, out=slabs.moments[rows].view(-1, *slabs.moments.shape[2:]))
        self.count = 0
