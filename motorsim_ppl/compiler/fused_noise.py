"""Planned kernels for real nodes with full-covariance noise (``cov=`` / ``scale_tril=``) or zero noise.

``fused_plan.real_kernels`` covers independent positive noise; this module covers the rest of what a
bootstrap kernel can do with a noise factor ``F_k`` per configuration ``k`` of the discrete parents the noise
reads (``F F^T = Sigma``, Cholesky or the eigen-factor of a singular covariance; one ``F`` where every
configuration has the same):

* a latent node draws ``x = mu + F_k eps``: one ``addmm`` over ``(D, B P)`` for a shared factor, else every
  configuration's product ``(C D, D) @ (D, B P)`` and one gather by each particle's ``k`` (as
  ``fused_plan._linear_mean`` applies mode-indexed weights); ``F = 0`` (``scale=0`` or a zero ``cov``) is a
  deterministic node, ``x = mu``;
* an observed node weighs ``log N(z; mu, Sigma_k) = -1/2 |L_k^-1 (z - mu)|^2 - log|L_k| - D/2 log 2 pi`` with
  ``L_k = chol(Sigma_k)``; where some coordinates of a stream are missing, ``Sigma_k`` restricted to the
  observed ones is ``M Sigma_k M + (I - M)`` (``M`` the stream's presence diagonal: a missing coordinate gets
  unit variance and zero residual, so it adds nothing), factorised per stream, as
  ``observations.masked_log_prob`` does on the per-node engine. A coordinate declared with ``scale=0`` is a
  point mass, as ``noise.diagonal_log_prob`` weighs it on the per-node engine: it adds 0 where the value is
  the mean exactly, ``-inf`` elsewhere, and no ``log 2 pi`` (it is treated as missing in ``Sigma_k``: the
  scales are independent, so the other coordinates' density is unchanged). A singular ``cov=`` /
  ``scale_tril=`` of an observed node has no density: weighing a particle in such a configuration raises the
  per-node engine's ``ModelError`` (``noise.factor_log_prob``), at the same frame.

Shapes: values ``(D, B, P)``; an observed value ``(D, B, 1)``, its mask ``(D, B, 1)``; ``F``, ``L``
``(C, D, D)``; configurations ``(B, P)``.
"""
from __future__ import annotations

import math

import torch

from ..errors import ModelError
from ..graph import cpd as cpds
from .discrete_plan import parent_rows, reduce_constant_axes


def factor_table(node: str, cpd, spaces, constants) -> tuple:
    """``(row_fn, factors, diagonal)``: the float64 noise factors ``(C, D, D)`` of each configuration of the
    discrete parents the noise reads, ``row_fn(current, previous) -> (B, P)`` the particles' configuration
    (``None`` and ``C = 1`` where every configuration has the same factor), and whether the noise was declared
    as independent scales (a zero scale is then a point mass; a singular ``cov`` has no density)."""
    dim = spaces[node].dim
    if isinstance(cpd, cpds.Attractor):
        refs = [cpd.parents[1]]
    elif isinstance(cpd, cpds.LinearGaussian):
        refs = [cpd.parents[i] for i in cpd.discrete_index]
    else:
        refs = []
    cards = [spaces[ref.name].card for ref in refs]
    diagonal = cpd.noise_factor is None
    if not diagonal:
        factors = cpd.noise_factor.double()
    else:
        scale = cpd.scale.double()
        scale = scale.reshape(1) if scale.dim() == 0 else (
            scale.unsqueeze(-1) if isinstance(cpd, cpds.Attractor) and scale.dim() == 1 else scale)
        factors = torch.diag_embed(scale.expand(*scale.shape[:-1], dim))
    if factors.dim() == 2 or bool((factors == factors.reshape(-1, dim, dim)[:1]).all()):
        return None, factors.reshape(-1, dim, dim)[:1].clone(), diagonal
    factors = factors.expand(*cards, dim, dim)
    row, configs, keep = parent_rows(cpd, refs, spaces, constants)
    factors = reduce_constant_axes(factors, keep + [True, True]).reshape(configs, dim, dim)
    if configs == 1 or bool((factors == factors[:1]).all()):
        return None, factors[:1].clone(), diagonal
    return row, factors.contiguous(), diagonal


