"""Planned kernels for real nodes with full-covariance noise (``cov=`` / ``scale_tril=``) or no noise at all.

``fused_plan.real_kernels`` covers independent positive noise; this module covers the rest of what a
bootstrap kernel can do with one noise factor ``F`` shared by every discrete configuration
(``F F^T = Sigma``, Cholesky or the eigen-factor of a singular covariance):

* a latent node draws ``x = mu + F eps`` (one ``addmm`` over ``(D, B P)``); ``F = 0`` (``scale=0`` or a zero
  ``cov``) is a deterministic node, ``x = mu``;
* an observed node weighs ``log N(z; mu, Sigma) = -1/2 |L^-1 (z - mu)|^2 - log|L| - D/2 log 2 pi`` with
  ``L = chol(Sigma)``; where some coordinates of a stream are missing, ``Sigma`` restricted to the observed
  ones is ``M Sigma M + (I - M)`` (``M`` the stream's presence diagonal: a missing coordinate gets unit
  variance and zero residual, so it adds nothing), factorised per stream, as ``observations.masked_log_prob``
  does on the per-node engine.

A factor that differs across discrete configurations, or an observed node whose covariance is singular,
raises ``ModelError`` (the per-node engine runs those).

Shapes: values ``(D, B, P)``; an observed value ``(D, B, 1)``, its mask ``(D, B, 1)``; ``F``, ``L`` ``(D, D)``.
"""
from __future__ import annotations

import math

import torch

from ..errors import ModelError


def shared_factor(node: str, cpd) -> torch.Tensor:
    """The ``(D, D)`` float64 noise factor of ``cpd``: its full factor, or ``diag(scale)``; one for every
    discrete configuration, else ``ModelError``."""
    dim = cpd.space.dim
    if cpd.noise_factor is not None:
        factors = cpd.noise_factor.double().reshape(-1, dim, dim)
    else:
        scale = cpd.scale.double()
        factors = torch.diag_embed(scale.expand(*scale.shape[:-1], dim) if scale.dim() else scale.expand(dim))
        factors = factors.reshape(-1, dim, dim)
    if not bool((factors == factors[:1]).all()):
        raise ModelError(f"node {node!r}: its full-covariance or zero noise differs across discrete parent values; "
                         f"the planned kernels need one noise factor (the per-node engine runs it)")
    return factors[0]


def full_noise_kernels(node: str, mean, factor: torch.Tensor, dtype, observed: bool):
    """``(sample_fn, log_prob_fn, constant)`` of a real node with mean kernel ``mean`` and noise ``factor F``."""
    dim = factor.shape[0]
    draw = factor.to(dtype)
    deterministic = not bool(factor.any())

    def sample(current, previous, noise):
        out = mean(current, previous, current[node])
        if not deterministic:
            out.view(dim, -1).addmm_(draw, noise[node].view(dim, -1))

    cov = factor @ factor.T
    cholesky, info = torch.linalg.cholesky_ex(cov)
    if not observed:
        return sample, None, 0.0
    if int(info) != 0:
        raise ModelError(f"node {node!r}: an observed node with a singular noise covariance has no density the "
                         f"planned kernels can weigh with (the per-node engine runs it)")
    log_det = float(torch.log(torch.diagonal(cholesky)).sum())

    def log_prob(current, previous, value, mask=None):
        residual = (value - mean(current, previous, None)).double()            # (D, B, P)
        if mask is None:
            z = torch.linalg.solve_triangular(cholesky, residual.reshape(dim, -1), upper=False)
            return (-0.5 * z.square().sum(0)).reshape(residual.shape[1:]) - log_det, 1.0
        present = mask[:, :, 0].double().t()                                     # (B, D)
        pair = present.unsqueeze(-1) * present.unsqueeze(-2)
        restricted = cov * pair + torch.diag_embed(1.0 - present)                # (B, D, D)
        factors = torch.linalg.cholesky(restricted)
        masked = (residual * mask.double()).permute(1, 0, 2)                    # (B, D, P)
        z = torch.linalg.solve_triangular(factors, masked, upper=False)
        log_dets = torch.log(torch.diagonal(factors, dim1=-2, dim2=-1)).sum(-1, keepdim=True)
        return -0.5 * z.square().sum(1) - log_dets, 1.0

    return sample, log_prob, -0.5 * dim * math.log(2 * math.pi)
