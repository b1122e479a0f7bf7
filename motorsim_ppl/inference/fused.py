"""A fused bootstrap particle filter: the whole sequence in one loop over preallocated buffers.

The generic engine (``smc.py`` driving ``programs.SlicePrograms``) resolves parents,
builds zero increments, normalises twice and re-derives the weights for every
summary on every frame; at one stream and 500 particles a frame is bound by the
~170 torch calls that makes, not by arithmetic (``BENCHMARKS.md``, issue 7).
Here ``fused_plan.py`` turns the declaration into plain kernels once (constants
such as log-tables, ``gain * targets`` and noise scales precomputed) and
``FusedBootstrap.run`` executes them on fixed buffers:

* values live component-major: real latents in one ``(E + 1, B, P)`` float32
  buffer (the last row is ones, so one batched ``matmul`` gives every weighted
  mean and second moment), discrete latents in one ``(N, B, P)`` int64 buffer;
  two of each, swapped per frame, so a step and a resampling gather write into
  the spare buffer instead of allocating;
* every normal of a frame is drawn by one ``normal_`` on a ``(R, B, P)`` buffer
  (``R`` noise rows), every uniform by one ``uniform_``;
* observations are checked once for the whole sequence; log-weights and the
  evidence stay float64, normalised in one pass (the increments are relative to
  normalised weights, so no second pass is needed for precision);
* systematic resampling per stream when ``ESS < tau P``, on the weights already at hand
  (``FusedBootstrap._ancestors``), gathering only the values read as ``[t-1]``.

Shapes: ``B`` streams, ``P`` particles, ``T`` frames, ``E`` real latent dims;
log-weights ``(B, P)`` float64; the result is a ``FilterResult``.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from ..errors import InferenceError, ModelError
from .resampling import COUNTING_MIN_SIZE
from .results import FilterResult


@dataclass
class FusedSlice:
    """The kernels of one slice, in topological order.

    ``kernels``: ``fn(current, previous, noise) -> None``, each writing one latent's
    values into ``current[name]`` (views into the buffers; ``previous`` holds the
    ``[t-1]`` values, ``noise`` the frame's normals / uniforms by node name).
    ``observations``: ``(name, fn, constant)`` with ``fn(current, previous, value) ->
    (log_density, scale)``: the particles' log-density of the observed ``value`` is
    ``scale * log_density + constant``; ``constant``, a float shared by every
    particle, cancels in the weights and only enters the evidence.
    ``noise_rows``: real node -> ``(start, stop)`` rows of the normal buffer;
    ``uniform_rows``: discrete node -> its row of the uniform buffer.
    ``swap_real`` / ``swap_discrete``: whether the slice writes new values of that kind
    (a slice of only ``Persist`` discrete nodes keeps the discrete buffer as it is).
    """

    kernels: list
    observations: list
    noise_rows: dict = field(default_factory=dict)
    uniform_rows: dict = field(default_factory=dict)
    swap_real: bool = True
    swap_discrete: bool = True


@dataclass
class FusedProgram:
    """What ``fused_plan.build_program`` hands to the engine: no graph, only slots, kernels and tensors.

    ``real_slots``: latent real node -> ``(start, stop)`` rows; ``discrete_slots``: latent
    discrete node -> row; ``constants``: discrete latents of cardinality 1 (always 0).
    ``discrete_cards`` / ``real_dims``: the nodes summarised per frame; ``slice0_nodes``:
    latents that exist at frame 0 (others read NaN there, as in the generic engine).
    ``observed_real``: observed node -> True for real, False for discrete.
    ``sequence_fn``: ``ObservationChecker.sequence``. ``initial_log_weights``: ``(P,)``
    float64 (``-log P`` plus, with a stratified allocation, ``log p - log q``).
    """

    real_slots: dict
    discrete_slots: dict
    constants: tuple
    discrete_cards: dict
    real_dims: dict
    slice0_nodes: frozenset
    observed_real: dict
    first: FusedSlice
    step: FusedSlice
    sequence_fn: Callable
    initial_log_weights: torch.Tensor
    carried_rows: tuple = (0, 0)   # leading real / discrete rows read as [t-1]: the ones resampling gathers
    dtype: torch.dtype = torch.float32

    @property
    def real_size(self) -> int:
        return max((stop for _, stop in self.real_slots.values()), default=0)


class Buffers:
    """Double buffers of the particle values and their per-node views, for ``B`` streams x ``P`` particles."""

    def __init__(self, program: FusedProgram, streams: int, num_particles: int):
        shape = (streams, num_particles)
        self.real = torch.zeros(2, program.real_size + 1, *shape, dtype=program.dtype)
        self.real[:, -1] = 1.0     # the ones row: weighted means come out of the second-moment matmul
        self.discrete = torch.zeros(2, len(program.discrete_slots), *shape, dtype=torch.long)
        constant = torch.zeros(shape, dtype=torch.long)
        self.real_views, self.discrete_views = [self.real[0], self.real[1]], [self.discrete[0], self.discrete[1]]
        # Ancestors are written into one buffer whose expansions over the rows are made once.
        self.ancestors = torch.empty(shape, dtype=torch.long)
        real_rows, discrete_rows = program.carried_rows
        self.ancestors_real = self.ancestors.expand(real_rows, *shape)
        self.ancestors_discrete = self.ancestors.expand(discrete_rows, *shape)
        self.carried_real = [self.real[0, :real_rows], self.real[1, :real_rows]]
        self.carried_discrete = [self.discrete[0, :discrete_rows], self.discrete[1, :discrete_rows]]
        self.offspring = torch.empty(streams, num_particles + 2, dtype=torch.long)
        self.ones = torch.ones(shape, dtype=torch.long)
        self.weights_plus_two = torch.empty(shape, dtype=torch.float64)
        self.cdf = torch.empty(shape, dtype=torch.float64)
        # One stream: the first P - 1 CDF steps as a contiguous view (see FusedBootstrap._ancestors).
        self.cdf_head = self.cdf[:, :-1] if streams == 1 else self.cdf

        # Summaries: weights x values into one buffer, then (B, E + 1, P) @ (B, P, E + 1) with no copies.
        self.weighted = torch.empty_like(self.real[0])
        self.weighted_by_stream = self.weighted.transpose(0, 1)
        self.real_by_stream = [self.real[0].permute(1, 2, 0), self.real[1].permute(1, 2, 0)]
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
                self.views[r, d] = views
        self.noise, self.noise_views, self.uniform, self.uniform_views = {}, {}, {}, {}
        for key, part in (("first", program.first), ("step", program.step)):
            rows = max((stop for _, stop in part.noise_rows.values()), default=0)
            self.noise[key] = torch.empty(rows, *shape, dtype=program.dtype) if rows else None
            views = {n: self.noise[key][a:b] for n, (a, b) in part.noise_rows.items()}
            count = len(part.uniform_rows)
            self.uniform[key] = torch.empty(count, *shape, dtype=torch.float64) if count else None
            views.update({n: self.uniform[key][j] for n, j in part.uniform_rows.items()})
            self.noise_views[key] = views

    def draw_offsets(self, frames: int, generator) -> None:
        """The systematic-resampling uniforms of every frame, drawn once; the grids too at small sizes."""
        streams, num = self.ones.shape
        offsets = torch.rand(frames, streams, 1, dtype=torch.float64, generator=generator)
        self.negative_offsets = (-offsets).unbind(0)
        self.grids = None
        if streams * num < COUNTING_MIN_SIZE:
            grid = torch.arange(num, dtype=torch.float64) / num
            self.grids = torch.add(grid, offsets, alpha=1.0 / num).unbind(0)


class FusedBootstrap:
    """The fused bootstrap filter; ``run`` only (no online ``init``/``step``, no novelty).

    Parameters
    ----------
    program : a ``FusedProgram``.
    num_particles : ``P``.
    ess_threshold : resample a stream when ``ESS < ess_threshold * P``.
    seed : seed of the run's ``torch.Generator`` (same seed, same bits).
    """

    def __init__(self, program: FusedProgram, num_particles: int, ess_threshold: float = 0.5, seed: int = 0):
        self.program, self.num_particles = program, num_particles
        self.ess_threshold, self.seed = ess_threshold, seed

    def init(self, *args, **kwargs):
        raise ModelError("the fused backend runs whole sequences only (run); compile with backend='generic' "
                         "for online init/step")

    step = init

    def run(self, observations: dict, progress: bool = False) -> FilterResult:
        """Filter whole sequences ``{name: (T, ...) or (B, T, ...)}``; returns a ``FilterResult``."""
        program, num = self.program, self.num_particles
        values, present, streams, squeeze, frames = program.sequence_fn(observations)
        present, self._masks = self._presence(values, present)
        frame_values, counts, self._absent = self._frames(values, present)
        buffers = Buffers(program, streams, num)
        generator = torch.Generator().manual_seed(self.seed)
        buffers.draw_offsets(frames, generator)
        log_weights = program.initial_log_weights.expand(streams, num).clone()
        # 1 / sum w^2 < tau P  <=>  sum w^2 > 1 / (tau P); tau = 0 never resamples.
        limit = 1.0 / (self.ess_threshold * num) if self.ess_threshold > 0 else math.inf
        record = self._record(frames, streams)
        index = [0, 0]   # which real / discrete buffer holds the current values
        for t in range(frames):
            part = program.first if t == 0 else program.step
            previous = buffers.views[tuple(index)] if t else {}
            if t:
                index = [index[0] ^ part.swap_real, index[1] ^ part.swap_discrete]
            current = buffers.views[tuple(index)]
            noise = self._draw(buffers, "first" if t == 0 else "step", generator)
            for kernel in part.kernels:
                kernel(current, previous, noise)
            self._reweight(part, current, previous, log_weights, frame_values, counts, t, streams)
            log_normaliser = torch.logsumexp(log_weights, 1, keepdim=True)
            log_weights.sub_(log_normaliser)
            weights = torch.exp(log_weights)
            self._summarise(record, t, current, buffers, index[0], weights)
            square_sum = torch.linalg.vecdot(weights, weights)
            record["log_normaliser"].append(log_normaliser)
            if streams == 1:   # a Python float: one sync, no comparison op
                square_sum = float(square_sum)
                resample = resampled = square_sum > limit
            else:
                resample = square_sum > limit
                resampled = int(resample.sum())
            record["square_sum"].append(square_sum)
            record["resampled"].append(resample)
            if resampled:
                if streams * num >= COUNTING_MIN_SIZE and not bool(torch.isfinite(log_normaliser).all()):
                    # The counting resampler cannot take a collapsed stream's NaN weights: judge now.
                    self._check_collapse(torch.cat(record["log_normaliser"], 1))
                index = self._resample(buffers, index, log_weights, weights, resample, resampled == streams, t)
        return self._result(record, present, streams, squeeze, frames)

    # -- the steps ----------------------------------------------------------------------
    def _presence(self, values, present):
        """Per-frame presence ``(B, T)`` and, for real nodes, per-coordinate masks ``{(name, t): (D, B, 1)}``.

        A mask exists only for the frames where some stream has some coordinates but not all
        (per-dimension missing data); elsewhere the unmasked density is exact. ``self._counts``
        keeps how many coordinates each stream observed ``(B, T)``, for the density's constant.
        """
        frames, masks, self._counts = {}, {}, {}
        for name, mask in present.items():
            if not self.program.observed_real[name]:
                frames[name], self._counts[name] = mask, mask.double()
                continue
            frames[name], dim = mask.any(-1), mask.shape[-1]
            self._counts[name] = mask.double().sum(-1) / dim
            partial = (mask.any(-1) & ~mask.all(-1)).any(0)
            for t in partial.nonzero().flatten().tolist():
                masks[name, t] = mask[:, t].t().unsqueeze(-1).to(values[name].dtype).contiguous()
        return frames, masks

    def _frames(self, values, present):
        """Per-frame values (real ``(D, B, 1)``, discrete ``(B, 1)``), presence counts and absence masks ``(B, T)``."""
        frame_values, counts = {}, {}
        for name, value in values.items():
            if self.program.observed_real[name]:
                frame_values[name] = value.permute(1, 2, 0).unsqueeze(-1).contiguous().unbind(0)
            else:
                frame_values[name] = value.t().unsqueeze(-1).contiguous().unbind(0)
            counts[name] = present[name].sum(0).tolist()
        return frame_values, counts, {n: ~p for n, p in present.items()}

    @staticmethod
    def _draw(buffers, key, generator):
        if buffers.noise[key] is not None:
            buffers.noise[key].normal_(generator=generator)
        if buffers.uniform[key] is not None:
            buffers.uniform[key].uniform_(generator=generator)
        return buffers.noise_views[key]

    def _reweight(self, part, current, previous, log_weights, frame_values, counts, t, streams):
        """``log_w += log p(obs_t | particles)`` for the streams that observed the node; missing ones predict."""
        for name, fn, _ in part.observations:
            seen = counts[name][t]
            if not seen:
                continue
            mask = self._masks.get((name, t))
            if mask is None:
                density, scale = fn(current, previous, frame_values[name][t])
            else:
                density, scale = fn(current, previous, frame_values[name][t], mask)
            if seen == streams:
                log_weights.add_(density, alpha=scale)
            else:
                density = (density * scale).expand_as(log_weights).clone()
                log_weights.add_(density.masked_fill_(self._absent[name][:, t:t + 1], 0.0))

    def _record(self, frames, streams):
        """Per-frame outputs; the summaries are written into preallocated ``(T, B, ...)`` slabs."""
        program = self.program
        record = {"log_normaliser": [], "square_sum": [], "resampled": []}
        for name, card in program.discrete_cards.items():
            if name not in program.constants:
                record[name] = torch.zeros(frames, streams, card, dtype=torch.float64)
                record[name, "frames"] = record[name].unbind(0)
        size = program.real_size + 1
        record["moments"] = torch.empty(frames, streams, size, size, dtype=program.dtype)
        record["moments", "frames"] = record["moments"].unbind(0)
        return record

    def _summarise(self, record, t, current, buffers, real_index, weights):
        """Marginals and value counts of discrete latents; weighted first and second moments of real ones."""
        weights_plus_two = None
        for name in self.program.discrete_slots:
            # One scatter of w + 2 gives 2 n_k + m_k (n_k particles, mass m_k <= 1): both
            # are read back exactly enough (n_k = floor(s / 2); m_k to ~1e-13 absolute).
            if weights_plus_two is None:
                weights_plus_two = torch.add(weights, 2.0, out=buffers.weights_plus_two)
            record[name, "frames"][t].scatter_add_(1, current[name], weights_plus_two)
        if self.program.real_dims:
            torch.mul(buffers.real_views[real_index], weights.to(self.program.dtype), out=buffers.weighted)
            torch.bmm(buffers.weighted_by_stream, buffers.real_by_stream[real_index],
                      out=record["moments", "frames"][t])

    def _ancestors(self, weights, buffers, t):
        """Systematic ancestors ``(B, P)`` into ``buffers.ancestors``: grid ``v_j = (j + U) / P`` on the CDF.

        The scheme of ``resampling.systematic``, run on the weights already at hand (they sum
        to 1 within ~1e-15) instead of re-deriving them from the log-weights: its search path
        costs ~13 ops per call at small sizes, its counting path 8 ms at 1,000 x 500 here,
        mostly spent making the ancestors bit-identical to the search, which this backend
        does not promise. Below ``COUNTING_MIN_SIZE`` particles in all: ``searchsorted`` over the
        first ``P - 1`` CDF steps (round-off at the top lands on the last particle, never past
        it). From there, O(P) counting: ``a_j = #{k : m_k <= j}`` with ``m_k = #{j : v_j < cdf_k}
        = ceil(P cdf_k - U)``, a histogram and a cumulative sum (1.8 ms at 1,000 x 500).
        """
        streams, num = weights.shape
        cdf = torch.cumsum(weights, 1, out=buffers.cdf)
        if buffers.grids is not None:
            ancestors = torch.searchsorted(buffers.cdf_head, buffers.grids[t], right=True, out=buffers.ancestors)
            return ancestors if streams == 1 else ancestors.clamp_max_(num - 1)
        # P cdf - U >= -U > -1, so m_k >= 0; round-off can give P + 1 at the top, which the
        # histogram's spare last bin absorbs (only bins 0..P-1 are summed).
        first = torch.add(buffers.negative_offsets[t], cdf, alpha=num, out=cdf).ceil_().long()
        offspring = buffers.offspring.zero_().scatter_add_(1, first, buffers.ones)
        return torch.cumsum(offspring[:, :num], 1, out=buffers.ancestors).clamp_max_(num - 1)

    def _resample(self, buffers, index, log_weights, weights, resample, every, t):
        """Systematic resampling of the flagged streams, gathered into the spare buffers."""
        ancestors = self._ancestors(weights, buffers, t)
        if not every:
            keep = torch.arange(self.num_particles).expand_as(ancestors)
            torch.where(resample.unsqueeze(-1), ancestors, keep, out=ancestors)
        real, discrete = buffers.carried_real, buffers.carried_discrete
        rows = real[0].shape[0], discrete[0].shape[0]
        if rows[0]:
            torch.gather(real[index[0]], 2, buffers.ancestors_real, out=real[1 - index[0]])
        if rows[1]:
            torch.gather(discrete[index[1]], 2, buffers.ancestors_discrete, out=discrete[1 - index[1]])
        if every:
            log_weights.fill_(-math.log(self.num_particles))
        else:
            log_weights.masked_fill_(resample.unsqueeze(-1), -math.log(self.num_particles))
        return [1 - index[0] if rows[0] else index[0], 1 - index[1] if rows[1] else index[1]]

    # -- the result ---------------------------------------------------------------------
    @staticmethod
    def _trace(values, dtype):
        """Per-frame ``(B,)`` tensors, or Python scalars for one stream, as ``(B, T)``."""
        if isinstance(values[0], torch.Tensor):
            return torch.stack(values, 1)
        return torch.tensor(values, dtype=dtype).unsqueeze(0)

    @staticmethod
    def _check_collapse(log_normaliser) -> None:
        """``InferenceError`` naming the first frame at which a stream's every weight is zero (as in ``SMCEngine``).

        A collapsed stream's weights turn NaN and it stops resampling, so the run can finish and be judged
        at the end (or earlier, before the counting resampler sees the NaN).
        """
        collapsed = ~torch.isfinite(log_normaliser)
        if bool(collapsed.any()):
            frame = int(collapsed.any(0).nonzero()[0])
            stream = int(collapsed[:, frame].nonzero()[0])
            raise InferenceError(
                f"frame {frame}: no particle can explain the evidence of stream {stream} (every weight is "
                f"zero); check the observation at frame {frame}, widen the observation noise, or compile "
                f"with backend='generic' and on_collapse='continue' to get -inf log-evidence instead")

    def _result(self, record, present, streams, squeeze, frames) -> FilterResult:
        program = self.program
        log_normaliser = torch.cat(record["log_normaliser"], 1)
        self._check_collapse(log_normaliser)
        increments = log_normaliser.clone()
        for part, frame in ((program.first, slice(0, 1)), (program.step, slice(1, None))):
            for name, _, constant in part.observations:
                increments[:, frame] += constant * self._counts[name][:, frame]   # fraction of D observed
        absent0 = {n for n in list(program.discrete_cards) + list(program.real_dims) if n not in program.slice0_nodes}
        marginals, active = {}, {}
        for name in program.discrete_cards:
            if name in program.constants:
                marginals[name] = torch.ones(streams, frames, 1, dtype=torch.float64)
                active[name] = torch.ones(streams, frames, dtype=torch.long)
            else:
                total = record[name].transpose(0, 1)
                counts = torch.floor(total / 2)
                marginals[name] = (total - 2 * counts).clamp_(0.0, 1.0)
                active[name] = (counts > 0).sum(-1)
            if name in absent0:
                marginals[name][:, 0] = math.nan
                active[name][:, 0] = 0
        means, covs = {}, {}
        if program.real_dims:
            moments = record["moments"].transpose(0, 1).double()   # (B, T, E + 1, E + 1)
            for name, (a, b) in program.real_slots.items():
                mean = moments[:, :, a:b, -1]
                covs[name] = moments[:, :, a:b, a:b] - mean.unsqueeze(-1) * mean.unsqueeze(-2)
                means[name] = mean.clone()
                if name in absent0:
                    means[name][:, 0], covs[name][:, 0] = math.nan, math.nan
        return FilterResult(marginals=marginals, means=means, covs=covs, active=active,
                            log_evidence_increments=increments,
                            ess_trace=1.0 / self._trace(record["square_sum"], torch.float64),
                            resampled_trace=self._trace(record["resampled"], torch.bool), squeeze=squeeze,
                            method="smc",
                            log_evidence_total=increments.sum(-1))
