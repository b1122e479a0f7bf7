"""Linear-Gaussian block kernels shared by the Kalman bank, the optimal proposal
and Rao-Blackwellised SMC.

A *block* stacks the real nodes of one slice into a vector ``y`` of size ``N``:

    y = M y + C y_prev + c + e,      e ~ N(0, diag(noise_var))

with ``M`` strictly lower-triangular (the block is in topological order), ``C``
mapping the previous slice's carried Gaussian ``y_prev ~ N(m, V)`` and ``c`` the
contribution of everything already sampled (discrete parents, sampled real
parents). Conditioning on the observed components gives the predictive
log-likelihood (the incremental weight of the optimal proposal, Doucet et al.
2000) and the posterior of the latent components.

Shapes: leading dims ``S`` (``(B, P)`` in SMC, ``(B, K)`` in a Kalman bank);
``M`` ``S + (N, N)``, ``C`` ``S + (N, N_prev)``, ``c`` ``S + (N,)``. All kernels
compute in float64: the matrices are small and positive-definiteness over long
streams matters more than speed here.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import torch


class BlockPosterior(NamedTuple):
    mean: torch.Tensor            # S + (N_latent,)
    cov: torch.Tensor             # S + (N_latent, N_latent)
    log_likelihood: torch.Tensor  # S, log p(observed components | everything before)


def block_moments(M, C, c, noise_var, prev_mean=None, prev_cov=None):
    """Joint mean ``S + (N,)`` and covariance ``S' + (N, N)`` of the block.

    ``y = (I - M)^{-1} (C y_prev + c + e)``; ``I - M`` is unit lower-triangular.
    Every input may lack leading dims (broadcasting): the covariance keeps only
    the dims of ``M``, ``C``, ``noise_var`` and ``prev_cov`` -- a covariance shared by
    all particles is factored once, not ``P`` times.
    """
    c = c.double()
    num = c.shape[-1]
    eye = torch.eye(num, dtype=torch.float64, device=c.device)
    lower = eye - M.double()
    inverse = torch.linalg.solve_triangular(lower, eye.expand_as(lower), upper=False, unitriangular=True)
    drive_mean = c
    drive_cov = torch.diag_embed(noise_var.double())
    if prev_mean is not None:
        C = C.double()
        drive_mean = drive_mean + (C @ prev_mean.double().unsqueeze(-1)).squeeze(-1)
        drive_cov = drive_cov + C @ prev_cov.double() @ C.transpose(-1, -2)
    mean = (inverse @ drive_mean.unsqueeze(-1)).squeeze(-1) if inverse.dim() > 2 else drive_mean @ inverse.T
    cov = inverse @ drive_cov @ inverse.transpose(-1, -2)
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


def shared(tensor: torch.Tensor, event_dims: int) -> torch.Tensor:
    """Collapse leading dims along which ``tensor`` is an expanded view (stride 0) back to size 1."""
    index = []
    for dim in range(tensor.dim() - event_dims):
        index.append(slice(0, 1) if tensor.stride(dim) == 0 and tensor.shape[dim] > 1 else slice(None))
    return tensor[tuple(index)]


def condition(mean, cov, latent_index, observed_index, value, present):
    """Condition a joint Gaussian on its observed components.

    ``value`` ``S' + (N_obs,)`` (broadcast against ``S``), ``present`` the same
    shape, bool: missing components (``False``) are left unconditioned and add
    exactly zero to the log-likelihood.
    """
    latent = mean[..., latent_index]
    if not observed_index:
        zero = torch.zeros(mean.shape[:-1], dtype=torch.float64, device=mean.device)
        return BlockPosterior(latent, cov[..., latent_index, :][..., :, latent_index], zero)
    # The covariance part may be shared across leading dims (see block_moments):
    # solve once per covariance, apply per mean.
    present = present.to(torch.bool)
    value = torch.where(present, value.double(), torch.zeros((), dtype=torch.float64))
    pair = present.unsqueeze(-1) & present.unsqueeze(-2)
    eye = torch.eye(len(observed_index), dtype=torch.float64, device=mean.device)
    # Missing components get unit variance and no correlation: they drop out of the solve.
    s_oo = torch.where(pair, cov[..., observed_index, :][..., :, observed_index], eye)
    s_ao = cov[..., latent_index, :][..., :, observed_index] * present.unsqueeze(-2)
    residual = (value - mean[..., observed_index]) * present
    chol, info = torch.linalg.cholesky_ex(s_oo)
    if bool((info > 0).any()):
        chol = torch.linalg.cholesky(s_oo + 1e-12 * eye)
    precision = torch.cholesky_inverse(chol)                              # shared where S_oo is
    solved = precision @ residual.unsqueeze(-1)
    gain_t = precision @ s_ao.transpose(-1, -2)                           # S_oo^{-1} S_oa
    post_mean = latent + (s_ao @ solved).squeeze(-1)
    post_cov = cov[..., latent_index, :][..., :, latent_index] - s_ao @ gain_t
    post_cov = 0.5 * (post_cov + post_cov.transpose(-1, -2))
    log_det = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    quad = (residual.unsqueeze(-1) * solved).sum((-1, -2))
    count = present.double().sum(-1)
    return BlockPosterior(post_mean, post_cov, -0.5 * (quad + log_det + count * math.log(2 * math.pi)))


def sample_gaussian(mean, cov, generator, noise=None):
    """Draw from ``N(mean, cov)``; a tiny jitter rescues covariances at the PD edge.

    ``noise``: standard-normal draws ``mean.shape`` to use instead of fresh ones
    (SQMC passes ``Phi^-1`` of its quasi-random points, ``inference/qmc.py``).
    """
    eye = torch.eye(mean.shape[-1], dtype=torch.float64, device=mean.device)
    cov = shared(cov, 2)
    chol, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        scale = cov.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-30)[..., None, None]
        chol = torch.linalg.cholesky(cov + 1e-10 * scale * eye)
    if noise is None:
        noise = torch.randn(mean.shape, dtype=torch.float64, generator=generator, device=mean.device)
    return mean + (chol @ noise.unsqueeze(-1)).squeeze(-1)
