"""Buffers, frames, summaries and the typed online state of the planned-kernel engine (``inference/fused.py``).

Shapes: values component-major, real ``(E + 1, B, P)`` (last row ones), discrete
``(N, B, P)`` int64; an observed real value per frame ``(D, B, 1)``, a discrete one
``(B, 1)``; log-weights ``(B, P)`` float64.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from . import qmc
from .readout import SummaryReadout
from .resampling import COUNTING_MIN_SIZE

LARGE = 1 << 16         # values per (B, P) array from which the engine works in its workspaces
DRAW_CHUNK = 1 << 16    # normals per call when drawing a large noise buffer (256 KiB of float32: in L2)


def is_large(values: int) -> bool:
    """Whether a ``(B, P)`` array of ``values`` goes through the workspaces (read at call time: tests move it)."""
    return values >= LARGE


class Workspace:
    """A kernel's ``(R, B, P)`` and ``(B, P)`` buffers, kept from frame to frame for the last shape asked for."""

    def __init__(self):
        self.key, self.buffers = None, None

    def get(self, shape, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
        if self.key != (tuple(shape), dtype, device):
            self.key = (tuple(shape), dtype, device)
            self.buffers = (torch.empty(shape, dtype=dtype, device=device),
                            torch.empty(shape[1:], dtype=dtype, device=device))
        return self.buffers


@dataclass
class StepInfo:
    """What one step did, per stream: ``ess`` ``(B,)``, ``resampled`` ``(B,)`` bool, ``ancestors`` ``(B, P)``
    (each particle's parent; the identity where a stream did not resample), ``log_increment`` ``(B,)``
    float64 (this frame's evidence), ``observed`` ``(B,)`` bool (the frame carried evidence)."""

    ess: torch.Tensor
    resampled: torch.Tensor
    ancestors: torch.Tensor
    log_increment: torch.Tensor
    observed: torch.Tensor
    # With a novelty detector (``inference/fused_novelty.py``; ``None`` without one): the score and fired flag
    # ``(B,)``, the detector's carried memory, the injection records, and each particle's host ``(B, P)``.
    novelty_score: torch.Tensor | None = None
    novelty_fired: torch.Tensor | None = None
    novelty_memory: dict | None = None
    injections: list | None = None
    novelty_ancestors: torch.Tensor | None = None

    # The dict spelling of the per-node engine's ``state.info`` (``info["ess"]``, ``"ancestors" in info``).
    def get(self, key, default=None):
        value = getattr(self, key, None)
        return default if value is None else value

    def __getitem__(self, key):
        return getattr(self, key)

    def __contains__(self, key) -> bool:
        return getattr(self, key, None) is not None


@dataclass
class FrameData:
    """One frame's observations in the engine's layout.

    ``values[name]``: real ``(D, B, 1)``, discrete ``(B, 1)``; ``seen[name]``: how many streams
    observed it; ``absent[name]``: ``(B, 1)`` bool; ``masks[name]``: ``(D, B, 1)`` coordinate mask
    where some stream observed some coordinates but not all; ``constant``: ``(B,)`` float64, the
    observation densities' particle-free constants (they enter the evidence only).
    """

    values: dict
    seen: dict
    absent: dict
    masks: dict
    constant: torch.Tensor
    present: dict = field(default_factory=dict)   # real node -> (B, D) bool NumPy: coordinates observed
    observed: torch.Tensor | None = None           # (B,) bool: the frame carried evidence for the stream
    observed_any: bool = True                      # some stream saw evidence (one stream: whether it did)


class Frames(list):
    """``FrameData`` per frame, with the whole run's ``constants`` ``(B, T)`` float64 and ``observed`` ``(B, T)``
    bool (what the result reports, without restacking the frames')."""

    constants: torch.Tensor
    observed: torch.Tensor


def frame_data(program, values: dict, present: dict, start: int = 0) -> Frames:
    """Per-frame ``FrameData`` of checked sequences ``values[name]`` ``(B, T, *E)``, ``present`` ``(B, T[, D])``
    whose first frame is frame ``start`` (slice 0 when ``start == 0``).

    A node every stream observed on every frame (the common case) skips the mask bookkeeping: its
    fraction is 1, no stream is absent and no coordinate mask is needed.
    """
    frames = next(iter(values.values())).shape[1] if values else 0
    streams = next(iter(values.values())).shape[0] if values else 0
    device = program.device
    per_frame, seen, absent, masks, fractions, coordinates = {}, {}, {}, {}, {}, {}
    any_seen = None
    for name, value in values.items():
        mask, real = present[name], program.observed_real[name]
        per_frame[name] = (value.permute(1, 2, 0).unsqueeze(-1) if real else value.t().unsqueeze(-1)) \
            .contiguous().unbind(0)
        if real:   # (T, B, D): the coordinates observed, for the block's and the novelty detector's NumPy
            coordinates[name] = mask.cpu().numpy().transpose(1, 0, 2)
        if bool(mask.all()):
            seen[name], fractions[name] = [streams] * frames, None
            any_seen = torch.ones(streams, frames, dtype=torch.bool, device=device)
            continue
        if real:
            any_present, dim = mask.any(-1), mask.shape[-1]
            fractions[name] = mask.double().sum(-1) / dim
            partial = (any_present & ~mask.all(-1)).any(0)
            for t in partial.nonzero().flatten().tolist():
                masks[name, t] = mask[:, t].t().unsqueeze(-1).to(value.dtype).contiguous()
        else:
            any_present = mask
            fractions[name] = mask.double()
        seen[name] = any_present.sum(0).tolist()
        absent[name] = (~any_present).t().unsqueeze(-1).unbind(0)
        any_seen = any_present.clone() if any_seen is None else any_seen.logical_or_(any_present)
    if any_seen is None:
        any_seen = torch.zeros(streams, frames, dtype=torch.bool, device=device)
    # The observation constants of every frame at once: slice 0's, then the step's.
    constants = torch.zeros(streams, frames, dtype=torch.float64, device=device)
    first = 1 if start == 0 else 0
    for part, span in ((program.first, slice(0, first)), (program.step, slice(first, None))):
        for name, _, constant in part.observations:
            fraction = fractions[name]
            constants[:, span] += constant if fraction is None else constant * fraction[:, span]
    by_frame = constants.t().unbind(0) if frames else ()
    observed = any_seen.t().unbind(0) if frames else ()
    # Dicts empty on every frame are shared (none is written to after this).
    none: dict = {}

    def at(table: dict, t: int) -> dict:
        return {n: v[t] for n, v in table.items()} if table else none

    frame_masks = {t: {n: m for (n, s), m in masks.items() if s == t} for t in {s for _, s in masks}}
    out = Frames(FrameData({n: v[t] for n, v in per_frame.items()}, {n: s[t] for n, s in seen.items()},
                           at(absent, t), frame_masks.get(t, none), by_frame[t], at(coordinates, t), observed[t],
                           any(s[t] for s in seen.values())) for t in range(frames))
    out.constants, out.observed = constants, any_seen
    return out


@dataclass
class Slabs:
    """Per-frame summaries written in place: ``marginal[name]`` ``(T, B, K)`` float64 holding ``2 n_k + m_k``
    (``n_k`` particles, mass ``m_k``), ``moments`` ``(T, B, E + 1, E + 1)`` (weighted second moments,
    the ones row giving the means)."""

    marginal: dict
    moments: torch.Tensor | None
    frames: int
    streams: int
    start: int = 0      # the frame of row 0 (a node absent from slice 0 reads NaN there)
    shared_cov: torch.Tensor | None = None   # (T, B, E, E) float64: a block's covariance shared by the particles
    # Each frame's rows as views made once (indexing a tensor per frame costs a dispatch each time).
    marginal_rows: dict = field(default_factory=dict)
    moment_rows: tuple = ()

    def __post_init__(self):
        self.marginal_rows = {name: slab.unbind(0) for name, slab in self.marginal.items()}
        self.moment_rows = self.moments.unbind(0) if self.moments is not None else ()

    def read(self, program):
        """``(marginals, active, means, covs)`` as ``{name: (B, T, ...)}`` (float64)."""
        absent0 = {n for n in list(program.discrete_cards) + list(program.real_dims) if n not in program.slice0_nodes}
        marginals, active, means, covs = {}, {}, {}, {}
        for name in program.discrete_cards:
            if name in program.constants:
                marginals[name] = torch.ones(self.streams, self.frames, 1, dtype=torch.float64)
                active[name] = torch.ones(self.streams, self.frames, dtype=torch.long)
            else:
                total = self.marginal[name].transpose(0, 1)
                counts = torch.floor(total / 2)
                marginals[name] = (total - 2 * counts).clamp_(0.0, 1.0)
                active[name] = (counts > 0).sum(-1)
        if program.real_dims:
            moments = self.moments.transpose(0, 1).double()   # (B, T, E + 1, E + 1)
            # Every node's mean and covariance at once (each node reads its own rows of them).
            mean_all = moments[:, :, :-1, -1].clone()
            cov_all = moments[:, :, :-1, :-1] - mean_all.unsqueeze(-1) * mean_all.unsqueeze(-2)
            if self.shared_cov is not None:   # within-particle spread: the block's Gaussian
                cov_all += self.shared_cov.transpose(0, 1)
            for name, (a, b) in program.real_slots.items():
                means[name], covs[name] = mean_all[:, :, a:b], cov_all[:, :, a:b, a:b]
        if self.start == 0:
            for name in absent0 & set(marginals):
                marginals[name][:, 0], active[name][:, 0] = math.nan, 0
            for name in absent0 & set(means):
                means[name][:, 0], covs[name][:, 0] = math.nan, math.nan
        return marginals, active, means, covs


def summary_slabs(program, frames: int, streams: int, start: int = 0) -> Slabs:
    marginal = {name: torch.zeros(frames, streams, card, dtype=torch.float64, device=program.device)
                for name, card in program.discrete_cards.items() if name not in program.constants}
    size = program.real_size + 1
    moments = torch.empty(frames, streams, size, size, dtype=program.dtype, device=program.device) \
        if program.real_dims else None
    shared = None
    if program.method != "bootstrap":
        shared = torch.zeros(frames, streams, size - 1, size - 1, dtype=torch.float64, device=program.device)
    return Slabs(marginal, moments, frames, streams, start, shared)


@dataclass(repr=False)
class FusedState(SummaryReadout):
    """The planned-kernel engine's online state; it pickles and resumes bit-identically.

    ``real`` ``(E + 1, B, P)`` and ``discrete`` ``(N, B, P)``: the particles after this frame's
    resampling (only the rows read as ``[t-1]`` are resampled: the others hold this frame's
    values before it); ``log_weights`` ``(B, P)``; ``summary``: this frame's ``Slabs``;
    ``info``: this frame's ``StepInfo``; the generator travels as bytes.
    """

    t: int
    streams: int
    num_particles: int
    squeeze: bool
    log_evidence: torch.Tensor
    generator_state: torch.Tensor
    real: torch.Tensor | None = None
    discrete: torch.Tensor | None = None
    log_weights: torch.Tensor | None = None
    summary: dict = field(default_factory=dict)   # {"marginal" | "mean" | "cov" | "active": {name: (B, ...)}}
    info: StepInfo | None = None
    particles: ParticleView | None = None         # the particles by node, as ``smc.Particles.values``
    block_cov: torch.Tensor | None = None   # (B, E, E) float64: the Rao-Blackwellised block covariance per stream

    def __repr__(self) -> str:
        """One line: frame, streams, particles, log-evidence and ESS (never the particles; issue 17)."""
        more = ", ..." if self.log_evidence.numel() > 4 else ""
        evidence = ", ".join(f"{float(v):.4g}" for v in self.log_evidence[:4])
        ess = getattr(self.info, "ess", None) if self.info is not None else None
        ess_text = "" if ess is None else ", ess=[" + ", ".join(f"{float(v):.1f}" for v in ess[:4]) + more + "]"
        return (f"FusedState(t={self.t}, streams={self.streams}, particles={self.num_particles}, "
                f"log_evidence=[{evidence}{more}]{ess_text})")

    @property
    def values(self) -> dict:
        return self.particles.values if self.particles is not None else {}


@dataclass
class ParticleView:
    """The state's particles by node: ``values[name]`` ``(B, P, *E)`` (views of the state's buffers).

    Rao-Blackwellised real nodes are not sampled (the buffer holds their Kalman means), so, as in
    the per-node engine, only the sampled nodes appear.
    """

    values: dict


class Buffers:
    """Double buffers of the particle values and their per-node views, for ``B`` streams x ``P`` particles."""

    def __init__(self, program, streams: int, num_particles: int):
        self.program = program
        shape, device = (streams, num_particles), program.device
        self.real = torch.zeros(2, program.real_size + 1, *shape, dtype=program.dtype, device=device)
        self.real[:, -1] = 1.0     # the ones row: weighted means come out of the second-moment matmul
        self.real_views = self.real.unbind(0)
        self.discrete = torch.zeros(2, len(program.discrete_slots), *shape, dtype=torch.long, device=device)
        self.index = [0, 0]        # which real / discrete buffer holds the current values
        self.cov = self.posterior = None   # a block's covariance (B, E, E) NumPy: carried (RB) / to draw (optimal)
        self.move_noise = None
        self.resampled = self.flipped = False   # this frame: some stream resampled / the real buffer swapped
        self.sorted_ancestors = False           # this frame's ancestors rise along each stream (systematic)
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
        # Workspaces reused every frame: from ``LARGE`` values on, a run is bound by passes over the (B, P)
        # arrays, and a fresh multi-megabyte tensor adds its page faults (as much again as the pass).
        self.large = is_large(streams * num_particles)
        if self.large:   # (one stream steps online with a fresh Buffers per frame: no allocations it never uses)
            self.weights = torch.empty(shape, dtype=torch.float64, device=device)
            self.scratch = torch.empty(shape, dtype=torch.float64, device=device)
            self.first_child = torch.empty(shape, dtype=torch.long, device=device)
            self.changes = torch.empty(streams, max(num_particles - 1, 0), dtype=torch.bool, device=device)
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
            values.update({n: real[a:b].permute(1, 2, 0) for n, (a, b) in self.program.real_slots.items()})
        return FusedState(t=changes["t"], streams=changes["streams"], num_particles=state.num_particles,
                          squeeze=changes["squeeze"], log_evidence=changes["log_evidence"],
                          generator_state=changes["generator_state"], real=real, discrete=discrete,
                          log_weights=changes["log_weights"], summary=readout, info=changes["info"],
                          particles=ParticleView(values),
                          block_cov=None if self.cov is None else torch.from_numpy(self.cov.copy()))

    def reset(self) -> Buffers:
        """Back to the state of new buffers (zero values, the ones row, buffer 0, no block covariance)."""
        self.real.zero_()
        self.real[:, -1] = 1.0
        self.discrete.zero_()
        self.index = [0, 0]
        self.cov = self.posterior = None
        self.resampled = self.flipped = False
        return self

    # -- one frame ------------------------------------------------------------------------
    def begin_frame(self) -> None:
        self.resampled = self.flipped = self.sorted_ancestors = False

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

    def summarise(self, slabs: Slabs, row: int, current: dict, weights: torch.Tensor) -> None:
        """Marginals and value counts of discrete latents; weighted first and second moments of real ones."""
        weights_plus_two = None
        for name, rows in slabs.marginal_rows.items():
            # One scatter of w + 2 gives 2 n_k + m_k (n_k particles, mass m_k <= 1): both
            # are read back exactly enough (n_k = floor(s / 2); m_k to ~1e-13 absolute).
            if weights_plus_two is None:
                weights_plus_two = torch.add(weights, 2.0, out=self.weights_plus_two)
            rows[row].scatter_add_(1, current[name], weights_plus_two)
        if slabs.moments is not None:
            if self.large:   # the ones row times w is w: convert the weights into that row, multiply the rest
                weights = self.weighted[-1].copy_(weights)
                torch.mul(self.real[self.index[0], :-1], weights, out=self.weighted[:-1])
            else:
                torch.mul(self.real_views[self.index[0]], weights.to(self.program.dtype), out=self.weighted)
            torch.bmm(self.weighted_by_stream, self.real_by_stream[self.index[0]], out=slabs.moment_rows[row])

    def normalise(self, log_weights: torch.Tensor, evidence: bool = True):
        """``log_w -= log sum_p exp log_w`` in place: ``(log normaliser (B, 1), weights exp log_w (B, P))``.

        ``torch.logsumexp``'s own steps (so the same bits), written into the workspaces when large.
        One small stream on the CPU, where each torch call costs more than its arithmetic: ``log_softmax``
        in place gives ``log_w - m - log S`` (``m`` the peak log-weight, ``S = sum_p exp(log_w_p - m)``),
        whose largest entry is exactly ``-log S``, so ``log Z = m + log S`` comes back with two host reads:
        four calls where ``logsumexp``, the subtraction and ``exp`` make eleven, and ``logsumexp``'s
        formula (its sum in another order: the same value to ~1e-16). The normaliser is then a Python
        float; a collapsed stream's is NaN instead of ``-inf`` (both caught as non-finite). A frame
        without ``evidence`` keeps ``logsumexp`` itself, which adds exactly 0 to normalised weights.
        """
        if self.large:
            peak = log_weights.amax(1, keepdim=True)
            peak.masked_fill_(peak.abs() == math.inf, 0.0)
            log_normaliser = torch.sub(log_weights, peak, out=self.scratch).exp_().sum(1, keepdim=True)
            log_normaliser.log_().add_(peak)
            return log_normaliser, torch.exp(log_weights.sub_(log_normaliser), out=self.weights)
        if evidence and log_weights.shape[0] == 1 and log_weights.device.type == "cpu":
            peak = float(torch.amax(log_weights))
            # In place: the kernel reduces each row before it writes it (checked against a copy in the tests).
            torch.log_softmax(log_weights, 1, out=log_weights)
            log_normaliser = peak - float(torch.amax(log_weights))
            return log_normaliser, torch.exp(log_weights)
        log_normaliser = torch.logsumexp(log_weights, 1, keepdim=True)
        return log_normaliser, torch.exp(log_weights.sub_(log_normaliser))

    def square_sum(self, weights: torch.Tensor) -> torch.Tensor:
        """``sum_p w_p^2`` ``(B,)`` (``1 / ESS``), the products in a workspace when large."""
        if not self.large:
            return torch.linalg.vecdot(weights, weights)
        return torch.mul(weights, weights, out=self.scratch).sum(1)

    def distinct_sorted(self, ancestors: torch.Tensor) -> torch.Tensor:
        """How many different parents each stream's non-decreasing ancestors ``(B, P)`` name: ``(B,)``."""
        changes = torch.ne(ancestors[:, 1:], ancestors[:, :-1], out=self.changes)
        return changes.sum(1).add_(1)

    def ancestors_of(self, weights: torch.Tensor, generator) -> torch.Tensor:
        """Systematic ancestors ``(B, P)`` into ``self.ancestors``: grid ``v_j = (j + U) / P`` on the CDF.

        The scheme of ``resampling.systematic`` on the weights already at hand (they sum to 1
        within ~1e-15). Below ``COUNTING_MIN_SIZE`` particles in all: ``searchsorted`` over the
        first ``P - 1`` CDF steps (round-off at the top lands on the last particle). From there,
        O(P) counting: ``a_j = #{k : m_k <= j}`` with ``m_k = #{j : v_j < cdf_k} = ceil(P cdf_k - U)``.
        """
        streams, num = weights.shape
        offsets = self.offsets.uniform_(generator=generator)   # torch.rand's own draw, into a kept buffer
        cdf = torch.cumsum(weights, 1, out=self.cdf)
        if streams * num < COUNTING_MIN_SIZE:
            grid = torch.add(self.grid, offsets, alpha=1.0 / num)
            ancestors = torch.searchsorted(self.cdf_head, grid, right=True, out=self.ancestors)
            return ancestors if streams == 1 else ancestors.clamp_max_(num - 1)
        # P cdf - U >= -U > -1, so m_k >= 0; round-off can give P + 1 at the top, which the
        # histogram's spare last bin absorbs (only bins 0..P-1 are summed).
        counts = cdf.mul_(num).sub_(offsets).ceil_()
        first = self.first_child.copy_(counts) if self.large else counts.long()
        offspring = self.offspring.zero_().scatter_add_(1, first, self.ones)
        return torch.cumsum(offspring[:, :num], 1, out=self.ancestors).clamp_max_(num - 1)

    def resample(self, log_weights, weights, resample, every: bool, generator, scheme=None) -> torch.Tensor:
        """Resampling of the flagged streams, gathered into the spare buffers; the ancestors. Systematic, or
        ``scheme(log_weights, generator) -> (B, P)`` ancestors (``resampling.get_scheme``: the per-node engine's
        multinomial, stratified, residual or a user callable)."""
        num = log_weights.shape[1]
        if scheme is None:
            ancestors = self.ancestors_of(weights, generator)
        else:
            ancestors = self.ancestors.copy_(scheme(log_weights, generator))
        if not every:
            keep = torch.arange(num, device=ancestors.device).expand_as(ancestors)
            torch.where(resample.unsqueeze(-1), ancestors, keep, out=ancestors)
        self.gather_carried()
        self.sorted_ancestors = scheme is None   # systematic, or the identity where a stream kept its particles
        if every:
            log_weights.fill_(-math.log(num))
        else:
            log_weights.masked_fill_(resample.unsqueeze(-1), -math.log(num))
        return ancestors

    def gather_carried(self) -> None:
        """Gather the rows read at ``[t-1]`` by ``self.ancestors`` into the spare buffers and swap to them."""
        real, discrete, index = self.carried_real, self.carried_discrete, self.index
        rows = real[0].shape[0], discrete[0].shape[0]
        if rows[0]:
            torch.gather(real[index[0]], 2, self.ancestors_real, out=real[1 - index[0]])
        if rows[1]:
            torch.gather(discrete[index[1]], 2, self.ancestors_discrete, out=discrete[1 - index[1]])
        self.index = [1 - index[0] if rows[0] else index[0], 1 - index[1] if rows[1] else index[1]]
        self.resampled, self.flipped = True, bool(rows[0])

    def draw_block(self, block, generator) -> None:
        """The optimal proposal's draw of the block latents read at ``[t-1]``: mean plus ``chol(P') eps``."""
        factor = self.posterior.draw_factor
        if factor is None:
            return
        streams, num = self.ones.shape
        size = factor.shape[-1]
        shape = (size, streams, num) if factor.shape[0] == 1 else (streams, size, num)
        if self.move_noise is None or tuple(self.move_noise.shape) != shape:
            self.move_noise = torch.empty(shape, dtype=torch.float64, device=factor.device)
        noise = self.move_noise.normal_(generator=generator)
        if factor.shape[0] == 1:   # shared by the streams: one product over (d, B P)
            step = (factor[0] @ noise.view(size, -1)).view(shape)
        else:
            step = torch.bmm(factor, noise).transpose(0, 1)
        self.real[self.index[0]].index_add_(0, block.carried_tensor, step.to(self.real.dtype))

    def sqmc_resample(self, log_weights, weights, resample, block, generator) -> torch.Tensor:
        """SQMC (``inference/qmc.py``): Hilbert-ordered resampling and the block's draw from one randomised
        Sobol set per stream; streams not flagged keep their particles, in Hilbert order. The ancestors."""
        program, (streams, num) = self.program, log_weights.shape
        rows = block.carried_rows
        points = qmc.sorted_points(streams, num, 1 + len(rows), generator)
        labels, bound = None, 1
        for name, card in program.discrete_cards.items():
            if name in program.discrete_slots:
                value = self.discrete[self.index[1], program.discrete_slots[name]]
                labels = value if labels is None else labels * card + value
                bound *= card
        coords = None
        if rows:   # consecutive rows (the usual layout) as a view: no advanced-indexing copy
            consecutive = rows == list(range(rows[0], rows[-1] + 1))
            values = self.real[self.index[0], rows[0]:rows[-1] + 1] if consecutive else self.real[self.index[0], rows]
            coords = values.permute(1, 2, 0).double()
        order = qmc.hilbert_order(labels, coords, streams, num, finite=True,   # Gaussian means: finite
                                  label_bound=bound)
        # The inverse CDF on the weights at hand (normalised to ~1e-15): the sorted first coordinates
        # scaled onto [0, cdf[-1]); round-off at the top lands on the last particle.
        cdf = torch.cumsum(torch.gather(weights, 1, order), 1)
        picks = torch.searchsorted(cdf, points[..., 0].mul(cdf[:, -1:]), right=True).clamp_max_(num - 1)
        ancestors = torch.gather(order, 1, picks)
        if isinstance(resample, torch.Tensor):
            flag = resample.unsqueeze(-1)
            ancestors = torch.where(flag, ancestors, order)
            log_weights.copy_(torch.where(flag, torch.full_like(log_weights, -math.log(num)),
                                          torch.gather(log_weights, 1, order)))
        elif resample:
            log_weights.fill_(-math.log(num))
        else:
            ancestors = order
            log_weights.copy_(torch.gather(log_weights, 1, order))
        self.ancestors.copy_(ancestors)
        self.gather_carried()
        factor = self.posterior.draw_factor if self.posterior is not None else None
        if factor is not None:
            noise = torch.special.ndtri(points[..., 1:])                           # (B, P, d)
            if factor.shape[0] == 1:
                step = (factor[0] @ noise.reshape(-1, noise.shape[-1]).t()).view(-1, streams, num)
            else:
                step = torch.bmm(factor, noise.transpose(1, 2)).transpose(0, 1)
            self.real[self.index[0]].index_add_(0, block.carried_tensor, step.to(self.real.dtype))
        return self.ancestors
