"""The interacting-multiple-model filter: an APPROXIMATE deterministic baseline.

For a switching linear-Gaussian model (discrete modes ``k`` that change over
time, e.g. a ``Sticky`` goal, with linear-Gaussian real nodes given the mode),
the exact filter is a mixture of ``K^t`` Gaussians: exponential in time. The IMM
filter (Blom & Bar-Shalom 1988) keeps one Gaussian per mode and, before each
step, *merges* the ``K`` Gaussians arriving in mode ``j`` into one by moment
matching. It is therefore **approximate**, which its name says: its marginals
and log-evidence are not exact and should be compared as a baseline, never used
as ground truth (``msp.exact`` refuses such models for that reason).

One step, with ``w_i = p(k_{t-1} = i | z_0:t-1)`` and per-mode Gaussians ``(m_i, P_i)``::

    c_j      = sum_i T_ij w_i                               predicted mode probability
    mu_ij    = T_ij w_i / c_j                               mixing weights
    m0_j     = sum_i mu_ij m_i,   P0_j = sum_i mu_ij (P_i + (m_i - m0_j)(m_i - m0_j)^T)
    L_j      = p(z_t | k_t = j, N(m0_j, P0_j))              one Kalman step per mode
    w'_j     ∝ c_j L_j,           log p(z_t | z_0:t-1) ≈ log sum_j c_j L_j

The per-mode Kalman step is the Rao-Blackwellised slice program run once per
joint configuration of the discrete latents (as in the exact Kalman bank), so
missing (``NaN``) frames predict without updating and covariances stay
symmetric positive-definite. Nothing here imports ``motorsim_ppl.graph``;
``motorsim_ppl.compiler.exact`` builds the program and the transition matrix.

Shapes: ``B`` streams, ``K`` joint mode configurations, ``N`` carried real dims:
weights ``(B, K)``, means ``(B, K, N)``, covariances ``(B, K, N, N)``,
``log_transition`` ``(K, K)`` indexed ``[previous, current]``.
"""
from __future__ import annotations

import math

import torch

from ..errors import InferenceError
from .results import FilterResult
from .smc import FilterState, Particles


def mix_modes(log_weights: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor, log_transition: torch.Tensor):
    """IMM interaction: ``(log c (B, K), mixed mean (B, K, N), mixed cov (B, K, N, N))``.

    A mode no previous mode can reach (``c_j = 0``) keeps its own Gaussian: its
    weight is zero, so any finite Gaussian serves and none divides by zero.
    """
    log_joint = log_weights.unsqueeze(-1) + log_transition.unsqueeze(0)            # (B, i, j)
    log_predicted = torch.logsumexp(log_joint, dim=1)                               # (B, j)
    reachable = torch.isfinite(log_predicted)
    safe = torch.where(reachable, log_predicted, torch.zeros_like(log_predicted))
    mix = torch.exp(log_joint - safe.unsqueeze(1))
    own = torch.eye(mix.shape[-1], dtype=mix.dtype, device=mix.device).expand_as(mix)
    mix = torch.where(reachable.unsqueeze(1), mix, own)
    mixed_mean = torch.einsum("bij,bin->bjn", mix, mean)
    spread = mean.unsqueeze(2) - mixed_mean.unsqueeze(1)                            # (B, i, j, N)
    mixed_cov = torch.einsum("bij,binm->bjnm", mix, cov) + torch.einsum("bij,bijn,bijm->bjnm", mix, spread, spread)
    return log_predicted, mixed_mean, 0.5 * (mixed_cov + mixed_cov.transpose(-1, -2))


class IMMApproximate:
    """Interacting-multiple-model filter (approximate); see the module docstring.

    Parameters
    ----------
    program : a Rao-Blackwellised slice program with one "particle" per joint
        configuration of the discrete latents: allocated at slice 0, then held
        (``Persist``) by the step plan, since the switching is the mixing step here.
    log_transition : ``(K, K)`` log-probabilities ``log p(k_t = j | k_{t-1} = i)`` of the configurations.

    ``run`` returns the shared ``FilterResult``; ``method`` is ``"imm_approximate"``
    and ``ess`` is ``NaN`` (no particles).
    """

    method = "imm_approximate"
    approximate = True

    def __init__(self, program, log_transition: torch.Tensor):
        self.program = program
        self.log_transition = log_transition.to(torch.float64)
        self.num_modes = int(log_transition.shape[0])

    def _step(self, state: FilterState, frame, generator, log_predicted):
        propagation = self.program.propagate(state, frame, generator)
        log_joint = log_predicted + torch.nan_to_num(propagation.log_increment.double(), nan=-math.inf)
        log_normaliser = torch.logsumexp(log_joint, -1)
        if not bool(torch.isfinite(log_normaliser).all()):
            stream = int((~torch.isfinite(log_normaliser)).nonzero()[0])
            raise InferenceError(f"frame {state.t}: no mode of the IMM filter explains the observation of stream "
                                 f"{stream}; check the observation at frame {state.t} or widen the noise")
        return propagation.particles, log_joint - log_normaliser.unsqueeze(-1), log_normaliser

    def run(self, observations: dict, progress: bool = False) -> FilterResult:
        """Filter whole sequences ``{name: (T, ...) or (B, T, ...)}``."""
        frames, streams, squeeze, num_frames = self.program.split_frames(observations)
        generator = torch.Generator().manual_seed(0)   # draws only missing discrete observations
        modes = self.num_modes
        state = FilterState(t=0, streams=streams, num_particles=modes, particles=None,
                            log_weights=torch.zeros(streams, modes, dtype=torch.float64),
                            log_evidence=torch.zeros(streams, dtype=torch.float64),
                            generator_state=generator.get_state(), squeeze=squeeze)
        # Slice 0: uniform weights over the allocated configurations; the program adds
        # log p(k) - log q(k) with q = 1/K, so the weights become the exact prior.
        log_predicted = torch.full((streams, modes), -math.log(modes), dtype=torch.float64)
        summaries, log_increments = [], []
        for t in range(num_frames):
            particles, log_weights, log_normaliser = self._step(state, frames(t), generator, log_predicted)
            summaries.append(self.program.summarise(particles, log_weights))
            log_increments.append(log_normaliser)
            log_predicted, mean, cov = mix_modes(log_weights, *particles.gaussian, self.log_transition)
            state = FilterState(t=t + 1, streams=streams, num_particles=modes,
                                particles=Particles(particles.values, (mean, cov), particles.layout),
                                log_weights=log_weights, log_evidence=state.log_evidence + log_normaliser,
                                generator_state=generator.get_state(), squeeze=squeeze)
        return self._result(summaries, torch.stack(log_increments, 1), squeeze)

    def _result(self, summaries: list, log_increments: torch.Tensor, squeeze: bool) -> FilterResult:
        def stack(kind):
            names = {n for s in summaries for n in s[kind]}
            out = {}
            for name in names:
                template = next(s[kind][name] for s in summaries if name in s[kind])
                filler = torch.full_like(template, math.nan if template.is_floating_point() else 0)
                out[name] = torch.stack([s[kind].get(name, filler) for s in summaries], 1)
            return out

        nan = torch.full(log_increments.shape, math.nan, dtype=torch.float64)
        return FilterResult(marginals=stack("marginal"), means=stack("mean"), covs=stack("cov"),
                            active=stack("active"), log_evidence_increments=log_increments, ess_trace=nan,
                            resampled_trace=torch.zeros(log_increments.shape, dtype=torch.bool), squeeze=squeeze,
                            method=self.method)


__all__ = ["IMMApproximate", "mix_modes"]
