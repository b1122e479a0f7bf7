"""Linear-Gaussian block kernels shared by the Kalman bank, the IMM filter, the
optimal proposal and Rao-Blackwellised SMC, in square-root (factor) form.

A *block* stacks the real nodes of one slice into a vector ``y`` of size ``N``:

    y = M y + C y_prev + c + e,      e ~ N(0, G G^T),   y_prev ~ N(m, R R^T)

with ``M`` strictly lower-triangular (the block is in topological order), ``C``
mapping the previous slice's carried Gaussian, ``c`` the contribution of
everything already known (discrete parents, sampled real parents, inputs) and
``G`` the noise factor (block-diagonal, one block per node; any square root of
the noise covariance, singular allowed: a zero block is a deterministic node).
With ``L = I - M`` (unit lower-triangular)::

    mean(y)  = L^{-1} (C m + c)                                  ``block_mean``
    cov(y)   = F F^T,   F = L^{-1} [C R, G]                      ``block_factor``

Conditioning on the observed components ``o`` (latent ``a``) never forms a
covariance difference or an inverse: with the rows of ``F`` put observed first,
an LQ factorisation ``P F = T Q`` (``T`` lower-triangular, ``Q`` orthonormal
rows, computed as the QR of ``(P F)^T``) gives

    T = [[T_oo, 0], [T_ao, T_aa]],   cov(o) = T_oo T_oo^T,  cov(a, o) = T_ao T_oo^T,
    w = T_oo^{-1} (value - mean_o)                               whitened residual (triangular solve)
    mean(a | o) = mean_a + T_ao w,   cov(a | o) = T_aa T_aa^T    (PSD by construction)
    log p(o) = -1/2 (|w|^2 + 2 sum log|diag T_oo| + n_o log 2 pi)

(Kaminski, Bryson & Schmidt 1971; the array square-root filter of Kailath,
Sayed & Hassibi 2000, ch. 12). Rounding then acts on factors, whose condition
number is the square root of the covariance's: a prior sd of 1e6 seen by
sensors of sd 0.1 keeps a relative error near machine precision, where the
covariance form ``S_aa - S_ao S_oo^{-1} S_oa`` cancels catastrophically.

Shapes: leading dims ``S`` (``(B, P)`` in SMC, ``(B, K)`` in a Kalman bank);
``M`` ``S' + (N, N)``, ``C`` ``S' + (N, N_prev)``, ``c`` ``S + (N,)``, factors
``S' + (N, K)``. The covariance part may lack the particle dims (``S'``
broadcastable to ``S``): a covariance shared by all particles is factored once,
and only the means run per particle. Everything computes in float64.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch

DOUBLE = torch.float64
# Floor on |diag T_oo|: an observed component with zero variance (a noiseless
# sensor of a deterministic quantity) gets a finite, vanishing likelihood width
# instead of a division by zero.
_DIAGONAL_FLOOR = 1e-150


class BlockPosterior(NamedTuple):
    mean: torch.Tensor            # S + (N_latent,)
    cov: torch.Tensor             # S' + (N_latent, N_latent)
    log_likelihood: torch.Tensor  # S, log p(observed components | everything before)
    factor: torch.Tensor | None = None   # S' + (N_latent, N_latent), cov = factor factor^T


def psd_factor(cov: torch.Tensor) -> torch.Tensor:
    """A square root ``R`` with ``R R^T = cov`` for a symmetric PSD ``cov`` ``S + (N, N)``.

    Cholesky where it succeeds (``R`` lower-triangular); a singular matrix (rank-
    deficient noise, a deterministic node) falls back to the eigen-factor
    ``U sqrt(max(lambda, 0))``, which is exact for PSD input, not a jittered guess.
    """
    cov = cov.to(DOUBLE)
    chol, info = torch.linalg.cholesky_ex(cov)
    if not bool((info > 0).any()):
        return chol
    values, vectors = torch.linalg.eigh(0.5 * (cov + cov.transpose(-1, -2)))
    eigen = vectors * values.clamp_min(0.0).sqrt().unsqueeze(-2)
    return torch.where((info > 0)[..., None, None], eigen, chol)


def _broadcast(*shapes) -> tuple:
    """``torch.broadcast_shapes`` for plain tuples, without its per-call overhead (it runs every step)."""
    size = max(len(shape) for shape in shapes)
    out = [1] * size
    for shape in shapes:
        for position, extent in enumerate(shape, size - len(shape)):
            if extent != 1:
                out[position] = extent
    return tuple(out)


def _is_shared(matrix: torch.Tensor) -> bool:
    """True when ``matrix`` ``S' + (n, k)`` has no leading dim above 1 (one matrix for every mean)."""
    return all(extent == 1 for extent in matrix.shape[:-2])


