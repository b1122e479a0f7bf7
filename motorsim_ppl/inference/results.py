"""One result type for every engine (SMC, Kalman bank, discrete forward, IMM).

Fields are spelled out and shared, so a comparison of methods is field by field:
``marginal(name)`` ``(T, K)``, ``mean(name)`` ``(T, D)``, ``cov(name)`` ``(T, D, D)``,
``log_evidence`` scalar, ``log_evidence_increments`` ``(T,)``, ``ess`` ``(T,)``,
``resampled`` ``(T,)``, ``active_models(name)`` ``(T,)``; with ``B`` streams every
shape gains a leading ``B`` (a single stream is squeezed). A node that does not
exist in slice 0 (e.g. a control ``u`` whose CPD needs ``x[t-1]``) reads ``NaN``
at frame 0: it is undefined there, not unknown.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from ..errors import ModelError
from .diagnostics import Diagnostics, diagnose_traces


@dataclass
class FilterResult:
    marginals: dict[str, torch.Tensor]       # (B, T, K)
    means: dict[str, torch.Tensor]           # (B, T, D)
    covs: dict[str, torch.Tensor]            # (B, T, D, D)
    active: dict[str, torch.Tensor]          # (B, T) number of values holding a particle
    log_evidence_increments: torch.Tensor    # (B, T) float64
    ess_trace: torch.Tensor                  # (B, T)
    resampled_trace: torch.Tensor            # (B, T) bool
    squeeze: bool = True
    method: str = "smc"
    injections: list = field(default_factory=list)
    extras: dict = field(default_factory=dict)
    log_evidence_total: torch.Tensor | None = None   # (B,) as accumulated online (same bits as the state's)
    # Per-hypothesis evidence: {name: (B, T, K)} cumulative log p(obs_0:t | name = v) (exact engines fill it).
    log_evidence_by_value: Mapping[str, torch.Tensor] = field(default_factory=dict)

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_history(cls, history: list, squeeze: bool, method: str) -> FilterResult:
        def stack(kind):
            names = {n for state in history for n in state.summary.get(kind, {})}
            out = {}
            for name in names:
                template = next(s.summary[kind][name] for s in history if name in s.summary.get(kind, {}))
                filler = torch.full_like(template, math.nan if template.is_floating_point() else 0)
                out[name] = torch.stack([s.summary[kind].get(name, filler) for s in history], dim=1)
            return out

        def info(key, default):
            return torch.stack([s.info.get(key, default(s)) for s in history], dim=1)

        injections = []
        for state in history:
            for record in state.info.get("injections", []):
                injections.append(record)
        # Per-frame novelty traces (B, T), when a novelty detector ran (inference/novelty.py).
        extras = {}
        for key, fill in (("novelty_score", math.nan), ("novelty_fired", False)):
            if any(key in s.info for s in history):
                extras[key] = info(key, lambda s, fill=fill: torch.full((s.streams,), fill))
        extras.update(diagnostic_traces(history))
        return cls(marginals=stack("marginal"), means=stack("mean"), covs=stack("cov"), active=stack("active"),
                   log_evidence_increments=info("log_increment", lambda s: torch.zeros(s.streams)),
                   ess_trace=info("ess", lambda s: torch.full((s.streams,), float(s.num_particles))),
                   resampled_trace=info("resampled", lambda s: torch.zeros(s.streams, dtype=torch.bool)),
                   squeeze=squeeze, method=method, injections=injections, extras=extras,
                   log_evidence_total=history[-1].log_evidence.clone())

    # -- access -------------------------------------------------------------------
    def _get(self, table: dict, name: str, what: str):
        if name not in table:
            raise ModelError(f"no {what} for node {name!r} in this result; available: {sorted(table)}")
        value = table[name]
        return value[0] if self.squeeze else value

    def _squeeze(self, value):
        return value[0] if self.squeeze else value

    def marginal(self, name: str) -> torch.Tensor:
        """Filtering marginal ``p(name_t | obs_0:t)`` of a discrete node: ``(T, K)``."""
        return self._get(self.marginals, name, "marginal (discrete nodes only)")

    def mean(self, name: str) -> torch.Tensor:
        """Filtering mean of a real node: ``(T, D)``."""
        return self._get(self.means, name, "mean (real nodes only)")

    def cov(self, name: str) -> torch.Tensor:
        """Filtering covariance of a real node: ``(T, D, D)``."""
        return self._get(self.covs, name, "covariance (real nodes only)")

    def active_models(self, name: str) -> torch.Tensor:
        """How many values of a discrete node hold at least one particle: ``(T,)``."""
        return self._get(self.active, name, "active-model count (discrete nodes only)")

    def log_evidence_by(self, name: str) -> torch.Tensor:
        """Cumulative ``log p(obs_0:t | name = v)``: ``(T, K)`` [or ``(B, T, K)``], float64.

        Exact for the Kalman bank and discrete forward filtering, for a static discrete
        latent ``name``; the other discrete latents are marginalised under their prior
        given ``name = v``. For a discrete latent that changes over time (discrete forward
        filtering), the evidence is conditional on the frame's own value, ``name_t = v``.
        A value the prior rules out reads ``-inf``. Bayes factors and
        leave-one-out need one run: ``log_evidence_by("i")[-1, a] - log_evidence_by("i")[-1, b]``.

        A particle filter (``msp.compile(...).run``) gives an estimate for its static discrete
        latents, ``log Z_hat_t + log pi_hat_t(v) - log p(name = v)`` from the weight
        ``pi_hat_t(v)`` of the particles carrying ``v``: unbiased for ``p(obs_0:t | name = v)``,
        biased downwards in the log by about ``Var / 2`` (``1 / N_v``); a value that lost every
        particle reads ``-inf`` with a warning (``inference/particle_evidence.py``).
        """
        return self._get(self.log_evidence_by_value, name, "per-value evidence (static discrete latents: exact "
                                                           "engines, or an estimate from a particle filter)")

    @property
    def log_evidence(self) -> torch.Tensor:
        """``log p(obs_0:T-1)`` (estimate for SMC): scalar or ``(B,)``, float64."""
        total = self.log_evidence_total
        return self._squeeze(self.log_evidence_increments.sum(-1) if total is None else total)

    @property
    def ess(self) -> torch.Tensor:
        return self._squeeze(self.ess_trace)

    @property
    def resampled(self) -> torch.Tensor:
        return self._squeeze(self.resampled_trace)

    @property
    def num_frames(self) -> int:
        return int(self.log_evidence_increments.shape[1])

    # -- diagnostics (inference/diagnostics.py) ------------------------------------------
    @property
    def diagnostics(self) -> Diagnostics:
        """Per-frame ESS, evidence increments, resampling/injection events, distinct ancestors, degeneracy flag.

        For SMC the degeneracy rules of ``inference/diagnostics.py`` apply (weight collapse; with a
        calibration from ``msp.diagnose``, evidence outside the model's predictive). Exact engines
        never degenerate: their flag is always ``False``.
        """
        attached = self.extras.get("diagnostics")
        if attached is not None:
            return attached
        streams, frames = self.log_evidence_increments.shape
        observed = self.extras.get("observed")
        if observed is None:
            observed = torch.ones(streams, frames, dtype=torch.bool)
        injected = self.extras.get("novelty_fired")
        if injected is None:   # (made only where no detector ran: every run reads its diagnostics)
            injected = torch.zeros(streams, frames, dtype=torch.bool)
        num_particles = int(self.extras.get("num_particles", 0))
        diagnostics = diagnose_traces(self.ess_trace, self.log_evidence_increments, self.resampled_trace, injected,
                                      self.extras.get("distinct_ancestors"), observed, num_particles,
                                      squeeze=self.squeeze)
        if not self.method.startswith("smc"):
            diagnostics.flags = torch.zeros(streams, dtype=torch.bool)
            diagnostics.flagged = [[] for _ in range(streams)]
            diagnostics.reasons = ["" for _ in range(streams)]
        self.extras["diagnostics"] = diagnostics
        return diagnostics


class LazyTable(Mapping):
    """A read-only ``{name: value}`` whose values are computed when first read, then kept.

    Subclasses give ``names`` (the keys, in order) and ``_compute(name)``; exact engines use it for
    per-value evidence tables, which a run over many configurations need not pay for unless read.
    """

    names: tuple = ()

    def __init__(self):
        self.cache: dict = {}

    def __iter__(self):
        return iter(self.names)

    def __len__(self):
        return len(self.names)

    def __getitem__(self, name):
        if name not in self.names:
            raise KeyError(name)
        if name not in self.cache:
            self.cache[name] = self._compute(name)
        return self.cache[name]

    def _compute(self, name):
        raise NotImplementedError


def distinct(ancestors: torch.Tensor) -> torch.Tensor:
    """How many different indices each stream's ancestor vector holds: ``(B, P)`` -> ``(B,)``."""
    hit = torch.zeros(ancestors.shape, dtype=torch.bool).scatter_(1, ancestors.long(), True)
    return hit.sum(-1)


def diagnostic_traces(history: list) -> dict:
    """``observed`` ``(B, T)`` bool, ``distinct_ancestors`` ``(B, T)`` and ``num_particles`` from the step infos."""
    out: dict = {"num_particles": history[0].num_particles}
    if all("observed" in s.info for s in history):
        out["observed"] = torch.stack([s.info["observed"] for s in history], 1)
    if all("ancestors" in s.info for s in history):
        counts = []
        for state in history:
            ancestors = state.info["ancestors"]
            hosts = state.info.get("novelty_ancestors")
            counts.append(distinct(ancestors if hosts is None else torch.gather(hosts, 1, ancestors)))
        out["distinct_ancestors"] = torch.stack(counts, 1)
    return out
