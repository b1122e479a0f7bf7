"""What every online filter state reads out: the current frame's summaries.

Shapes: a discrete node's marginal ``(K,)`` [or ``(B, K)``], a real node's mean ``(D,)`` and covariance
``(D, D)`` [or ``(B, D)``, ``(B, D, D)``]; a single stream (``squeeze``) drops ``B``.
"""
from __future__ import annotations

import torch


class SummaryReadout:
    """Mixin for states holding ``summary = {"marginal" | "mean" | "cov": {name: tensor}}`` and ``squeeze``."""

    summary: dict
    squeeze: bool

    def _squeezed(self, value):
        return value[0] if self.squeeze and value is not None else value

    def marginal(self, name: str) -> torch.Tensor:
        """Filtering marginal ``p(name_t | obs_0:t)``: ``(K,)`` or ``(B, K)``."""
        return self._squeezed(self.summary["marginal"][name])

    def mean(self, name: str) -> torch.Tensor:
        """Filtering mean of real node ``name``: ``(D,)`` or ``(B, D)``."""
        return self._squeezed(self.summary["mean"][name])

    def cov(self, name: str) -> torch.Tensor:
        """Filtering covariance of real node ``name``: ``(D, D)`` or ``(B, D, D)``."""
        return self._squeezed(self.summary["cov"][name])
