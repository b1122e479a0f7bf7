"""Per-hypothesis evidence from a particle filter: ``res.log_evidence_by(name)`` for SMC results.

For a static discrete latent ``i`` (it keeps its slice-0 value), the particles
carrying ``i = v`` estimate the joint evidence of that hypothesis. With
``Z_hat_t`` the filter's evidence estimate ``prod_{s <= t} sum_n w_{s-1,n} g_{s,n}``
and ``pi_hat_t(v) = sum_{n: i_n = v} w_{t,n}`` the weight of those particles
after frame ``t``,

    Z_hat_t * pi_hat_t(v) = Z_hat_{t-1} * sum_{n: i_n = v} w_{t-1,n} g_{t,n}

is the standard SMC estimate of the unnormalised integral ``p(z_0:t, i = v)``
and is **unbiased** for it (Del Moral 2004, Thm 7.4.2: ``Z_hat_t`` times a
weighted particle average is unbiased for the unnormalised target's integral
of any bounded function, here the indicator ``1[i = v]``). Dividing by the
exact prior ``p(i = v)`` (computed from the declaration, not from the particle
fractions) gives

    log p_hat(z_0:t | i = v) = log Z_hat_t + log pi_hat_t(v) - log p(i = v),

whose exponential is unbiased for ``p(z_0:t | i = v)``. The logarithm is biased
downwards (Jensen: ``E[log p_hat] <= log p``), by about half the relative variance
of ``p_hat``, which grows like ``1 / N_v`` with ``N_v`` the effective number of
particles carrying ``v`` -- so a hypothesis the data disfavour, holding few
particles, is the most biased and the noisiest. The unbiasedness needs the
particle weights to be proper importance weights: it does not hold after
novelty re-injection (particles drawn from a new prior mid-run), and reading
the estimate from such a run is a ``ModelError``.

A value with positive prior but no particle weight left (every particle
carrying it was resampled away or weighted zero) has the estimate ``0``: its
evidence reads ``-inf`` and a ``RuntimeWarning`` names the value and the first
frame and says how to keep it (more particles, ``preserve=name``). A value the
prior rules out reads ``-inf`` silently, as for the exact engines. No NaN.

Shapes: ``(B, T, K)`` per name, float64.
"""
from __future__ import annotations

import math
import warnings

import torch

from ..errors import ModelError
from .results import LazyTable


class ParticleEvidence(LazyTable):
    """``{name: (B, T, K)}`` estimated cumulative ``log p(obs_0:t | name = v)``, computed when read.

    Parameters
    ----------
    marginals : ``{name: (B, T, K)}`` the filter's weighted marginals ``pi_hat_t``.
    increments : ``(B, T)`` log-evidence increments of the filter.
    log_priors : ``{name: (K,)}`` exact prior ``log p(name = v)`` of the static discrete latents.
    injected : whether novelty re-injection moved particles during the run.
    """

    def __init__(self, marginals: dict, increments: torch.Tensor, log_priors: dict, injected: bool = False):
        super().__init__()
        self.marginals, self.increments, self.injected = marginals, increments, injected
        self.log_priors = {n: p for n, p in log_priors.items() if n in marginals}
        self.names = tuple(self.log_priors)

    def __getitem__(self, name):
        if self.injected and name in self.names:
            raise ModelError(f"log_evidence_by({name!r}): novelty re-injection drew particles from a new prior "
                             f"during this run, so the particle weights no longer estimate p(obs | {name}); run "
                             f"without novelty= for per-hypothesis evidence")
        return super().__getitem__(name)

    def _compute(self, name: str) -> torch.Tensor:
        weight = self.marginals[name].double()                           # (B, T, K)
        prior = self.log_priors[name].to(weight.device)                  # (K,)
        total = torch.cumsum(self.increments.double(), -1).unsqueeze(-1)  # (B, T, 1)
        possible = torch.isfinite(prior)
        lost = (weight <= 0) & possible
        if bool(lost.any()):
            stream, frame, value = (int(i) for i in lost.nonzero()[0])
            warnings.warn(f"log_evidence_by({name!r}): no particle carries {name} = {value} from frame {frame} "
                          f"(stream {stream}) on; its evidence reads -inf there. Use more particles or compile "
                          f"with preserve={name!r} to keep every hypothesis", RuntimeWarning, stacklevel=7)
        log_weight = torch.log(weight.clamp_min(0.0))
        estimate = total + log_weight - torch.where(possible, prior, torch.zeros_like(prior))
        keep = possible & (weight > 0) & ~torch.isnan(estimate)
        return torch.where(keep, estimate, torch.full_like(estimate, -math.inf))


__all__ = ["ParticleEvidence"]
