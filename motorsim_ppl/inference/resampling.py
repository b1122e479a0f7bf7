"""Resampling schemes: normalised log-weights ``(B, P)`` -> ancestor indices ``(B, P)``.

Every scheme shares the signature ``scheme(log_weights, generator) -> ancestors``
and is unbiased: the expected number of offspring of particle ``p`` is ``P * w_p``
(Chopin & Papaspiliopoulos 2020, ch. 9). Systematic and stratified resampling
have lower variance than multinomial; residual keeps ``floor(P w_p)`` copies
deterministically and draws the rest multinomially.
"""
from __future__ import annotations

import torch


def _inverse_cdf(log_weights: torch.Tensor, uniforms: torch.Tensor) -> torch.Tensor:
    """Ancestors for sorted ``uniforms`` ``(B, M)`` in ``[0, 1)`` against the weights' CDF."""
    weights = torch.softmax(log_weights.double(), dim=-1)
    cdf = weights.cumsum(-1)
    # Round-off can leave cdf[-1] slightly below 1: scale the uniforms onto [0, cdf[-1]).
    ancestors = torch.searchsorted(cdf, (uniforms * cdf[..., -1:]).contiguous(), right=True)
    # Below P an ancestor already has positive weight (its CDF step is > 0); only an index
    # past the end needs the clamp, so the clamp's four tensor ops run only when one occurs.
    if not bool((ancestors >= weights.shape[-1]).any()):
        return ancestors
    last_positive = ((weights > 0).long() * torch.arange(weights.shape[-1], device=weights.device)).amax(-1)
    return torch.minimum(ancestors, last_positive.unsqueeze(-1))


def multinomial(log_weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Independent draws: ``P`` sorted uniforms (via sorted exponential spacings)."""
    batch, num = log_weights.shape
    uniforms = torch.rand(batch, num, dtype=torch.float64, generator=generator, device=log_weights.device)
    return _inverse_cdf(log_weights, uniforms.sort(-1).values)


def stratified(log_weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One uniform per stratum ``[p/P, (p+1)/P)``."""
    batch, num = log_weights.shape
    offsets = torch.rand(batch, num, dtype=torch.float64, generator=generator, device=log_weights.device)
    grid = torch.arange(num, dtype=torch.float64, device=log_weights.device)
    return _inverse_cdf(log_weights, (grid + offsets) / num)


def systematic(log_weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """A single uniform shared by all strata (the default)."""
    batch, num = log_weights.shape
    offset = torch.rand(batch, 1, dtype=torch.float64, generator=generator, device=log_weights.device)
    if batch * num >= COUNTING_MIN_SIZE:
        ancestors = _systematic_by_counting(log_weights, offset)
        if ancestors is not None:
            return ancestors
    grid = torch.arange(num, dtype=torch.float64, device=log_weights.device)
    return _inverse_cdf(log_weights, (grid + offset) / num)


# From about 4,000 particles in all, counting beats the binary search of ``searchsorted``
# (2.4x at 1,000 streams x 500 particles, 5x at 100,000 particles); below, its extra ops cost more.
COUNTING_MIN_SIZE = 4096


def _systematic_by_counting(log_weights: torch.Tensor, offset: torch.Tensor) -> torch.Tensor | None:
    """Systematic ancestors in O(P), bit-identical to ``_inverse_cdf`` on the grid ``v_j = (j + U) / P * c``.

    ``searchsorted`` gives ``a_j = #{k : cdf_k <= v_j}``. Since ``v_j`` rises with
    ``j``, ``a_j = #{k : m_k <= j}`` with ``m_k = #{j : v_j < cdf_k}``: one count per
    particle, found by inverting the grid and then corrected against ``v`` computed
    exactly as the search path computes it, so round-off cannot move an ancestor.
    Returns ``None`` (use the search) for non-finite weights or if the correction
    has not settled after a few rounds.
    """
    batch, num = log_weights.shape
    weights = torch.softmax(log_weights.double(), dim=-1)
    cdf = weights.cumsum(-1)
    total = cdf[..., -1:]
    if not bool(torch.isfinite(cdf).all()) or not bool((total > 0).all()):
        return None

    def grid_value(j):
        return ((j + offset) / num) * total

    first = torch.ceil(cdf / total * num - offset).clamp_(0, num)
    for _ in range(4):
        too_high = (first > 0) & (grid_value(first - 1) >= cdf)
        too_low = (first < num) & (grid_value(first) < cdf)
        if not bool((too_high | too_low).any()):
            break
        first = first - too_high.double() + too_low.double()
    else:
        return None
    starts = torch.zeros(batch, num + 1, dtype=torch.int64, device=weights.device)
    starts.scatter_add_(1, first.long(), torch.ones(batch, num, dtype=torch.int64, device=weights.device))
    ancestors = starts[:, :num].cumsum(-1)
    if not bool((ancestors >= num).any()):
        return ancestors
    last_positive = ((weights > 0).long() * torch.arange(num, device=weights.device)).amax(-1)
    return torch.minimum(ancestors, last_positive.unsqueeze(-1))


def residual(log_weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """``floor(P w)`` deterministic copies, the remainder by multinomial draws on the residuals."""
    batch, num = log_weights.shape
    weights = torch.softmax(log_weights.double(), dim=-1)
    copies = torch.floor(weights * num).long()
    remainder = num - copies.sum(-1, keepdim=True)
    residuals = weights * num - copies
    # Streams whose weights are exact multiples of 1/P have no remainder; keep their residuals proper.
    residuals = torch.where(remainder > 0, residuals, torch.ones_like(residuals))
    uniforms = torch.rand(batch, num, dtype=torch.float64, generator=generator, device=weights.device)
    extra = _inverse_cdf(torch.log(residuals), uniforms)  # unsorted: any prefix is an i.i.d. sample
    keep = torch.arange(num, device=weights.device).unsqueeze(0) < remainder
    counts = copies + torch.zeros_like(copies).scatter_add_(1, extra, keep.long())
    return torch.repeat_interleave(torch.arange(num, device=weights.device).repeat(batch),
                                   counts.flatten()).reshape(batch, num)


SCHEMES = {"multinomial": multinomial, "stratified": stratified, "systematic": systematic, "residual": residual}


def get_scheme(scheme):
    """A scheme by name, or a user callable with the same signature."""
    if callable(scheme):
        return scheme
    if scheme not in SCHEMES:
        from ..errors import ModelError

        raise ModelError(f"unknown resampling scheme {scheme!r}; choose one of {sorted(SCHEMES)} or pass a callable")
    return SCHEMES[scheme]


def effective_sample_size(log_weights: torch.Tensor) -> torch.Tensor:
    """``1 / sum w^2`` of the normalised weights, ``(B, P) -> (B,)``."""
    weights = torch.softmax(log_weights.double(), dim=-1)
    return 1.0 / (weights * weights).sum(-1)
