"""Filter diagnostics: is this particle filter still tracking, and if not, where did it stop?

A particle filter that loses the track says nothing by itself: its marginals stay
normalised and its log-evidence stays finite, only absurdly low. ``Diagnostics``
collects, per frame and stream, what a practitioner reads to judge a run
(Chopin & Papaspiliopoulos 2020, §10.2; Doucet & Johansen 2011, §3.5):

* ``ess`` -- the effective sample size ``1 / sum_p w_p^2`` after reweighting;
* ``log_evidence_increments`` -- ``log p(obs_t | obs_0:t-1)`` (estimates for SMC);
* ``resampled`` and ``injected`` -- resampling and novelty-injection events;
* ``distinct_ancestors`` -- how many of this frame's reweighted particles have
  offspring after resampling (``P`` when not resampled): a cloud that keeps only
  one or two ancestors frame after frame has collapsed;
* ``degenerate`` -- one flag per stream, with the frames that raised it.

Two rules raise the flag; both are tests of the filter's own output and cost nothing:

1. **Weight collapse**: ``ESS_t < ess_floor`` (default ``0.01 P`` clamped to
   ``[1.5, 10]``: one or a handful of particles carry nearly all the weight) on at least ``run_length`` consecutive
   frames that carried evidence. A single informative frame can put one particle
   in front; a cloud that cannot explain frame after frame is lost.
2. **Evidence outside the model's predictive**: with a *calibration* (the
   distribution of increments when the data come from the model itself, as
   ``calibrate`` measures it on synthetic sequences), a frame whose increment lies
   more than ``tolerance`` robust spreads below the calibrated median,
   ``(l_t - median_t) / spread_t < -tolerance``, on at least ``run_length``
   frames (anywhere in the run: a lost filter may recover for a while, and the
   lower tail of a well-specified bootstrap filter's increments is heavy enough
   that one or two frames beyond 12 spreads happen in about 1 run in 20). Without
   a calibration this rule is off; ``msp.diagnose`` supplies one, and
   ``CompiledSMC.run`` asks for one when a stream's ESS fell below the floor on two
   frames without tripping rule 1 (``calibrate.check_run``).

``DegeneracyWarning`` (a ``UserWarning``) names the frames and the remedies:
more particles, ``proposal="optimal"``, Rao-Blackwellisation, a novelty detector.

Shapes: ``B`` streams, ``T`` frames; every trace ``(B, T)``; flags ``(B,)``.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import DegeneracyWarning

REMEDIES = ("more particles (compile(particles=...))", "proposal='optimal' (draws the state given the observation)",
            "Rao-Blackwellisation (rao_blackwellize=True integrates the linear-Gaussian block out)",
            "a novelty detector (novelty=msp.inference.KLNovelty()) if the data may switch hypotheses")


@dataclass
class Calibration:
    """Increments expected under the model: per-frame median and robust spread ``(T,)``, float64."""

    median: torch.Tensor
    spread: torch.Tensor
    replicates: int


@dataclass
class Diagnostics:
    """Per-frame health of a filter run; every trace is ``(T,)`` (``(B, T)`` with ``B`` streams).

    ``degenerate`` is a bool (``(B,)``); ``flagged_frames`` lists, per stream, the frames
    that raised it; ``reasons`` says which rule fired, in words.
    """

    ess_trace: torch.Tensor
    increment_trace: torch.Tensor
    resampled_trace: torch.Tensor
    injected_trace: torch.Tensor
    ancestor_trace: torch.Tensor | None
    observed_trace: torch.Tensor
    num_particles: int
    flags: torch.Tensor
    flagged: list = field(default_factory=list)
    reasons: list = field(default_factory=list)
    squeeze: bool = True

    def _out(self, value):
        return value[0] if self.squeeze and value is not None else value

    @property
    def ess(self):
        return self._out(self.ess_trace)

    @property
    def log_evidence_increments(self):
        return self._out(self.increment_trace)

    @property
    def resampled(self):
        return self._out(self.resampled_trace)

    @property
    def injected(self):
        return self._out(self.injected_trace)

    @property
    def distinct_ancestors(self):
        """Reweighted particles with offspring after each frame's resampling: ``(T,)`` ints (``None``: unknown)."""
        return self._out(self.ancestor_trace)

    @property
    def degenerate(self):
        return bool(self.flags[0]) if self.squeeze else self.flags

    @property
    def flagged_frames(self):
        return self.flagged[0] if self.squeeze else self.flagged

    def message(self) -> str:
        """The warning text: which streams, which frames, why, and what to try."""
        lines = []
        for stream, (frames, reason) in enumerate(zip(self.flagged, self.reasons)):
            if frames:
                where = "" if self.squeeze else f"stream {stream}: "
                lines.append(f"{where}{reason} at frames {_ranges(frames)}")
        return ("the particle filter degenerated -- " + "; ".join(lines) + ". Its marginals and log-evidence are "
                "not to be trusted there. Try " + "; or ".join(REMEDIES) + ".")

    def __repr__(self) -> str:
        frames = self.ess_trace.shape[-1]
        state = "degenerate" if bool(self.flags.any()) else "healthy"
        return f"Diagnostics({state}, streams={self.flags.shape[0]}, frames={frames}, particles={self.num_particles})"


def _ranges(frames: list) -> str:
    """``[3, 4, 5, 9]`` -> ``"3-5, 9"`` (at most 6 ranges, then a count)."""
    spans, start = [], frames[0]
    for previous, current in zip(frames, frames[1:] + [None]):
        if current != previous + 1:
            spans.append(f"{start}" if start == previous else f"{start}-{previous}")
            start = current
    more = f" and {len(spans) - 6} more ranges" if len(spans) > 6 else ""
    return ", ".join(spans[:6]) + more


