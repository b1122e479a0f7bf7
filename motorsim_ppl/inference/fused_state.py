"""Frames, summaries and the typed online state of the planned-kernel engine (``inference/fused.py``).

What a frame reads (``FrameData``, ``frame_data``), what a run writes (``Slabs``, read back as
marginals, means and covariances) and what a step carries (``FusedState`` with its ``StepInfo``
and ``ParticleView``): plain data, so the state pickles and resumes bit-identically; and the per-frame
records turned into a run's columns (``as_columns``, ``accumulated``, ``distinct_parents``). The buffers
the engine computes in live in ``fused_buffers.py``, their resampling in ``fused_resampling.py``.

Shapes: values component-major, real ``(E + 1, B, P)`` (last row ones), discrete
``(N, B, P)`` int64; an observed real value per frame ``(D, B, 1)``, a discrete one
``(B, 1)``; log-weights ``(B, P)`` float64.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from .readout import SummaryReadout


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


class DiscreteDraw(NamedTuple):
    """A planned discrete kernel as data, for compiled kernels (``inference/jit``) to run without its closure.

    ``flat``: the row-offset CDF ``(C K,)`` float64 of ``fused_plan.discrete_kernels`` (row ``r`` spans
    ``[2 r, 2 r + 1.5]``); a particle with uniform ``u`` and parent row ``r = sum stride * value`` takes the
    number of row-``r`` entries ``<= u + 2 r``. ``parents``: ``((name, lag, stride), ...)``.
    """

    node: str
    flat: np.ndarray
    card: int
    parents: tuple


class FrameData:
    """One frame's observations in the engine's layout.

    ``values[name]``: real ``(D, B, 1)``, discrete ``(B, 1)``; ``seen[name]``: how many streams
    observed it; ``absent[name]``: ``(B, 1)`` bool; ``masks[name]``: ``(D, B, 1)`` coordinate mask
    where some stream observed some coordinates but not all; ``present[name]``: real node ``(B, D)`` bool
    NumPy, the coordinates observed; ``observed_any``: some stream saw evidence (one stream: whether it did).
    ``constant`` ``(B,)`` float64 (the observation densities' particle-free constants: they enter the evidence
    only) and ``observed`` ``(B,)`` bool (the frame carried evidence for the stream) are column ``t`` of the
    run's ``Frames.constants`` / ``Frames.observed``, read when asked for (a one-stream run never asks).
    ``arrays[name]``: one CPU stream's values as NumPy views (the same layout); ``values`` is then made the
    first time a frame asks for it (``Frames.values_at``): kernels that read ``arrays`` never pay for the views.
    """

    __slots__ = ("_values", "seen", "absent", "masks", "present", "observed_any", "columns", "t", "proposal_frame",
                 "arrays")

    def __init__(self, values: dict | None, seen: dict, absent: dict, masks: dict, present: dict, observed_any: bool,
                 columns: FrameColumns, t: int, arrays: dict | None = None):
        self._values, self.seen, self.absent, self.masks, self.present = values, seen, absent, masks, present
        self.observed_any, self.columns, self.t = observed_any, columns, t
        self.arrays = {} if arrays is None else arrays
        self.proposal_frame = None   # a user proposal's ``frame``: {name: (value (B, *E), present)} (checked)

    @property
    def values(self) -> dict:
        if self._values is None:
            self._values = self.columns.values_at(self.t)
        return self._values

    def array(self, name: str) -> np.ndarray:
        """The frame's value of ``name`` as NumPy (a CPU frame): the kept view, else the tensor's."""
        value = self.arrays.get(name)
        return value if value is not None else self.values[name].numpy()

    @property
    def constant(self) -> torch.Tensor:
        return self.columns.constants[:, self.t]

    @property
    def observed(self) -> torch.Tensor:
        return self.columns.observed[:, self.t]


class FrameColumns:
    """What every ``FrameData`` of a run reads: ``constants`` ``(B, T)`` float64, ``observed`` ``(B, T)`` bool and
    ``tables`` (name -> the run's values ``(T, ...)`` in the frames' layout, unbound when first asked for). The
    frames point here, not at their ``Frames`` list: no reference cycle, so a run's frames are freed as it ends
    instead of waiting for the garbage collector."""

    __slots__ = ("constants", "observed", "tables", "count", "unbound")

    def __init__(self, constants: torch.Tensor, observed: torch.Tensor, tables: dict, count: int):
        self.constants, self.observed, self.tables, self.count, self.unbound = constants, observed, tables, count, None

    def values_at(self, t: int) -> dict:
        """Frame ``t``'s ``{name: value}`` views (every frame's at once, the first time: one ``unbind`` each)."""
        if self.unbound is None:
            self.unbound = by_frame({n: v.unbind(0) for n, v in self.tables.items()}, self.count, {})
        return self.unbound[t]


class Frames(list):
    """``FrameData`` per frame, with the whole run's ``constants`` ``(B, T)`` float64 and ``observed`` ``(B, T)``
    bool (what the result reports, without restacking the frames'), held in ``columns``."""

    columns: FrameColumns

    @property
    def constants(self) -> torch.Tensor:
        return self.columns.constants

    @property
    def observed(self) -> torch.Tensor:
        return self.columns.observed


NUMPY_DTYPES = (torch.float32, torch.float64, torch.int64, torch.bool)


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
        per_frame[name] = (value.permute(1, 2, 0).unsqueeze(-1) if real else value.t().unsqueeze(-1)).contiguous()
        if name in getattr(program, "inputs", ()):   # given every frame (checked), never evidence
            continue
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
    # Dicts empty on every frame are shared (none is written to after this), as is ``seen`` where every stream
    # observed every node on every frame.
    none: dict = {}
    frame_masks = {t: {n: m for (n, s), m in masks.items() if s == t} for t in {s for _, s in masks}}
    everywhere = all(f is None for f in fractions.values())
    out = Frames()
    out.columns = columns = FrameColumns(constants, any_seen, per_frame, frames)
    # One CPU stream: NumPy views of every frame's values (a list of a NumPy array's rows costs a tenth of the
    # tensor views' unbind), for the kernels that read the frame in NumPy (``FrameData.array``).
    arrays = {n: list(v.numpy()) for n, v in per_frame.items() if v.device.type == "cpu" and v.dtype in NUMPY_DTYPES} \
        if streams == 1 else {}
    # Each table's per-frame dicts made a table at a time (a dict per frame and table is the whole cost of a
    # short clip's frames: a comprehension each, a third of that for a one-name dict display).
    if everywhere:
        seen_at, observed_at = [{n: streams for n in seen}] * frames, [bool(seen) and streams > 0] * frames
    else:
        seen_at = by_frame(seen, frames, none)
        observed_at = [any(s[t] for s in seen.values()) for t in range(frames)]
    masks_at = [frame_masks.get(t, none) for t in range(frames)] if frame_masks else [none] * frames
    out.extend(map(FrameData, [None] * frames, seen_at, by_frame(absent, frames, none), masks_at,
                   by_frame(coordinates, frames, none), observed_at, [columns] * frames, range(frames),
                   by_frame(arrays, frames, none)))
    return out


def by_frame(table: dict, frames: int, empty: dict) -> list:
    """``[{name: table[name][t]} for t in range(frames)]``; ``empty`` (shared) for every frame of an empty table."""
    if not table:
        return [empty] * frames
    if len(table) == 1:
        ((name, values),) = table.items()
        return [{name: values[t]} for t in range(frames)]
    return [{n: v[t] for n, v in table.items()} for t in range(frames)]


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

    def __post_init__(self):
        self.rows = None

    # Each frame's rows as views made once, at the first frame summarised by itself (indexing a tensor per
    # frame costs a dispatch each time; a one-stream run, which summarises blocks of frames, never asks).
    @property
    def marginal_rows(self) -> dict:
        return self.unbound()[0]

    @property
    def moment_rows(self) -> tuple:
        return self.unbound()[1]

    def unbound(self) -> tuple:
        if self.rows is None:
            self.rows = ({name: slab.unbind(0) for name, slab in self.marginal.items()},
                         self.moments.unbind(0) if self.moments is not None else ())
        return self.rows

    def read(self, program):
        """``(marginals, active, means, covs)`` as ``{name: (B, T, ...)}`` (float64).

        On the CPU the arithmetic runs in NumPy on views of the slabs (a dozen small operations, each a
        fraction of a torch call's dispatch; the same IEEE operations, so the same values).
        """
        # (NumPy as torch: a collapsed stream's overflowing moments read inf / NaN, without a warning)
        with np.errstate(over="ignore", invalid="ignore"):
            return self.read_values(program)

    def read_values(self, program):
        """``read``'s arithmetic (NumPy on the CPU, torch elsewhere)."""
        # Nodes absent from slice 0 read NaN (marginals, means, covariances) and 0 (active) at frame 0.
        absent0 = () if self.start else {n for n in list(program.discrete_cards) + list(program.real_dims)
                                          if n not in program.slice0_nodes}
        numeric = np if self.on_numpy() else torch
        marginals, active, means, covs = {}, {}, {}, {}
        for name in program.discrete_cards:
            if name in program.constants:
                marginals[name] = torch.ones(self.streams, self.frames, 1, dtype=torch.float64)
                active[name] = torch.ones(self.streams, self.frames, dtype=torch.long)
                continue
            total = self.marginal[name].transpose(0, 1)
            total = total.numpy() if numeric is np else total
            counts = numeric.floor(total / 2)
            if numeric is np:   # (the ufuncs ``np.clip`` and ``sum`` call, without their Python wrappers)
                marginal = np.minimum(np.maximum(total - 2 * counts, 0.0), 1.0)
                present = np.add.reduce(counts > 0, -1)
            else:
                marginal = torch.clip(total - 2 * counts, 0.0, 1.0)
                present = (counts > 0).sum(-1)
            if name in absent0:
                marginal[:, 0], present[:, 0] = math.nan, 0
            marginals[name], active[name] = (torch.from_numpy(marginal), torch.from_numpy(present)) \
                if numeric is np else (marginal, present)
        if program.real_dims:
            moments = self.moments.transpose(0, 1)   # (B, T, E + 1, E + 1)
            moments = moments.numpy().astype(np.float64) if numeric is np else moments.double()
            # Every node's mean and covariance at once (each node reads its own rows of them).
            mean_all = moments[:, :, :-1, -1].copy() if numeric is np else moments[:, :, :-1, -1].clone()
            cov_all = moments[:, :, :-1, :-1] - mean_all[..., :, None] * mean_all[..., None, :]
            if self.shared_cov is not None:   # within-particle spread: the block's Gaussian
                shared = self.shared_cov.transpose(0, 1)
                cov_all += shared.numpy() if numeric is np else shared
            for name, (a, b) in program.real_slots.items():
                if name in absent0:
                    mean_all[:, 0, a:b], cov_all[:, 0, a:b, a:b] = math.nan, math.nan
            # (NumPy's slices made tensors: the same views, where a torch slice costs a few times NumPy's)
            tensor = torch.from_numpy if numeric is np else (lambda value: value)
            for name, (a, b) in program.real_slots.items():
                if name in program.real_dims:   # (an input node has a slot, but no summary)
                    means[name], covs[name] = tensor(mean_all[:, :, a:b]), tensor(cov_all[:, :, a:b, a:b])
        return marginals, active, means, covs

    def on_numpy(self) -> bool:
        """Whether ``read`` runs in NumPy: slabs on the CPU in a dtype NumPy has."""
        slab = self.moments if self.moments is not None else next(iter(self.marginal.values()), None)
        return slab is None or (slab.device.type == "cpu" and slab.dtype in (torch.float32, torch.float64))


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
    # (1 + D, B, 1) int64: bootstrap / Rao-Blackwellised SQMC's digital shift, whose coordinates 1: move the next frame
    qmc_shift: torch.Tensor | None = None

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


# -- the engine's per-frame records as run results ---------------------------------------
def as_column(log_normaliser, device="cpu") -> torch.Tensor:
    """A frame's log-normaliser ``(B, 1)`` float64 from a tensor, or from one stream's Python float."""
    if isinstance(log_normaliser, torch.Tensor):
        return log_normaliser
    return torch.tensor([[log_normaliser]], dtype=torch.float64, device=device)


def as_columns(values: list, streams: int, device) -> torch.Tensor:
    """Per-frame log-normalisers (tensors ``(B, 1)`` or one stream's floats) as ``(B, T)`` float64."""
    if not values:
        return torch.zeros(streams, 0, dtype=torch.float64, device=device)
    if all(isinstance(v, float) for v in values):
        return torch.tensor(values, dtype=torch.float64, device=device).unsqueeze(0)
    return torch.cat([as_column(v, device) for v in values], 1)


def accumulated(increments: torch.Tensor) -> torch.Tensor:
    """``(B,)`` sums of ``(B, T)`` increments added frame by frame from 0, as the online state adds them (the
    same bits as ``init``/``step``); one stream adds Python floats, the same IEEE double additions."""
    streams, frames = increments.shape
    if streams == 1:
        total = 0.0
        for value in increments[0].tolist():
            total += value
        return torch.tensor([total], dtype=torch.float64, device=increments.device)
    total = torch.zeros(streams, dtype=torch.float64, device=increments.device)
    for t in range(frames):
        total = total + increments[:, t]
    return total


def distinct_parents(ancestors: torch.Tensor) -> torch.Tensor:
    """How many different parents each stream's ancestors ``(..., P)`` name: ``(...)``."""
    return torch.zeros(ancestors.shape, dtype=torch.bool, device=ancestors.device).scatter_(-1, ancestors,
                                                                                           True).sum(-1)
