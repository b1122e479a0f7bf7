"""``IMMBank``: the IMM filter (APPROXIMATE) on the Kalman bank's planned maps, batched in numpy.

``msp.exact(net, approximate=True)`` on a switching linear-Gaussian model (``Sticky``
goals) returns it where it applies; the recursion is ``inference/imm_bank.py``.
"""
from __future__ import annotations

import numpy as np
import torch

from ..graph.dbn import DBN
from ..inference.bank_results import Readouts
from ..inference.results import FilterResult
from .exact_bank import KalmanBank


class IMMBank(KalmanBank):
    """The interacting-multiple-model filter (APPROXIMATE) on the bank's planned maps (``inference/imm_bank.py``).

    Every joint value of the discrete latents is a mode; the discrete transition is the IMM's
    mixing step. numpy, batched over streams and modes; ``method == "imm_approximate"``.
    """

    method = "imm_approximate"
    approximate = True

    def __init__(self, net: DBN, log_transition: torch.Tensor, dtype=torch.float64):
        super().__init__(net, dtype=dtype, backend="numpy", switching=True)
        self.log_transition = log_transition.to(torch.float64)
        self.num_modes = self.num_configs

    def _filter(self, observations: dict):
        """``(IMMFiltered, step maps, streams, squeeze, frames)`` of a run (``inference/imm_bank.imm_filter``)."""
        from ..inference.imm_bank import imm_filter

        z, mask, _, _, streams, squeeze, frames = self.observation_arrays(observations)
        maps = [tuple(self.as_backend(m) for m in (s.transition, s.offset, s.noise_factor))
                for s in (self.first, self.static_step)]
        filtered = imm_filter(maps[0], maps[1], self.as_backend(self.plan.log_prior),
                              self.log_transition.numpy(), z, mask.transpose(1, 0, 2), self.plan.num_observed,
                              self.plan.first_absent)
        return filtered, maps[1], streams, squeeze, frames

    def _package(self, modes, streams: int, frames: int, squeeze: bool, method: str) -> FilterResult:
        """The shared ``FilterResult`` of per-mode weights and moments ``modes`` (an ``IMMFiltered``)."""
        values = {n: v.expand(frames, -1) for n, v in self.plan.configurations.items()}
        readouts = Readouts(self, np.arange(streams), np.arange(self.num_modes), values)
        readouts.add(0, frames, np.exp(modes.log_weights), modes.mean, modes.cov)   # one covariance class per mode
        marginals, means, covs, active, _ = readouts.finish()
        increments = torch.from_numpy(np.ascontiguousarray(modes.log_increments.T))
        nan = torch.full(increments.shape, float("nan"), dtype=torch.float64)
        return FilterResult(marginals=marginals, means=means, covs=covs, active=active,
                            log_evidence_increments=increments, ess_trace=nan,
                            resampled_trace=torch.zeros(increments.shape, dtype=torch.bool), squeeze=squeeze,
                            method=method)

    def run(self, observations: dict, progress: bool = False) -> FilterResult:
        """Filter whole sequences ``{name: (T, ...) or (B, T, ...)}``; ``ess`` is NaN (no particles)."""
        filtered, _, streams, squeeze, frames = self._filter(observations)
        return self._package(filtered, streams, frames, squeeze, self.method)

    def smooth(self, observations: dict, progress: bool = False, backward: str = "expectation_correction"
               ) -> FilterResult:
        """Smoothed ``p(n_t | obs_0:T-1)`` and moments by a backward pass over the IMM's per-mode Gaussians
        (APPROXIMATE, as the filter; ``inference/imm_bank.imm_smooth``): ``backward`` is
        ``"expectation_correction"`` (Barber 2006, default) or ``"kim"`` (Kim 1994). The filter's
        log-evidence; ``method == "imm_approximate_smoothed"``.

        Where the IMM is exact (one mode, or modes that never switch) it equals the Kalman bank's RTS smoother.
        """
        from ..inference.imm_bank import imm_smooth

        filtered, step, streams, squeeze, frames = self._filter(observations)
        smoothed = imm_smooth(filtered, step, self.log_transition.numpy(), self.plan.num_observed, backward)
        return self._package(smoothed, streams, frames, squeeze, f"{self.method}_smoothed")


__all__ = ["IMMBank"]