def long_runs(mask: torch.Tensor, observed: torch.Tensor, run_length: int) -> list:
    """Frames inside runs of at least ``run_length`` flagged frames, counting only observed frames.

    Frames without evidence neither extend nor break a run. ``mask``, ``observed``: ``(B, T)`` bool. A run is
    the frames between two observed unflagged ones: its key is the count of those before it (made unique per
    stream), and a flagged observed frame is kept when its run holds at least ``run_length`` of them (array
    passes: a loop over 1,000 streams' frames in Python took ~5 ms a run).
    """
    flagged = (mask & observed).numpy()
    streams, frames = flagged.shape
    if not flagged.any():   # (a healthy run, nearly every run: no frame to place in a run, no passes to make)
        return [[] for _ in range(streams)]
    breaks = (observed & ~mask).numpy()
    runs = np.cumsum(breaks, axis=1) + (frames + 1) * np.arange(streams)[:, None]
    counts = np.bincount(runs[flagged], minlength=streams * (frames + 1))
    keep = flagged & (counts[runs] >= run_length)
    out = [[] for _ in range(streams)]
    for stream in np.flatnonzero(keep.any(1)).tolist():
        out[stream] = np.flatnonzero(keep[stream]).tolist()
    return out


def ess_floor_for(num_particles: int) -> float:
    """The default collapse level: ``0.01 P`` clamped to ``[1.5, 10]`` (an ESS of 10 still estimates a marginal)."""
    return min(max(1.5, 0.01 * num_particles), 10.0)


def diagnose_traces(ess, increments, resampled, injected, ancestors, observed, num_particles: int,
                    calibration: Calibration | None = None, ess_floor: float | None = None, run_length: int = 3,
                    tolerance: float = 12.0, squeeze: bool = True) -> Diagnostics:
    """Apply the two rules of the module docstring to a run's traces (all ``(B, T)``)."""
    floor = ess_floor_for(num_particles) if ess_floor is None else float(ess_floor)
    # Diagnostics read numbers off a run; a filter whose parameters are being learned carries gradients.
    ess, increments = ess.detach(), increments.detach()
    collapsed = long_runs(ess.double() < floor, observed, run_length)
    surprising = [[] for _ in collapsed]
    if calibration is not None:
        frames = increments.shape[-1]
        median, spread = calibration.median[:frames], calibration.spread[:frames]
        standard = (increments.double() - median) / spread
        # -inf (a collapse the engine was told to continue through) is the most surprising of all.
        low = (standard < -tolerance) & observed
        # The frames of the streams with enough of them (one count for every stream: a loop over 1,000 streams'
        # rows cost ~5 ms a run).
        for stream in torch.nonzero(low.sum(-1) >= run_length).flatten().tolist():
            surprising[stream] = low[stream].nonzero().flatten().tolist()
    flagged, reasons = [], []
    for low_ess, low_evidence in zip(collapsed, surprising):
        if not low_ess and not low_evidence:   # (most streams: nothing to sort or say)
            flagged.append([])
            reasons.append("")
            continue
        frames = sorted(set(low_ess) | set(low_evidence))
        flagged.append(frames)
        words = []
        if low_ess:
            words.append(f"ESS below {floor:.3g} of {num_particles} particles on {len(low_ess)} frames")
        if low_evidence:
            words.append(f"log-evidence increments more than {tolerance:g} spreads below what the model predicts "
                         f"on {len(low_evidence)} frames")
        reasons.append(" and ".join(words))
    flags = torch.tensor([bool(f) for f in flagged])
    return Diagnostics(ess, increments, resampled, injected, ancestors, observed, num_particles, flags, flagged,
                       reasons, squeeze)


def warn_if_degenerate(diagnostics: Diagnostics, stacklevel: int = 3) -> bool:
    """Issue a ``DegeneracyWarning`` when the run is flagged; returns whether it was."""
    if bool(diagnostics.flags.any()):
        warnings.warn(diagnostics.message(), DegeneracyWarning, stacklevel=stacklevel)
        return True
    return False


def calibration_from(increments: torch.Tensor, observed: torch.Tensor, minimum_spread: float = 0.5) -> Calibration:
    """Per-frame median and robust spread of increments over replicate streams ``(R, T)``.

    The spread is ``1.4826 MAD`` (the standard deviation for Gaussian increments),
    pooled over frames (replicates are few, frames many) and floored at
    ``minimum_spread`` nats, so that a model whose increments hardly vary
    (near-deterministic observations) does not turn noise into alarms.
    """
    increments = increments.detach().double()
    values = torch.where(observed, increments, torch.full_like(increments, math.nan))
    values = torch.where(torch.isfinite(values), values, torch.full_like(values, math.nan))
    median = values.nanmedian(0).values
    deviation = (values - median).abs()
    pooled = 1.4826 * float(deviation[torch.isfinite(deviation)].median()) if bool(
        torch.isfinite(deviation).any()) else 1.0
    spread = torch.full_like(median, max(pooled, minimum_spread))
    median = torch.where(torch.isfinite(median), median, torch.zeros_like(median))
    return Calibration(median, spread, int(increments.shape[0]))


__all__ = ["Calibration", "DegeneracyWarning", "Diagnostics", "REMEDIES", "calibration_from", "diagnose_traces",
           "ess_floor_for", "long_runs", "warn_if_degenerate"]
