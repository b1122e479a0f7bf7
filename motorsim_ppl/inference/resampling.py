"""Resampling schemes: normalised log-weights ``(B, P)`` -> ancestor indices ``(B, P)``.

Every scheme shares the signature ``scheme(log_weights, generator) -> ancestors``
and is unbiased: the expected number of offspring of particle ``p`` is ``P * w_p``
(Chopin & Papaspiliopoulos 2020, ch. 9). Systematic and stratified resampling
have lower variance than multinomial; residual keeps ``floor(P w_p)`` copies
deterministically and draws the rest multinomially.
"""
from __future__ import annotations

import torch


def inverse_cdf(log_weights: torch.Tensor, uniforms: torch.Tensor) -> torch.Tensor:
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
    return inverse_cdf(log_weights, uniforms.sort(-1).values)


def stratified(log_weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """One uniform per stratum ``[p/P, (p+1)/P)``."""
    batch, num = log_weights.shape
    offsets = torch.rand(batch, num, dtype=torch.float64, generator=generator, device=log_weights.device)
    grid = torch.arange(num, dtype=torch.float64, device=log_weights.device)
    return inverse_cdf(log_weights, (grid + offsets) / num)


def systematic(log_weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """A single uniform shared by all strata (the default)."""
    batch, num = log_weights.shape
    offset = torch.rand(batch, 1, dtype=torch.float64, generator=generator, device=log_weights.device)
    if batch * num >= COUNTING_MIN_SIZE:
        ancestors = _systematic_by_counting(log_weights, offset)
        if ancestors is not None:
            return ancestors
    grid = torch.arange(num, dtype=torch.float64, device=log_weights.device)
    return inverse_cdf(log_weights, (grid + offset) / num)


# From about 4,000 particles in all, counting beats the binary search of ``searchsorted``
# (2.4x at 1,000 streams x 500 particles, 5x at 100,000 particles); below, its extra ops cost more.
COUNTING_MIN_SIZE = 4096


def _systematic_by_counting(log_weights: torch.Tensor, offset: torch.Tensor) -> torch.Tensor | None:
    """Systematic ancestors in O(P), bit-identical to ``inverse_cdf`` on the grid ``v_j = (j + U) / P * c``.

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
    extra = inverse_cdf(torch.log(residuals), uniforms)  # unsorted: any prefix is an i.i.d. sample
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


def preserving(log_weights: torch.Tensor, labels: torch.Tensor, num_labels: int, threshold: float = 1e-4,
               generator: torch.Generator | None = None, power: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Resampling that keeps every hypothesis with non-negligible mass alive.

    The paper reallocates particles to the more accurate internal models; plain
    resampling also drops a hypothesis whose mass is below ``1/P`` even when it is
    far from negligible. Here each label ``k`` (e.g. the action ``i``) with mass
    ``m_k > threshold`` gets ``c_k = max(1, floor(P m_k))`` offspring plus the
    largest remainders, drawn systematically within the label in proportion to
    the weights; offspring carry weight ``m_k / c_k``, so the particle system stays
    a proper weighted sample (resampling from ``q`` with weights ``p / q``).
    Streams where the alive labels outnumber the particles fall back to
    systematic resampling.

    Shapes: ``log_weights`` and ``labels`` ``(B, P)``; returns ancestors ``(B, P)``
    and normalised log-weights ``(B, P)``.
    """
    batch, num = log_weights.shape
    weights = torch.softmax(log_weights.double(), dim=-1)
    labels = labels.long()
    true_mass = torch.zeros(batch, num_labels, dtype=torch.float64, device=weights.device).scatter_add_(
        1, labels, weights)
    alive = true_mass > threshold
    # Particle shares follow mass**power: 1 is proportional, 0 equal shares for every live label.
    share = torch.where(alive, true_mass, torch.zeros_like(true_mass)) ** power
    share = torch.where(true_mass > 0, share, torch.zeros_like(share))
    mass = share / share.sum(-1, keepdim=True)
    floor = torch.floor(mass * num)
    counts = torch.where(alive, floor.clamp_min(1.0), floor)
    # Lifting small labels to one particle can overshoot P (0.76, 0.24, 8e-4, 1e-4 of 200: 152 + 47 + 1 + 1):
    # the largest counts give the excess back, one each, rather than every label losing its guarantee.
    excess = (counts.sum(-1, keepdim=True) - num).clamp_min(0.0)
    by_count = torch.argsort(torch.argsort(counts, dim=-1, descending=True), dim=-1)
    counts = counts - ((by_count < excess) & (counts > 1)).double()
    remainder = num - counts.sum(-1, keepdim=True)
    fraction = torch.where(alive, mass * num - floor, torch.full_like(mass, -1.0))
    fraction = torch.where(counts > floor, torch.full_like(mass, -1.0), fraction)  # already topped up to 1
    rank = torch.argsort(torch.argsort(fraction, dim=-1, descending=True), dim=-1)
    counts = counts + (rank < remainder).double() * (fraction >= 0)
    feasible = (remainder >= 0).squeeze(-1) & (counts.sum(-1) == num)
    counts = torch.where(feasible.unsqueeze(-1), counts, mass * num)
    # Sort by label so the systematic grid gives every label exactly its count.
    order = torch.argsort(labels * num + torch.arange(num, device=labels.device), dim=-1)
    sorted_labels = torch.gather(labels, 1, order)
    sorted_weights = torch.gather(weights, 1, order)
    label_mass = torch.gather(true_mass, 1, sorted_labels)
    target = sorted_weights / label_mass.clamp_min(1e-300) * torch.gather(counts, 1, sorted_labels) / num
    picked = systematic(torch.log(target), generator)
    ancestors = torch.gather(order, 1, picked)
    offspring_labels = torch.gather(labels, 1, ancestors)
    log_new = torch.log(torch.gather(true_mass, 1, offspring_labels)) - torch.log(
        torch.gather(counts, 1, offspring_labels).clamp_min(1e-300))
    log_new = log_new - torch.logsumexp(log_new, -1, keepdim=True)
    uniform = torch.full_like(log_new, -torch.log(torch.tensor(float(num))).item())
    return ancestors, torch.where(feasible.unsqueeze(-1), log_new, uniform)


_inverse_cdf = inverse_cdf   # the former private spelling, for code written against it