def full_noise_kernels(node: str, mean, row, factors: torch.Tensor, diagonal: bool, dtype, observed: bool):
    """``(sample_fn, log_prob_fn, constant)`` of a real node with mean kernel ``mean`` and noise factors ``F_k``
    (``factor_table``)."""
    configs, dim = factors.shape[0], factors.shape[-1]
    draw = factors.to(dtype)
    every_draw = draw.reshape(configs * dim, dim)
    deterministic = not bool(factors.any())

    def sample(current, previous, noise):
        out = mean(current, previous, current[node])
        if deterministic:
            return
        if row is None:
            out.view(dim, -1).addmm_(draw[0], noise[node].view(dim, -1))
            return
        every = (every_draw @ noise[node].view(dim, -1)).view(configs, dim, -1)
        index = row(current, previous).reshape(1, 1, -1).expand(1, dim, -1)
        out.view(dim, -1).add_(torch.gather(every, 0, index)[0])

    if not observed:
        return sample, None, 0.0
    covariances = factors @ factors.transpose(-1, -2)
    cholesky, info = torch.linalg.cholesky_ex(covariances)
    constant = -0.5 * dim * math.log(2 * math.pi)
    if row is None and int(info[0]) == 0:
        return sample, _shared_density(mean, covariances[0], cholesky[0], dim), constant
    points = (torch.diagonal(covariances, dim1=-2, dim2=-1) == 0).double() if diagonal else \
        torch.zeros(configs, dim, dtype=torch.float64)                                  # (C, D)
    singular = (info != 0) & (not diagonal)                                              # (C,)
    return sample, _density_by_configuration(node, mean, row, covariances, points, singular), constant


def _shared_density(mean, cov: torch.Tensor, cholesky: torch.Tensor, dim: int):
    """``log_prob_fn`` of one non-singular covariance ``cov`` ``(D, D)`` shared by every particle."""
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

    return log_prob


def _density_by_configuration(node: str, mean, row, covariances, points, singular):
    """``log_prob_fn`` with each particle's configuration's covariance (``covariances`` ``(C, D, D)``), the
    coordinates ``points`` ``(C, D)`` (1: a zero scale) weighed as point masses, ``singular`` ``(C,)``
    configurations (a singular declared ``cov``) refused by the per-node engine's ``ModelError``."""
    configs, dim = covariances.shape[0], covariances.shape[-1]
    eye = torch.eye(dim, dtype=torch.float64)
    usable = torch.where(singular[:, None, None], eye, covariances)
    half_log_two_pi = 0.5 * math.log(2 * math.pi)

    def whitening(present):   # present (S, D) float64: S = 1 (every coordinate) or B streams
        dense = present.unsqueeze(1) * (1.0 - points)                                   # (S, C, D)
        pair = dense.unsqueeze(-1) * dense.unsqueeze(-2)
        factors = torch.linalg.cholesky(usable * pair + torch.diag_embed(1.0 - dense))  # (S, C, D, D)
        # L^-1 with the columns of the coordinates it does not weigh zeroed: W r reads the dense residual only.
        inverse = torch.linalg.solve_triangular(factors, eye.expand_as(factors), upper=False) * dense.unsqueeze(-2)
        offsets = half_log_two_pi * (present.unsqueeze(1) * points).sum(-1) - \
            torch.log(torch.diagonal(factors, dim1=-2, dim2=-1)).sum(-1)                # (S, C)
        return inverse.reshape(-1, configs * dim, dim), offsets, present.unsqueeze(1) * points

    everything = whitening(torch.ones(1, dim, dtype=torch.float64))
    has_points, has_singular = bool(points.any()), bool(singular.any())

    def log_prob(current, previous, value, mask=None):
        residual = (value - mean(current, previous, None)).double().permute(1, 0, 2)   # (B, D, P)
        streams, _, num = residual.shape
        rows = row(current, previous) if row is not None else \
            torch.zeros(streams, num, dtype=torch.long, device=residual.device)        # (B, P)
        if has_singular and bool(singular[rows].any()):
            raise ModelError(f"node {node!r}: its noise covariance is singular, so it has no density to weight an "
                             f"observation by; give it full-rank noise, or use an exact engine (msp.exact)")
        inverse, offsets, weighed_points = everything if mask is None else whitening(mask[:, :, 0].double().t())
        every = (inverse @ residual).view(streams, configs, dim, num)                  # (B, C, D, P)
        z = torch.gather(every, 1, rows.view(streams, 1, 1, num).expand(streams, 1, dim, num))[:, 0]
        density = -0.5 * z.square().sum(1) + torch.gather(offsets.expand(streams, configs), 1, rows)
        if has_points:   # a point-mass coordinate that the value misses: -inf
            stream = torch.arange(streams, device=rows.device)[:, None]
            at = weighed_points.expand(streams, configs, dim)[stream, rows]                   # (B, P, D)
            missed = ((residual != 0).transpose(1, 2) & (at > 0)).any(-1)
            density = density.masked_fill(missed, -math.inf)
        return density, 1.0

    return log_prob
