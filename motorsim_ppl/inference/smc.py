"""The sequential Monte Carlo engine: propagate, reweight, summarise, resample.

The engine knows nothing about graphs. It drives a *program* (built by
``motorsim_ppl.compiler.compile``) that proposes the latents of one slice and returns the
incremental log-weights ``log p(...)/q(...)``; everything else -- weights, the
float64 log-evidence, ESS, resampling, collapse handling, novelty hooks and
summaries -- lives here, vectorised over ``B`` streams and ``P`` particles.

Shapes: values ``(B, P, *E)``, log-weights ``(B, P)`` float64 (normalised so that
``logsumexp = 0`` per stream), log-evidence ``(B,)`` float64.

One step at frame ``t`` (Chopin & Papaspiliopoulos 2020, Alg. 10.1)::

    particles  = propagate(particles, obs_t)          # sample from the proposal
    log_w     += log_increment                         # reweight
    log Z     += logsumexp(log_w)                      # evidence, then normalise
    summary    = summarise(particles, log_w)           # filtering marginals at t
    particles  = resample(particles) if ESS < tau * P  # per stream
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import torch

from . import qmc
from .collapse import collapse_error
from .readout import SummaryReadout
from .resampling import effective_sample_size, get_scheme, inverse_cdf, preserving


@runtime_checkable
class Program(Protocol):
    """Everything the engine calls on a compiled model (``programs.SlicePrograms`` implements it).

    The compile stage builds the program from the declaration; the engine only calls
    these members (``tests/test_layout.py`` checks that the implementation has every one).
    """

    method: str                        # "bootstrap" | "optimal" | "rao_blackwell": picks calibrated defaults
    discrete_cards: dict[str, int]     # latent discrete node -> cardinality (summarised as marginals)
    real_dims: dict[str, int]          # latent real node -> dimension (summarised as mean and covariance)

    def split_frames(self, observations: dict) -> tuple[Callable[[int], dict], int, bool, int]:
        """``(frame(t) -> checked frame, streams B, squeeze, frames T)`` for a whole sequence."""

    def frame_streams(self, frame: dict) -> int:
        """How many streams ``B`` one frame carries."""

    def checked_frame(self, frame: dict, streams: int) -> dict:
        """One frame validated and broadcast to ``streams``: ``{name: (values (B, *E), present)}``."""

    def propagate(self, state: FilterState, frame: dict, generator: torch.Generator) -> Propagation:
        """Draw slice ``t`` from the proposal; the log-increment ``log p / q`` per particle."""

    def summarise(self, particles: Particles, log_weights: torch.Tensor) -> dict:
        """``{"marginal", "mean", "cov", "active"}: {name: tensor}`` of the weighted particles."""

    def finalize(self, particles: Particles, generator: torch.Generator, uniforms=None) -> Particles:
        """After resampling: draw what the proposal left pending (the optimal proposal's block)."""

    def move_dim(self, particles: Particles) -> int:
        """SQMC: how many quasi-random coordinates ``finalize`` turns into the move."""

    def sort_keys(self, particles: Particles) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """SQMC: ``(labels (B, P), coords (B, P, d))`` that put particles in Hilbert order."""


@dataclass
class Particles:
    """Particle values ``{name: (B, P, *E)}`` plus an optional carried Gaussian.

    ``gaussian`` is ``(mean (B, P, N), cov (B, P, N, N))`` over the latent real
    nodes that Rao-Blackwellisation integrates out (``None`` otherwise).
    """

    values: dict[str, torch.Tensor]
    gaussian: tuple[torch.Tensor, torch.Tensor] | None = None
    layout: dict | None = None      # node name -> slice of the carried Gaussian's vector
    pending: dict | None = None     # what the program's ``finalize`` still needs (per-stream, not per-particle)

    def gather(self, ancestors: torch.Tensor) -> Particles:
        def take(x):
            if x.dim() > 1 and x.stride(1) == 0:  # shared by every particle: nothing to gather
                return x
            index = ancestors.reshape(*ancestors.shape, *([1] * (x.dim() - 2))).expand(*ancestors.shape, *x.shape[2:])
            return torch.gather(x, 1, index)

        gaussian = None if self.gaussian is None else tuple(take(g) for g in self.gaussian)
        return Particles({k: take(v) for k, v in self.values.items()}, gaussian, self.layout, self.pending)

    def where(self, keep: torch.Tensor, other: Particles) -> Particles:
        """Streams with ``keep`` (``(B,)`` bool) take ``other``'s particles."""
        def pick(new, old):
            return torch.where(keep.reshape(-1, *([1] * (new.dim() - 1))), old, new)

        gaussian = None
        if self.gaussian is not None:
            gaussian = tuple(pick(n, o) for n, o in zip(self.gaussian, other.gaussian))
        return Particles({k: pick(v, other.values[k]) for k, v in self.values.items()}, gaussian, self.layout,
                         self.pending)


@dataclass
class Propagation:
    particles: Particles
    log_increment: torch.Tensor          # (B, P) float64
    observed_any: torch.Tensor           # (B,) bool: did this frame carry evidence for the stream?


@dataclass(repr=False)
class FilterState(SummaryReadout):
    """The online filter's whole state; it pickles and resumes bit-identically.

    The random-number state travels as bytes (``generator_state``), so a step is
    a pure function of the state: stepping twice from one state gives the same
    answer, and a pickled state resumes exactly where it left off.
    """

    t: int
    streams: int
    num_particles: int
    particles: Particles | None
    log_weights: torch.Tensor | None
    log_evidence: torch.Tensor
    generator_state: torch.Tensor
    squeeze: bool = True
    summary: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    extras: dict = field(default_factory=dict)

    @property
    def values(self) -> dict:
        return self.particles.values if self.particles is not None else {}

    def __repr__(self) -> str:
        """One line: frame, streams, particles, log-evidence, ESS and the nodes held (never the particles)."""
        evidence = ", ".join(f"{float(v):.4g}" for v in self.log_evidence[:4])
        more = ", ..." if self.log_evidence.numel() > 4 else ""
        ess = self.info.get("ess")
        ess_text = "" if ess is None else ", ess=[" + ", ".join(f"{float(v):.1f}" for v in ess[:4]) + more + "]"
        nodes = sorted(self.values)
        return (f"FilterState(t={self.t}, streams={self.streams}, particles={self.num_particles}, "
                f"log_evidence=[{evidence}{more}]{ess_text}, nodes={nodes})")


def generator_from(state_bytes: torch.Tensor, device="cpu") -> torch.Generator:
    generator = torch.Generator(device=device)
    generator.set_state(state_bytes)
    return generator


def normalise(log_weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log_w - logsumexp, logsumexp)``; a stream with all ``-inf`` keeps ``-inf`` evidence, no NaN.

    Two passes: with log-weights near -1e11 one subtraction leaves a relative
    error of ~1e-5 in the normalised weights; the second pass removes it.
    """
    total = torch.zeros(log_weights.shape[:-1], dtype=log_weights.dtype, device=log_weights.device)
    for _ in range(2):
        step = torch.logsumexp(log_weights, dim=-1)
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        log_weights = log_weights - step.unsqueeze(-1)
        total = total + step
    finite = torch.isfinite(log_weights).any(-1)
    return log_weights, torch.where(finite, total, torch.full_like(total, -math.inf))


@dataclass
class SMCEngine:
    """Runs a ``Program`` as a particle filter.

    Parameters
    ----------
    program : the compiled slice programs.
    num_particles : ``P``.
    resampling : scheme name or callable ``(log_weights, generator) -> ancestors``.
    ess_threshold : resample a stream when ``ESS < ess_threshold * P`` (1.0: every step).
    on_collapse : ``"raise"`` an ``InferenceError`` naming the frame when no particle
        explains a stream's evidence, or ``"continue"``: the frame then counts as
        missing for that stream and its log-evidence becomes ``-inf``.
    qmc : sequential quasi-Monte Carlo (``inference/qmc.py``): the program must provide
        ``move_dim``, ``sort_keys`` and ``finalize(..., uniforms=)``; ``resampling`` and
        ``preserve`` are then unused.
    novelty : optional detector/rejuvenator with ``apply(program, particles, log_weights, frame, generator,
        state, log_increment=...)`` returning ``(particles, log_weights, info)``; ``state`` is the state
        before this frame, ``log_increment`` ``(B,)`` this frame's log-evidence increment.
    """

    program: Any
    num_particles: int
    resampling: Any = "systematic"
    ess_threshold: float = 0.5
    on_collapse: str = "raise"
    novelty: Any = None
    seed: int = 0
    device: Any = "cpu"
    initial_log_weight: float | None = None   # None: -log P (particles drawn from the prior)
    preserve: str | None = None               # discrete node whose non-negligible values keep particles
    preserve_threshold: float = 1e-4
    preserve_power: float = 1.0
    qmc: bool = False                         # SQMC: resampling and moves from quasi-random points (qmc.py)

    def __post_init__(self):
        self.resample_fn = get_scheme(self.resampling)

    def init(self, streams: int | None = None, seed: int | None = None) -> FilterState:
        """An empty state before frame 0; ``streams`` is inferred from the first frame when ``None``."""
        generator = torch.Generator(device="cpu")
        generator.manual_seed(self.seed if seed is None else seed)
        return FilterState(t=0, streams=streams or 0, num_particles=self.num_particles, particles=None,
                           log_weights=None, log_evidence=torch.zeros(streams or 0, dtype=torch.float64),
                           generator_state=generator.get_state(), squeeze=streams is None)

    def step(self, state: FilterState, frame: dict) -> FilterState:
        """Filter one frame; returns a new state (the input state is not modified)."""
        generator = generator_from(state.generator_state)
        if state.t == 0 and state.log_weights is None:
            streams = self.program.frame_streams(frame) if not state.streams else state.streams
            state = replace(state, streams=streams, log_evidence=torch.zeros(streams, dtype=torch.float64),
                            log_weights=torch.full((streams, self.num_particles), self._initial_log_weight(),
                                                   dtype=torch.float64))
        before = generator.get_state() if self.on_collapse == "continue" else None
        propagation = self.program.propagate(state, frame, generator)
        log_increment = propagation.log_increment.double()
        # A NaN density (e.g. inf - inf) means "cannot explain": -inf, never NaN. (nan_to_num
        # would also turn -inf into a finite number and hide a collapse.)
        log_increment = torch.where(torch.isnan(log_increment), -math.inf, log_increment)
        log_weights, log_normaliser = normalise(state.log_weights + log_increment)
        collapsed = ~torch.isfinite(log_normaliser)
        if bool(collapsed.any()):
            if self.on_collapse == "raise":
                raise collapse_error(state.t, int(collapsed.nonzero()[0]))
            propagation, frame = self._as_missing(state, frame, collapsed, propagation, generator, before)
            log_weights, log_normaliser = self._continued(state, collapsed, propagation)
        log_evidence = state.log_evidence + log_normaliser
        # A stream at -inf is -inf near these parameters too: its gradient is zero (``collapse.replayed_total``).
        log_evidence = log_evidence.masked_fill(torch.isneginf(log_evidence.detach()), -math.inf)
        particles = propagation.particles
        # The result's increment is the frame's log-normaliser: ``-inf`` where a stream collapsed, as on the planned
        # kernels and in ``msp.exact``. The detector sees that frame as missing (``_as_missing``): increment 0.
        info = {"collapsed": collapsed, "log_increment": log_normaliser}
        if self.novelty is not None:
            particles, log_weights, novelty_info = self.novelty.apply(
                self.program, particles, log_weights, frame, generator, state,
                log_increment=torch.where(collapsed, 0.0, log_normaliser))
            info.update(novelty_info)
        summary = self.program.summarise(particles, log_weights)
        ess = effective_sample_size(log_weights)
        # A frame without evidence for a stream leaves its weights as they were (missing frames):
        # resampling it would only add noise, so only streams that saw evidence resample.
        resample = (ess < self.ess_threshold * self.num_particles) & propagation.observed_any
        # Public hook for genealogy (particle smoothing, diagnostics): the index, in this frame's
        # reweighted particles, of each particle the step returns; identity where nothing was resampled.
        ancestors = torch.arange(self.num_particles).expand(log_weights.shape[0], -1)
        if self.qmc:
            particles, log_weights, ancestors = self._sqmc(particles, log_weights, resample, generator)
        else:
            if bool(resample.any()):
                particles, log_weights, ancestors = self._resample(particles, log_weights, resample, generator)
            particles = self.program.finalize(particles, generator)
        info.update(ess=ess, resampled=resample, ancestors=ancestors, observed=propagation.observed_any)
        return replace(state, t=state.t + 1, particles=particles, log_weights=log_weights,
                       log_evidence=log_evidence, generator_state=generator.get_state(), summary=summary,
                       info=info)

    def _resample(self, particles, log_weights, resample, generator):
        """Resample the streams flagged in ``resample`` (``(B,)`` bool)."""
        if self.preserve is not None:
            labels = particles.values[self.preserve]
            card = self.program.discrete_cards[self.preserve]
            ancestors, new_log_weights = preserving(log_weights, labels, card, self.preserve_threshold, generator,
                                                        self.preserve_power)
        else:
            ancestors = self.resample_fn(log_weights, generator)
            new_log_weights = torch.full_like(log_weights, -math.log(self.num_particles))
        if bool(resample.all()):
            return particles.gather(ancestors), new_log_weights, ancestors
        keep = torch.arange(self.num_particles).expand_as(ancestors)
        ancestors = torch.where(resample.unsqueeze(-1), ancestors, keep)
        log_weights = torch.where(resample.unsqueeze(-1), new_log_weights, log_weights)
        return particles.gather(ancestors), log_weights, ancestors

    def _sqmc(self, particles, log_weights, resample, generator):
        """Resample and move from one quasi-random point set per stream (``inference/qmc.py``).

        Particles are put in Hilbert order (labels first); offspring ``n`` takes the
        ancestor at the sorted first coordinate of its point and moves with the rest.
        Streams not flagged in ``resample`` keep their particles and weights (in
        Hilbert order, so the move points still pair with nearby states).
        """
        batch, num = log_weights.shape
        move_dim = self.program.move_dim(particles)
        points = qmc.sorted_points(batch, num, 1 + move_dim, generator)
        order = qmc.hilbert_order(*self.program.sort_keys(particles), batch, num)
        sorted_log_weights = torch.gather(log_weights, 1, order)
        ancestors = torch.gather(order, 1, inverse_cdf(sorted_log_weights, points[..., 0].contiguous()))
        flag = resample.unsqueeze(-1)
        ancestors = torch.where(flag, ancestors, order)
        log_weights = torch.where(flag, torch.full_like(log_weights, -math.log(num)), sorted_log_weights)
        particles = particles.gather(ancestors)
        particles = self.program.finalize(particles, generator, uniforms=points[..., 1:] if move_dim else None)
        return particles, log_weights, ancestors

    def _initial_log_weight(self) -> float:
        if self.initial_log_weight is not None:
            return self.initial_log_weight
        return -math.log(self.num_particles)

    def _continued(self, state, collapsed, propagation):
        """``on_collapse="continue"``: the frame's weights and normaliser from ``propagation``, the frame without the
        ``collapsed`` streams' observations (``_as_missing``). Those streams keep their weights from before the
        frame and a ``-inf`` normaliser (``collapse.py``). The densities that collapsed stay out of the autograd
        graph: their backward is NaN (``0 * inf``, or ``-inf - -inf`` in the normalised weights) and a NaN reaches
        every stream's gradient through the batched operations; so the other streams' gradients are those of the
        run with the frame missing, and the collapsed stream's zero (``collapse.replayed_normalisation``)."""
        rows = collapsed.unsqueeze(-1)
        increment = propagation.log_increment.double()
        increment = torch.where(rows | torch.isnan(increment), torch.zeros((), dtype=torch.float64), increment)
        log_weights, log_normaliser = normalise(state.log_weights + increment)
        return torch.where(rows, state.log_weights, log_weights), log_normaliser.masked_fill(collapsed, -math.inf)

    def _as_missing(self, state, frame, collapsed, propagation, generator, before) -> tuple:
        """``on_collapse="continue"``: the frame counts as missing for the ``collapsed`` streams ``(B,)``, their
        particles too (a Gaussian block's means and covariance, the posterior the optimal proposal draws from,
        else the observation stays in them): the frame propagated again from the same random numbers without
        their observations (the generator left as the missing frame leaves it: a missing observed node may be
        drawn). The other streams' particles and densities are the same numbers as in ``propagation``; they are
        taken from the propagation again too, so that nothing of the collapsed densities is in their graph.
        ``(propagation, frame)``: the frame returned is the masked one, which a novelty detector then reads (an
        observation no particle explains has no verdict: its KL score overflowed, its belief's Cholesky failed)."""
        generator.set_state(before)
        checked = self.program.checked_frame(frame, state.streams)
        masked = {}
        for name, (value, present) in checked.items():
            rows = collapsed.reshape(-1, *([1] * (present.dim() - 1)))
            keep = present & ~rows
            masked[name] = (torch.where(keep.reshape(*keep.shape, *([1] * (value.dim() - keep.dim()))), value,
                                        torch.zeros((), dtype=value.dtype)), keep)
        masked = type(checked)(masked)
        missing = self.program.propagate(state, masked, generator)
        return Propagation(missing.particles, missing.log_increment, propagation.observed_any & ~collapsed), masked

    def run(self, observations: dict, progress: bool = False):
        """Filter a whole sequence; returns a ``FilterResult`` (``B = 1`` squeezed)."""
        from .results import FilterResult

        frames, streams, squeeze, num_frames = self.program.split_frames(observations)
        state = self.init(streams)
        steps = range(num_frames)
        if progress:
            from tqdm.auto import tqdm

            steps = tqdm(steps, desc="smc", unit="frame")
        history = []
        for t in steps:
            state = self.step(state, frames(t))
            history.append(replace(state, particles=None))  # summaries only: particles would pile up
        return FilterResult.from_history(history, squeeze=squeeze, method="smc")