def apply_matrix(matrix: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """``matrix @ vectors`` for vectors ``S + (k,)`` and ``matrix`` ``S' + (n, k)`` -> ``S + (n,)`` (broadcast).

    A shared matrix is applied as one ``(…, k) @ (k, n)`` product instead of a batch of
    matrix-vector products.
    """
    if _is_shared(matrix):
        product = vectors @ matrix.reshape(matrix.shape[-2:]).transpose(-1, -2)
        lead = _broadcast(matrix.shape[:-2], vectors.shape[:-1])
        return product.expand(*lead, matrix.shape[-2]) if product.dim() - 1 != len(lead) else product
    return (matrix @ vectors.unsqueeze(-1)).squeeze(-1)


def solve_lower(lower: torch.Tensor, rhs: torch.Tensor, unitriangular: bool = False) -> torch.Tensor:
    """``lower^{-1} rhs`` for vectors ``rhs`` ``S + (n,)`` and a triangular ``lower`` ``S' + (n, n)``.

    Where ``lower`` is shared along a dim of ``S`` (size 1 in ``S'``), those
    right-hand sides become columns of one solve instead of copies of the matrix.
    """
    num = lower.shape[-1]
    lead = _broadcast(lower.shape[:-2], rhs.shape[:-1])
    if _is_shared(lower):
        # Rows x_i = (L^{-1} b_i)^T solve X L^T = B: one triangular solve for every mean at once.
        flat = rhs.reshape(-1, num)
        solved = torch.linalg.solve_triangular(lower.reshape(num, num).transpose(-1, -2), flat, upper=True,
                                               left=False, unitriangular=unitriangular)
        return solved.reshape(rhs.shape).expand(*lead, num)
    matrix_lead = (1,) * (len(lead) - (lower.dim() - 2)) + tuple(lower.shape[:-2])
    shared_dims = [d for d in range(len(lead)) if matrix_lead[d] == 1 and lead[d] > 1]
    if not shared_dims:
        solved = torch.linalg.solve_triangular(lower, rhs.unsqueeze(-1), upper=False, unitriangular=unitriangular)
        return solved.squeeze(-1).expand(*lead, num)
    keep = [d for d in range(len(lead)) if d not in shared_dims]
    columns = rhs.expand(*lead, num).permute(*keep, len(lead), *shared_dims)
    columns = columns.reshape(*[lead[d] for d in keep], num, -1)
    matrix = lower.reshape(*matrix_lead, num, num).reshape(*[matrix_lead[d] for d in keep], num, num)
    solved = torch.linalg.solve_triangular(matrix, columns, upper=False, unitriangular=unitriangular)
    solved = solved.reshape(*[lead[d] for d in keep], num, *[lead[d] for d in shared_dims])
    # solved is (*kept dims, n, *shared dims): put every dim back in place, n last.
    order = [keep.index(d) if d in keep else len(keep) + 1 + shared_dims.index(d) for d in range(len(lead))]
    return solved.permute(*order, len(keep))


def block_mean(M, C, c, prev_mean=None) -> torch.Tensor:
    """``L^{-1} (C m + c)``: the block's mean ``S + (N,)`` (``L = I - M`` unit lower-triangular)."""
    drive = c.to(DOUBLE)
    if prev_mean is not None:
        drive = drive + apply_matrix(C.to(DOUBLE), prev_mean.to(DOUBLE))
    num = drive.shape[-1]
    if not bool(M.any()):
        return drive
    lower = torch.eye(num, dtype=DOUBLE, device=drive.device) - M.to(DOUBLE)
    return solve_lower(lower, drive, unitriangular=True)


def block_factor(M, C, noise_factor, prev_factor=None) -> torch.Tensor:
    """``F = L^{-1} [C R, G]`` ``S' + (N, N_prev + N)`` (or ``L^{-1} G`` without a carried Gaussian).

    ``noise_factor`` ``G`` ``S' + (N, N)``: any square root of the noise covariance
    (zero rows for deterministic nodes); ``prev_factor`` ``R`` ``S' + (N_prev, N_prev)``.
    """
    noise_factor = noise_factor.to(DOUBLE)
    drive = noise_factor
    if prev_factor is not None:
        carried = C.to(DOUBLE) @ prev_factor.to(DOUBLE)
        lead = _broadcast(carried.shape[:-2], noise_factor.shape[:-2])
        drive = torch.cat([carried.expand(*lead, *carried.shape[-2:]),
                           noise_factor.expand(*lead, *noise_factor.shape[-2:])], -1)
    num = drive.shape[-2]
    if not bool(M.any()):
        return drive
    lower = torch.eye(num, dtype=DOUBLE, device=drive.device) - M.to(DOUBLE)
    lead = _broadcast(lower.shape[:-2], drive.shape[:-2])
    return torch.linalg.solve_triangular(lower.expand(*lead, num, num), drive.expand(*lead, *drive.shape[-2:]),
                                         upper=False, unitriangular=True)


def lower_factor(factor: torch.Tensor) -> torch.Tensor:
    """The lower-triangular ``T`` ``S + (N, N)`` of the LQ factorisation ``factor = T Q`` (``factor`` ``S + (N, K)``).

    ``T T^T = factor factor^T`` without forming the product: ``T = R^T`` for the QR
    ``factor^T = Q^T R``. Needs ``K >= N`` (pad with zero columns otherwise).
    """
    num, width = factor.shape[-2:]
    if width < num:
        factor = torch.cat([factor, factor.new_zeros(*factor.shape[:-1], num - width)], -1)
    # Q is never used; computing it is needed only for gradients (learning through the filter).
    mode = "reduced" if factor.requires_grad else "r"
    return torch.linalg.qr(factor.transpose(-1, -2), mode=mode).R.transpose(-1, -2)


def condition_factor(mean, factor, latent_index, observed_index, value, present) -> BlockPosterior:
    """Condition ``N(mean, factor factor^T)`` on its observed components (square-root form).

    ``mean`` ``S + (N,)``; ``factor`` ``S' + (N, K)``; ``value`` and ``present``
    ``S'' + (N_obs,)`` (broadcast against ``S``), ``present`` bool: a missing
    component (``False``) is left unconditioned and adds exactly zero to the
    log-likelihood. Returns the posterior of the latent components and
    ``log p(observed)``; see the module docstring for the math.
    """
    latent_mean = mean[..., latent_index].to(DOUBLE)
    factor = factor.to(DOUBLE)
    if not observed_index:
        posterior_factor = lower_factor(factor[..., latent_index, :])
        zero = torch.zeros(mean.shape[:-1], dtype=DOUBLE, device=mean.device)
        return BlockPosterior(latent_mean, _outer(posterior_factor), zero, posterior_factor)
    num_obs = len(observed_index)
    present = present.to(torch.bool)
    complete = bool(present.all())
    rows = factor[..., observed_index + latent_index, :]
    if not complete:
        rows = _drop_missing(rows, present, num_obs)
    triangle = lower_factor(rows)
    t_oo, t_ao, t_aa = triangle[..., :num_obs, :num_obs], triangle[..., num_obs:, :num_obs], \
        triangle[..., num_obs:, num_obs:]
    diagonal = torch.diagonal(t_oo, dim1=-2, dim2=-1)
    if bool((diagonal.abs() < _DIAGONAL_FLOOR).any()):
        floored = torch.where(diagonal.abs() < _DIAGONAL_FLOOR, torch.full_like(diagonal, _DIAGONAL_FLOOR), diagonal)
        t_oo, diagonal = t_oo - torch.diag_embed(diagonal) + torch.diag_embed(floored), floored
    residual = value.to(DOUBLE) - mean[..., observed_index].to(DOUBLE)
    if not complete:
        residual = torch.where(present, residual, torch.zeros((), dtype=DOUBLE, device=mean.device))
    whitened = solve_lower(t_oo, residual)
    post_mean = latent_mean + apply_matrix(t_ao, whitened)
    log_det = 2 * torch.log(diagonal.abs()).sum(-1)
    count = num_obs if complete else present.to(DOUBLE).sum(-1)
    log_likelihood = -0.5 * ((whitened * whitened).sum(-1) + log_det + count * math.log(2 * math.pi))
    return BlockPosterior(post_mean, _outer(t_aa), log_likelihood, t_aa)


def _drop_missing(rows, present, num_obs):
    """Missing observed rows become private unit rows: they decouple and whiten to zero."""
    lead = _broadcast(rows.shape[:-2], present.shape[:-1])
    rows = rows.expand(*lead, *rows.shape[-2:])
    present = present.expand(*lead, num_obs)
    mask = torch.cat([present, torch.ones(*lead, rows.shape[-2] - num_obs, dtype=torch.bool,
                                           device=rows.device)], -1)
    rows = rows * mask.unsqueeze(-1)
    private = torch.zeros(*lead, rows.shape[-2], num_obs, dtype=DOUBLE, device=rows.device)
    private[..., :num_obs, :] = torch.diag_embed((~present).to(DOUBLE))
    return torch.cat([rows, private], -1)


def _outer(factor):
    """``factor factor^T``, symmetrised (PSD by construction, symmetric to the last bit)."""
    product = factor @ factor.transpose(-1, -2)
    return 0.5 * (product + product.transpose(-1, -2))


def diagonal_factor(noise_var: torch.Tensor) -> torch.Tensor:
    """The factor ``diag(sqrt(noise_var))`` ``S + (N, N)`` of independent noise variances ``S + (N,)``."""
    return torch.diag_embed(noise_var.to(DOUBLE).clamp_min(0.0).sqrt())


def block_moments(M, C, c, noise_var, prev_mean=None, prev_cov=None, noise_factor=None):
    """Joint mean ``S + (N,)`` and covariance ``S' + (N, N)`` of the block (covariance form).

    Kept for callers that want moments; the engines use ``block_mean`` /
    ``block_factor`` / ``condition_factor``. ``noise_factor`` replaces the
    diagonal ``noise_var`` when given.
    """
    noise = diagonal_factor(noise_var) if noise_factor is None else noise_factor
    prev_factor = None if prev_cov is None else psd_factor(prev_cov)
    mean = block_mean(M, C, c, prev_mean)
    return mean, _outer(block_factor(M, C, noise, prev_factor))


def shared(tensor: torch.Tensor, event_dims: int) -> torch.Tensor:
    """Collapse leading dims along which ``tensor`` is an expanded view (stride 0) back to size 1."""
    index = []
    for dim in range(tensor.dim() - event_dims):
        index.append(slice(0, 1) if tensor.stride(dim) == 0 and tensor.shape[dim] > 1 else slice(None))
    return tensor[tuple(index)]


def condition(mean, cov, latent_index, observed_index, value, present) -> BlockPosterior:
    """``condition_factor`` for a joint Gaussian given by its covariance ``S' + (N, N)``.

    The covariance is factored once (``psd_factor``); callers that build the
    block themselves should pass the factor to ``condition_factor`` directly and
    keep the precision that forming ``cov`` loses.
    """
    return condition_factor(mean, psd_factor(shared(cov, 2)), latent_index, observed_index, value, present)


def sample_gaussian(mean, cov, generator, noise=None):
    """Draw from ``N(mean, cov)``; a singular (PSD) ``cov`` draws on its support exactly.

    ``noise``: standard-normal draws ``mean.shape`` to use instead of fresh ones
    (SQMC passes ``Phi^-1`` of its quasi-random points, ``inference/qmc.py``).
    """
    factor = psd_factor(shared(cov, 2))
    if noise is None:
        noise = torch.randn(mean.shape, dtype=DOUBLE, generator=generator, device=mean.device)
    return mean + (factor @ noise.unsqueeze(-1)).squeeze(-1)
