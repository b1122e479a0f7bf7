"""The planned-kernel engine: a particle filter run as kernels planned once at compile time, on fixed buffers.

The per-node engine (``smc.py`` driving ``programs.SlicePrograms``) resolves parents,
builds zero increments, normalises twice and re-derives the weights for every
summary on every frame; at one stream and 500 particles a frame is bound by the
~170 torch calls that makes, not by arithmetic. Here ``fused_plan.py`` turns the
declaration into plain kernels once (log-tables, ``gain * targets``, noise scales and,
for a linear-Gaussian block, its matrices precomputed) and ``FusedEngine`` runs them:

* values live component-major: real latents in one ``(E + 1, B, P)`` buffer (the last
  row is ones, so one batched ``matmul`` gives every weighted mean and second moment),
  discrete latents in one ``(N, B, P)`` int64 buffer; two of each, swapped per frame,
  so a step and a resampling gather write into the spare buffer instead of allocating;
* every normal of a frame is drawn by one ``normal_`` on a ``(R, B, P)`` buffer, every
  uniform by one ``uniform_``;
* log-weights and the evidence stay float64, normalised in one pass;
* systematic resampling per stream when ``ESS < tau P`` on the weights already at hand,
  gathering only the values read as ``[t-1]``.

``run`` and ``init``/``step`` execute the same ``advance`` on the same draws, so a run
and a frame-by-frame filter (pickled and resumed or not) give the same bits.

Shapes: ``B`` streams, ``P`` particles, ``T`` frames, ``E`` real latent dims;
log-weights ``(B, P)`` float64; a run returns a ``FilterResult``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import ModelError
from . import fused_one_stream
from .collapse import raise_first_collapse, restore_collapsed
from .fused_block import (
    apply_block,
    apply_block_array,
    block_frame,
    carried_covariance,
    mixture_covariance,
    observed_block_array,
    observed_block_values,
    without_streams,
)
from .fused_buffers import Buffers, is_large
from .fused_hooks import hooked_step
from .fused_novelty import NoveltyPlan, NoveltyTrack, novelty_step, particle_spread, sequence_observed
from .fused_novelty_replay import record as record_injection
from .fused_program import FusedProgram, FusedSlice, observed_value  # noqa: F401 (importable here)
from .fused_resampling import on_arrays
from .fused_state import (
    FrameData,
    FusedState,
    StepInfo,
    accumulated,
    as_column,
    as_columns,
    distinct_parents,
    frame_data,
    summary_slabs,
)
from .resampling import get_scheme, preserving
from .results import FilterResult

# Runs of up to this many particles in all keep their buffers for the next run of as many streams. A small run
# saves making the buffers' views; a large one the first touch of its fresh pages, ~150 bytes a particle (at 1,000 x
# 500, 74 MB: ~50 ms of page faults, ~6% of a run). Larger runs would hold more memory than that between runs.
# ``FusedEngine.release_buffers`` (``smc.release_buffers()``) frees them.
REUSED_BUFFERS_MAX = 1 << 20
# Small runs without a novelty detector summarise blocks of frames at once (``fused_buffers.SummaryHistory``),
# keeping at most this many particle-frames of values.
HISTORY_MAX = 1 << 20


def held_bytes(buffers: Buffers) -> int:
    """The bytes of the distinct arrays a ``Buffers`` holds: its tensors (views counted once, by storage), the NumPy
    arrays it owns, and those of the engine objects it keeps (``SummaryHistory``, a numba engine's views); not the
    planned program's tables, which the engine keeps anyway."""
    storages = {}

    def walk(value, depth: int) -> None:
        if isinstance(value, torch.Tensor):
            storage = value.untyped_storage()
            storages[storage.data_ptr()] = storage.nbytes()
        elif isinstance(value, np.ndarray):
            while isinstance(value.base, np.ndarray):
                value = value.base
            if value.base is None:   # (a NumPy view of a tensor is counted as the tensor)
                storages[value.ctypes.data] = value.nbytes
        elif depth == 0:
            return
        elif isinstance(value, (list, tuple)):
            for item in value:
                walk(item, depth - 1)
        elif isinstance(value, dict):
            for item in value.values():
                walk(item, depth - 1)
        elif type(value).__module__.startswith("motorsim_ppl.inference") and hasattr(value, "__dict__"):
            for name, item in vars(value).items():
                if name != "program":
                    walk(item, depth - 1)

    walk(buffers, 4)
    return sum(storages.values())


class Collapsed(Exception):
    """Raised inside ``advance`` when a stream's every weight is zero and resampling would see NaN."""

    def __init__(self, log_normaliser):
        super().__init__("collapsed")
        self.log_normaliser = as_column(log_normaliser)


class FusedEngine:
    """The particle filter on planned kernels: ``run`` for sequences, ``init``/``step`` online.

    Parameters
    ----------
    program : a ``FusedProgram``.
    num_particles : ``P``.
    ess_threshold : resample a stream when ``ESS < ess_threshold * P``.
    seed : seed of the filter's ``torch.Generator`` (same seed, same bits).
    qmc : SQMC (``inference/qmc.py``): Hilbert-ordered resampling and moves from one randomised Sobol set per
        stream and frame -- the optimal proposal's block draw, or the bootstrap / Rao-Blackwellised kernels'
        uniforms (inverted flat CDFs) and normals (``Phi^-1``).
    resampling : ``"systematic"`` (``None``), ``"multinomial"``, ``"stratified"``, ``"residual"`` or a callable
        ``(log_weights, generator) -> ancestors`` (``inference/resampling.py``, as the per-node engine takes it).
    novelty : a ``NoveltyPlan`` (``inference/fused_novelty.py``): detection and rejuvenation after the
        weights are normalised, before the summaries; ``self.novelty`` is then its detector.
    on_collapse : ``"raise"`` or ``"continue"`` (``inference/collapse.py``, shared with the per-node engine).
    preserve : a discrete latent whose values with mass above ``preserve_threshold`` keep a particle through
        resampling (``resampling.preserving``, as on the per-node engine).
    """

    novelty = None
    spare_buffers = None   # (streams, Buffers) a run of up to REUSED_BUFFERS_MAX particles leaves for the next
    records_history = True   # a one-stream run summarises blocks of frames (``SummaryHistory``); compiled kernels not
    recorder = None        # a ``fused_gradient.Recorder`` while a run records its decisions for the replay

    def __init__(self, program: FusedProgram, num_particles: int, ess_threshold: float = 0.5, seed: int = 0,
                 qmc: bool = False, novelty: NoveltyPlan | None = None, resampling=None, on_collapse: str = "raise",
                 preserve: str | None = None, preserve_threshold: float = 1e-4, preserve_power: float = 1.0):
        self.program, self.num_particles = program, num_particles
        self.on_collapse = on_collapse
        self.preserve, self.preserve_threshold, self.preserve_power = preserve, preserve_threshold, preserve_power
        # Systematic on the weights at hand (``Buffers.ancestors_of``), or a scheme of ``inference/resampling.py``.
        self.resampling = resampling or "systematic"
        self.resample_fn = None if self.resampling == "systematic" else get_scheme(self.resampling)
        self.ess_threshold, self.seed, self.qmc = ess_threshold, seed, qmc
        # SQMC for the bootstrap and Rao-Blackwellised filters: the kernels' own uniforms and normals come from the
        # quasi-random points (the optimal proposal's SQMC moves its block draw instead: ``sqmc_resample``).
        self.sqmc_moves = bool(qmc) and program.method != "optimal"
        self.novelty_plan = novelty
        self.novelty = None if novelty is None else novelty.detector
        # 1 / sum w^2 < tau P  <=>  sum w^2 > 1 / (tau P); tau = 0 never resamples.
        self.limit = 1.0 / (ess_threshold * num_particles) if ess_threshold > 0 else math.inf

    # -- online -------------------------------------------------------------------------
    def init(self, streams: int | None = None, seed: int | None = None) -> FusedState:
        """The state before frame 0; ``streams`` is inferred from the first frame when ``None``."""
        generator = torch.Generator(device=self.program.device)
        generator.manual_seed(self.seed if seed is None else seed)
        return FusedState(t=0, streams=streams or 0, num_particles=self.num_particles, squeeze=streams is None,
                          log_evidence=torch.zeros(streams or 0, dtype=torch.float64, device=self.program.device),
                          generator_state=generator.get_state())

    def step(self, state: FusedState, frame: dict) -> FusedState:
        """Filter one frame ``{name: value}``; returns a new state (the input state is not modified)."""
        if self.program.gradient:
            raise ModelError("init/step of a filter whose parameters require gradients: the planned kernels "
                             "differentiate whole runs (run(), as msp.fit(engine='smc') calls it); detach the "
                             "parameters to filter online, or use msp.compile_reference(net, ...)")
        checked, batch, unbatched = self.program.frame_fn(frame, state.streams or None)
        streams = state.streams or batch
        squeeze = state.squeeze and unbatched if not state.streams else state.squeeze
        device = self.program.device
        values = {n: v.expand(streams, *v.shape[1:]).unsqueeze(1).to(device) for n, (v, _) in checked.items()}
        present = {n: p.expand(streams, *p.shape[1:]).unsqueeze(1).to(device) for n, (_, p) in checked.items()}
        data = frame_data(self.program, values, present, start=state.t)[0]
        if self.program.proposal is not None:   # what the per-node engine hands a proposal: the checked frame
            data.proposal_frame = {n: (v.expand(streams, *v.shape[1:]).to(device), p.expand(streams, *p.shape[1:])
                                       .to(device)) for n, (v, p) in checked.items()}
        buffers = Buffers(self.program, streams, self.num_particles)
        if state.real is not None:
            buffers.load(state)
            log_weights = state.log_weights.clone()
        else:
            log_weights = self.initial_log_weights(streams)
        generator = torch.Generator(device=self.program.device)
        generator.set_state(state.generator_state)
        slabs = self.make_slabs(1, streams, start=state.t)
        track = None
        if self.novelty_plan is not None:
            track = NoveltyTrack(memory=state.info.novelty_memory if state.info is not None else None)
        try:
            log_normaliser, square_sum, resample, ancestors = self.advance(buffers, state.t, data, log_weights,
                                                                            generator, slabs, 0, track)
        except Collapsed as collapse:
            self.check_collapse(collapse.log_normaliser, first_frame=state.t)
        log_normaliser = as_column(log_normaliser, device)
        increment = log_normaliser[:, 0] + data.constant
        self.check_collapse(log_normaliser, first_frame=state.t)
        if ancestors is None:
            ancestors = torch.arange(self.num_particles, device=log_weights.device).expand(streams, -1)
        observed = data.observed
        info = StepInfo(ess=1.0 / torch.as_tensor(square_sum, dtype=torch.float64).reshape(-1).expand(streams),
                        resampled=torch.as_tensor(resample).reshape(-1).expand(streams),
                        ancestors=ancestors.clone(), log_increment=increment, observed=observed)
        if track is not None:
            hosts = track.hosts if track.hosts is not None else torch.arange(
                self.num_particles, device=device).expand(streams, -1)
            info.novelty_score, info.novelty_fired = (trace[:, 0] for trace in track.traces())
            info.novelty_memory = track.memory
            info.injections, info.novelty_ancestors = track.records, hosts
        return buffers.store(state, t=state.t + 1, streams=streams, squeeze=squeeze, log_weights=log_weights,
                             log_evidence=(state.log_evidence if state.real is not None else
                                           torch.zeros(streams, dtype=torch.float64, device=device)) + increment,
                             generator_state=generator.get_state(), summary=slabs, info=info)

    @staticmethod
    def distinct_of(buffers, ancestors, sorted_ancestors: bool) -> torch.Tensor:
        """How many different parents each stream's ancestors ``(B, P)`` name this frame: ``(B,)``."""
        return buffers.distinct_sorted(ancestors) if sorted_ancestors else distinct_parents(ancestors)

    def make_slabs(self, frames: int, streams: int, start: int = 0):
        """Where a run (``frames``) or a step (1) writes its summaries (``fused_state.summary_slabs``)."""
        return summary_slabs(self.program, frames, streams, start=start)

    def initial_log_weights(self, streams: int) -> torch.Tensor:
        return self.program.initial_log_weights.expand(streams, self.num_particles).clone()

    # -- whole sequences ------------------------------------------------------------------
    def run(self, observations: dict, progress: bool = False) -> FilterResult:
        """Filter whole sequences ``{name: (T, ...) or (B, T, ...)}``; returns a ``FilterResult``."""
        if self.program.gradient and self.recorder is None:   # Params being fitted: run, then replay with gradients
            from .fused_gradient import run_with_gradient

            return run_with_gradient(self, observations, progress)
        program, num = self.program, self.num_particles
        values, present, streams, squeeze, frames = program.sequence_fn(observations)
        values = {n: v.to(program.device) for n, v in values.items()}
        present = {n: p.to(program.device) for n, p in present.items()}
        data = frame_data(program, values, present)
        if program.proposal is not None:   # what the per-node engine hands a proposal: the checked frame
            for t, frame in enumerate(data):
                frame.proposal_frame = {n: (v[:, t], present[n][:, t]) for n, v in values.items()}
        buffers = self.take_buffers(streams)
        generator = torch.Generator(device=program.device).manual_seed(self.seed)
        log_weights = self.initial_log_weights(streams)
        slabs = self.make_slabs(frames, streams)
        record = {"log_normaliser": [], "square_sum": [], "resampled": [], "ancestors": [],
                  "distinct": torch.full((streams, frames), num, dtype=torch.long, device=program.device)}
        track = None
        if self.novelty_plan is not None:
            hooked = self.novelty_plan.hooks   # (the hooks read each frame's values: ``fused_hooks.frame_of``)
            track = NoveltyTrack(frames=None if hooked else sequence_observed(self.novelty_plan, values, present))
        # Large runs count each resampled frame's distinct parents as they go (systematic ancestors are
        # sorted: one comparison pass) instead of keeping a (T, B, P) lineage for one scatter at the end.
        lineage = None if buffers.large else torch.empty(frames, streams, num, dtype=torch.long,
                                                         device=program.device)
        record["lineage"] = lineage
        # One stream on the CPU copies the systematic ancestors with NumPy (views of the same buffers).
        lineage_numpy = lineage.numpy() if lineage is not None and buffers.ancestors_numpy is not None else None
        record["sorted"] = lineage_numpy is not None   # every kept row non-decreasing (counted by NumPy at the end)
        # One CPU stream's systematic ancestors go into the lineage (a copy) and are counted for every frame at
        # once in ``result`` (a copy costs a third of a count per frame).
        buffers.defer_distinct = lineage_numpy is not None
        # One stream summarises blocks of frames (the same matrices to ``bmm``, laid out as a step lays them out;
        # several streams would lay them out otherwise). A detector reads each frame's moments as they come.
        buffers.history = buffers.summary_history(frames, HISTORY_MAX) if streams == 1 and track is None \
            and not buffers.large and self.records_history else None
        buffers.points_ahead = frames if self.draws_points_only(buffers, track) else 1
        # One CPU stream takes its frames' decisions once (an engine with frames of its own, ``inference/jit``, keeps
        # its ``advance``).
        if type(self).advance is FusedEngine.advance and fused_one_stream.applies(self, buffers, track, progress):
            fused_one_stream.OneStreamFrames(self, buffers, log_weights, generator).run(data, slabs, record)
        else:
            self.frames(buffers, data, log_weights, generator, slabs, record, track, progress)
        buffers.defer_distinct = False
        if buffers.history is not None:
            buffers.history.flush(slabs)
            buffers.history = None
        if streams * num <= REUSED_BUFFERS_MAX:
            self.spare_buffers = (streams, buffers)
        result = self.result(record, data, slabs, streams, squeeze)
        if track is not None:
            result.injections = track.records
            for key, trace in zip(("novelty_score", "novelty_fired"), track.traces()):
                if track.given is None or key in track.given:   # (a duck-typed novelty=: the traces it gave)
                    result.extras[key] = trace
        return result

    def frames(self, buffers, data, log_weights, generator, slabs, record, track, progress: bool) -> None:
        """A run's frames by ``advance``, appended to ``record`` (``run``'s set-up: its lineage, its counts)."""
        program, streams = self.program, log_weights.shape[0]
        lineage = record["lineage"]
        lineage_numpy = lineage.numpy() if lineage is not None and buffers.ancestors_numpy is not None else None
        distinct_numpy = record["distinct"].numpy()[0] if lineage_numpy is not None else None
        steps = range(len(data))
        if progress:
            from tqdm.auto import tqdm

            steps = tqdm(steps, desc="smc", unit="frame")
        for t in steps:
            try:
                log_normaliser, square_sum, resample, ancestors = self.advance(buffers, t, data[t], log_weights,
                                                                               generator, slabs, t, track)
            except Collapsed as collapse:
                self.check_collapse(as_columns(record["log_normaliser"] + [collapse.log_normaliser], streams,
                                               program.device))
            if self.recorder is not None:
                self.recorder.frame(resample, ancestors, streams, program.device)
                if self.on_collapse == "continue":   # a collapsed frame, which the replay takes as the run did
                    self.recorder.collapsed.append(~torch.isfinite(as_column(log_normaliser, program.device)[:, 0]))
                if program.method == "optimal":   # the block's draw, which the replay writes again pathwise
                    self.recorder.moved.append(buffers.real[buffers.index[0], :-1].clone())
                if self.preserve is not None:   # preserving's weights, which the replay differentiates
                    self.recorder.log_weights.append(log_weights.clone())
            record["log_normaliser"].append(log_normaliser)
            record["square_sum"].append(square_sum)
            record["resampled"].append(resample)
            sorted_ancestors = buffers.sorted_ancestors
            if track is not None and track.hosts is not None:   # the parents are the injection's hosts
                ancestors = track.hosts if ancestors is None else torch.gather(track.hosts, 1, ancestors)
                sorted_ancestors = False
            if ancestors is not None and lineage is None:
                record["distinct"][:, t] = self.distinct_of(buffers, ancestors, sorted_ancestors)
            elif ancestors is not None and buffers.distinct is not None and ancestors is buffers.ancestors:
                distinct_numpy[t] = buffers.distinct   # one CPU stream: counted as the ancestors were drawn
            elif ancestors is not None:   # kept for the diagnostics' count of distinct parents
                if lineage_numpy is not None and ancestors is buffers.ancestors:
                    np.copyto(lineage_numpy[t, 0], buffers.ancestors_numpy)
                else:
                    lineage[t].copy_(ancestors)
                record["sorted"] = record["sorted"] and sorted_ancestors and ancestors is buffers.ancestors
                record["ancestors"].append(t)

    def draws_points_only(self, buffers: Buffers, track) -> bool:
        """Whether a run's frames draw nothing from the generator but the optimal proposal's SQMC points, all of
        one dimension (no kernel noise, user proposal or detector): one CPU stream may then draw many frames'
        points at once (``qmc.StreamPoints``), the numbers its frames would draw one by one, in the same order."""
        program = self.program
        first, step = program.first.block, program.step.block
        return (bool(self.qmc) and program.method == "optimal" and program.proposal is None and track is None
                and first is not None and step is not None and len(first.carried_rows) == len(step.carried_rows)
                and all(buffers.noise[key] is None and buffers.uniform[key] is None for key in ("first", "step")))

    def take_buffers(self, streams: int) -> Buffers:
        """The last run's buffers when it had ``streams`` streams (reset), else new ones.

        Small runs are dispatch-bound, and making the buffers' views costs as much as a few frames; large
        ones would fault in their fresh pages again. A run takes the spare set (so two runs at once never
        share one), and hands it back at the end when it had at most ``REUSED_BUFFERS_MAX`` particles.
        """
        spare, self.spare_buffers = self.spare_buffers, None
        # (A test may move ``fused_buffers.LARGE`` between runs: kept buffers must still be on the right side.)
        if spare is not None and spare[0] == streams and spare[1].large == is_large(streams * self.num_particles):
            return spare[1].reset()
        return Buffers(self.program, streams, self.num_particles)

    def release_buffers(self) -> int:
        """Free the buffers the last run kept for the next one (``take_buffers``); returns the bytes they held.

        A run of up to ``REUSED_BUFFERS_MAX`` particles in all keeps its buffers: ~150 bytes a particle, 74-150 MB
        at 1,000 streams x 500 particles, held by the engine until the next run of as many streams takes them
        (sparing that run the first touch of fresh pages, ~6% of its time). Call this when the engine will sit
        idle, or before runs of another size; the next run makes new buffers and gives the same bits as it would
        have on the kept ones. 0 when nothing is kept (no run yet, a run since, or a larger run)."""
        spare, self.spare_buffers = self.spare_buffers, None
        return 0 if spare is None else held_bytes(spare[1])

    def __getstate__(self):
        return {**self.__dict__, "spare_buffers": None}

    # -- one frame ------------------------------------------------------------------------
    def advance(self, buffers: Buffers, t: int, data: FrameData, log_weights, generator, slabs, row: int,
                track: NoveltyTrack | None = None):
        """Propagate, reweight, detect novelty (``track``), summarise into ``slabs[row]`` and resample, in place
        on ``buffers``.

        Returns ``(log_normaliser (B, 1), sum of squared weights, resample flag(s), ancestors or None)``:
        Python scalars for one stream (host syncs instead of tensor ops), ``(B,)`` tensors otherwise (the
        normaliser ``(B, 1)``; also where a block adds its constant).
        """
        program, streams = self.program, log_weights.shape[0]
        part = program.first if t == 0 else program.step
        previous = buffers.current() if t else {}
        previous_real = buffers.real[buffers.index[0], :-1] if t and part.block is not None else None
        if t:
            buffers.swap(part.swap_real, part.swap_discrete)
        current = buffers.current()
        key = "first" if t == 0 else "step"
        noise = buffers.draw_points(key, generator) if self.sqmc_moves else buffers.draw(key, generator)
        buffers.begin_frame()
        for name in part.inputs:   # (D, B, 1) or (B, 1): one value per stream, the same for every particle
            current[name].copy_(data.values[name])
        for name in part.fed_back:   # read by the node's kernel (``compiler/fused_observed.py``); NaN / -1: missing
            current[name, "observed"] = observed_value(data, name)
        proposal = program.proposal
        if proposal is None:
            for kernel in part.kernels:
                kernel(current, previous, noise)
        else:   # a user proposal writes the nodes it proposes in their kernels' stead (``fused_proposal.py``)
            proposed = proposal.propose(t, previous, data.proposal_frame, generator, tuple(log_weights.shape))
            proposal.run_kernels(part, proposed, current, previous, noise)
        if self.recorder is not None:   # the draws the replay reads again (``fused_gradient.py``)
            self.recorder.draws(part, noise, current, program, None if proposal is None else proposed)
        # The weights before the frame's evidence (the block's residuals included) for a stream that collapses,
        # and for a detector's own score: a snapshot after ``block_step`` would restore weights the collapsing
        # observation has already zeroed, and the stream's marginals would read zero from then on.
        scored = track is not None and not self.novelty_plan.fast
        keep = self.on_collapse == "continue"
        before = log_weights.clone() if scored or keep else None
        collapsed = None
        block_constant = None
        if part.block is not None and program.block_inputs:
            previous_real = self.with_inputs(buffers, previous_real, data)
        carried_before = buffers.cov   # (a collapsed stream's block runs again from it, as if the frame were missing)
        if part.block is not None:
            block_constant = self.block_step(buffers, part.block, data, current, previous, previous_real, log_weights,
                                             slabs, row)
        part.reweight(current, previous, log_weights, data)
        if proposal is not None:
            proposal.weigh(t, proposed, current, previous, log_weights)
        sqmc = self.qmc and part.block is not None and program.method == "optimal"
        out = buffers.weights_out()   # a one-stream run's history row (its summaries read them there)
        log_normaliser, weights = buffers.normalise(log_weights, evidence=data.observed_any, out=out)
        if keep:
            collapsed, log_normaliser = restore_collapsed(log_weights, before, log_normaliser)
            if collapsed is not None and part.block is not None:
                # The frame counts as missing for a collapsed stream: its block state too (the latent means, the
                # carried covariance, the posterior the optimal proposal draws from), else the outlier stays in
                # them and the stream's evidence stays -inf from here on. The block runs again without the
                # stream's observation; its densities go to a scratch row (the weights are those from before).
                buffers.cov = carried_before
                self.block_step(buffers, part.block, data, current, previous, previous_real,
                                torch.zeros_like(log_weights), slabs, row, missing=collapsed)
            if collapsed is not None:
                weights = torch.exp(log_weights, out=out) if out is not None else torch.exp(log_weights)
        buffers.summarise(slabs, row, current, weights)
        if part.block is not None and part.block.varies:
            mixture_covariance(buffers.posterior, buffers.block_configs, weights, slabs.shared_cov[row])
        square_sum = buffers.square_sum(weights)
        if track is not None:
            track.missing = collapsed   # a collapsed frame counts as missing for the detector too: no verdict
            increment = None
            if scored:
                increment = as_column(log_normaliser, program.device)[:, 0] + data.constant
                if block_constant is not None:
                    increment = increment + as_column(block_constant, program.device)[:, 0]
            weights, square_sum = self.detect(buffers, t, data, log_weights, before, weights, square_sum, increment,
                                              generator, slabs, row, current, track)
        # A frame without evidence leaves the weights as they were: resampling would only add noise. (A collapsed
        # frame counts as missing for its stream: no resampling either.)
        if streams == 1:
            square_sum = float(square_sum)
            resample = resampled = square_sum > self.limit and data.observed_any and collapsed is None
        else:
            resample = (square_sum > self.limit) & data.observed
            if collapsed is not None:
                resample = resample & ~collapsed
            resampled = int(resample.sum())
        ancestors = None
        if sqmc or self.sqmc_moves:
            finite = math.isfinite(square_sum) if streams == 1 else bool(torch.isfinite(log_normaliser).all())
            if not finite and not keep:
                raise Collapsed(log_normaliser)
            if sqmc:
                ancestors = buffers.sqmc_resample(log_weights, weights, resample, part.block, generator)
            else:
                ancestors = buffers.sqmc_move_resample(log_weights, weights, resample, part.block, generator)
            block_constant = block_constant if block_constant is not None else 0.0
            return log_normaliser + block_constant, square_sum, resample, ancestors
        if resampled:
            # A collapsed stream's weights are NaN: no resampler can take them, so judge now. (One stream
            # cannot get here collapsed: a NaN sum of squares never exceeds the limit.)
            if streams > 1 and not keep and not bool(torch.isfinite(log_normaliser).all()):
                raise Collapsed(log_normaliser)
            ancestors = buffers.resample(log_weights, weights, resample, resampled == streams, generator,
                                         self.scheme_for(current))
        if part.block is not None and program.method == "optimal":
            buffers.draw_block(part.block, generator)   # after resampling: offspring draw distinct values
        if block_constant is not None:
            log_normaliser = log_normaliser + block_constant
        return log_normaliser, square_sum, resample, ancestors

    def scheme_for(self, current: dict):
        """This frame's resampling scheme: the compiled one, or ``resampling.preserving`` on the preserved node's
        values ``(B, P)`` (returning its own log-weights with the ancestors)."""
        if self.preserve is None:
            return self.resample_fn
        labels, card = current[self.preserve], self.program.discrete_cards[self.preserve]
        return lambda log_weights, generator: preserving(log_weights, labels, card, self.preserve_threshold,
                                                         generator, self.preserve_power)

    def detect(self, buffers, t, data, log_weights, before, weights, square_sum, increment, generator, slabs, row,
               current, track):
        """Novelty detection on the frame's summarised particles (``inference/fused_novelty.py``); after an
        injection the summaries and the sum of squared weights are taken again. ``(weights, square_sum)``."""
        moments = slabs.moments[row] if slabs.moments is not None else None
        # One stream's sum of squares as a float: the host sync the engine makes anyway, made once.
        squares = float(square_sum) if log_weights.shape[0] == 1 else square_sum
        step = hooked_step if self.novelty_plan.hooks else novelty_step   # a detector's own apply / belief
        hooks = None if self.recorder is None else self.recorder.hooks   # (its calls, for the replay)
        handed = None if hooks is None else hooks.before(generator, buffers, log_weights, before, increment)
        fired = step(self.novelty_plan, buffers, t, data, log_weights, before, weights, increment, generator, track,
                     moments, squares)
        if hooks is not None:
            hooks.record(t, handed, data, buffers, log_weights, track)
        if not fired:
            return weights, square_sum
        if self.recorder is not None and hooks is None:   # a differentiated run: what the replay writes again
            self.recorder.injected[t] = record_injection(self.novelty_plan, self.program, track, log_weights, current)
        weights = torch.exp(log_weights)
        for slab in slabs.marginal.values():   # the scatter accumulates: start the frame's row afresh
            slab[row].zero_()
        buffers.summarise(slabs, row, current, weights)
        if self.novelty_plan.per_particle:   # the injected particles' covariances changed (``place_gaussians``)
            particle_spread(buffers, weights, slabs.shared_cov[row])
        elif self.novelty_plan.blocks is not None:   # (the optimal proposal's varying block: ``draw_injected``)
            mixture_covariance(buffers.posterior, buffers.block_configs, weights, slabs.shared_cov[row])
        return weights, buffers.square_sum(weights)

    def with_inputs(self, buffers, previous_real, data) -> torch.Tensor:
        """The block's ``[t-1]`` values ``(E, B, P)`` float64 with this frame's real inputs in their rows: the block
        plans an input ``u_t`` as a column of ``A`` (a copy; zeros but the inputs at frame 0)."""
        streams, num = buffers.real.shape[2:]
        out = previous_real.double().clone() if previous_real is not None else torch.zeros(
            self.program.real_size, streams, num, dtype=torch.float64, device=buffers.real.device)
        for name, start, stop in self.program.block_inputs:
            out[start:stop] = data.values[name]   # (D, B, 1): the same value for every particle of a stream
        return out

    def block_step(self, buffers, block, data, current, previous, previous_real, log_weights, slabs, row,
                   missing: torch.Tensor | None = None):
        """The linear-Gaussian block of this slice (``inference/fused_block.py``): latent means into the
        buffer, ``log p(z | particle)`` into the weights; returns the per-stream constant ``(B, 1)``. ``missing``
        ``(B,)`` bool: streams whose observations the block takes as missing (a collapsed frame's)."""
        # (the NumPy block: one CPU stream, one set of matrices for its particles)
        program, arrays = self.program, on_arrays(buffers) and not block.varies and not block.per_particle
        if self.recorder is not None and missing is None:   # each particle's configuration, for the replay
            self.recorder.configs.append(None if block.config is None else block.config(current, previous).clone())
        present, z = observed_block_array(block, data) if arrays else observed_block_values(block, data)
        if missing is not None:
            present, z = without_streams(present, z, missing)
        carried = buffers.cov if program.method == "rao_blackwell" and previous_real is not None else None
        frame = block_frame(block, carried, present, program.device, current, previous)
        if arrays:   # one stream on the CPU: NumPy on views of the buffers; the constant a float
            buffers.posterior = frame
            if program.method == "rao_blackwell":
                buffers.cov = frame.posterior
            apply_block_array(block, frame.arrays, z, buffers.real_numpy[buffers.index[0], :-1],
                              None if previous_real is None else previous_real.numpy()[:, 0],
                              None if block.config is None else block.config(current, previous).numpy()[0],
                              log_weights.numpy()[0])
            np.copyto(slabs.shared_cov.numpy()[row], frame.posterior)
            buffers.block_configs = None
            return frame.arrays.constant
        if previous_real is not None and previous_real.dtype != torch.float64:
            previous_real = previous_real.double()
        current_real = buffers.real[buffers.index[0], :-1]
        # (A varying block adds its per-configuration constant to the weights and returns the configurations.)
        buffers.block_configs = apply_block(block, frame, z, current_real, previous_real, current, previous,
                                            program.dtype, log_weights)
        buffers.posterior = frame
        if program.method == "rao_blackwell":
            buffers.cov = carried_covariance(block, frame, buffers.block_configs, current_real.shape[1:])
        if block.varies:   # the spread is the weights' mixture of the configurations': written once they are known
            return None
        slabs.shared_cov[row].copy_(frame.posterior_tensor)
        return frame.constant

    # -- the result ---------------------------------------------------------------------
    def check_collapse(self, log_normaliser, first_frame: int = 0) -> None:
        """``InferenceError`` naming the first frame at which a stream's every weight is zero (``collapse.py``);
        nothing with ``on_collapse="continue"``, where such a stream's evidence is ``-inf``."""
        if self.on_collapse == "raise":
            raise_first_collapse(log_normaliser, first_frame)

    @staticmethod
    def _trace(values, dtype):
        """Per-frame ``(B,)`` tensors, or Python scalars for one stream, as ``(B, T)``."""
        if isinstance(values[0], torch.Tensor):
            return torch.stack(values, 1)
        # (by NumPy: a third of ``torch.tensor``'s time on a list of Python scalars; the same values)
        return torch.from_numpy(np.array(values, dtype=np.float64 if dtype == torch.float64 else bool)).unsqueeze(0)

    def _reciprocal_trace(self, values) -> torch.Tensor:
        """``1 / sum w^2`` per frame ``(B, T)`` float64 (the ESS); one stream's floats by NumPy (a correctly rounded
        division either way: the same bits as torch's reciprocal)."""
        if isinstance(values[0], torch.Tensor):
            return 1.0 / self._trace(values, torch.float64)
        return torch.from_numpy(1.0 / np.array(values, dtype=np.float64)).unsqueeze(0)

    def result(self, record, data, slabs, streams, squeeze) -> FilterResult:
        normalisers = record["log_normaliser"]
        if streams == 1 and data.constants.device.type == "cpu" and all(type(v) is float for v in normalisers):
            # One CPU stream's Python floats, in NumPy and Python: the same IEEE additions as the tensor path
            # below (and ``accumulated``), a few microseconds where its tensor calls on (1, T) cost ~50.
            if self.on_collapse == "raise" and not all(map(math.isfinite, normalisers)):
                self.check_collapse(as_columns(normalisers, streams, self.program.device))   # names the frame
            row = np.array(normalisers, dtype=np.float64) + data.constants.numpy()[0]
            total = 0.0
            for value in row.tolist():
                total += value
            increments, total = torch.from_numpy(row).unsqueeze(0), torch.tensor([total], dtype=torch.float64)
        else:
            log_normaliser = as_columns(normalisers, streams, self.program.device)
            self.check_collapse(log_normaliser)
            increments = log_normaliser + data.constants
            total = accumulated(increments)
        marginals, active, means, covs = slabs.read(self.program)
        distinct = record["distinct"]
        if record["ancestors"]:
            frames = record["ancestors"]
            if record["sorted"]:   # one CPU stream, non-decreasing ancestors: a parent per change along the row
                lineage = record["lineage"].numpy()[:, 0]
                changes = np.add.reduce(lineage[:, 1:] != lineage[:, :-1], axis=1)   # (count_nonzero's ufunc)
                distinct.numpy()[0, frames] = changes[frames] + 1
            else:
                distinct[:, frames] = distinct_parents(record["lineage"][frames].transpose(0, 1))
        extras = {"num_particles": self.num_particles, "distinct_ancestors": distinct,
                  "observed": data.observed}
        return FilterResult(extras=extras, marginals=marginals, means=means, covs=covs, active=active,
                            log_evidence_increments=increments,
                            ess_trace=self._reciprocal_trace(record["square_sum"]),
                            resampled_trace=self._trace(record["resampled"], torch.bool), squeeze=squeeze,
                            method="smc", log_evidence_total=total)


FusedBootstrap = FusedEngine   # the former name (bootstrap was all it ran)
