"""Noise forms of the real CPD families: independent scales, full covariances, zero noise.

Every real family (``Gaussian``, ``LinearGaussian``, ``Attractor``, ``Kinematic``)
takes exactly one of

* ``scale``: standard deviations (a scalar or per dimension, per family also per
  discrete parent value); ``0`` makes the node *deterministic* -- propagated,
  not sampled (exact engines handle the singular noise, SMC copies the mean);
* ``cov``: a full covariance ``(D, D)`` (or one per discrete parent value),
  symmetric positive *semi*-definite: rank-deficient noise is allowed;
* ``scale_tril``: a lower-triangular factor ``L`` with ``cov = L L^T``.

``Noise.factor`` is a square root ``G`` of the covariance (``G G^T = cov``) that
the exact engines put into the block's noise factor (``inference/gaussian.py``);
``Noise.scale`` is ``sqrt(diag cov)``, what diagonal code paths read.

Shapes: ``lead`` is the family's own leading shape (``()``, ``(K,)`` or
``(*discrete_cards,)``); ``scale`` ``lead + (D,)`` (or broadcastable), ``factor``
``lead + (D, D)`` or ``None`` for independent noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import ModelError
from .params import Param


@dataclass
class Noise:
    scale: torch.Tensor              # standard deviations, as declared (diagonal form) or sqrt(diag cov)
    factor: torch.Tensor | None      # square root of the covariance; None for independent noise
    spec: dict                       # the declaration's own keyword and value, for to_spec


def as_tensor(value, name: str, node: str) -> torch.Tensor:
    if isinstance(value, Param):   # a learnable argument: its constrained value, gradients kept
        return value.value
    if isinstance(value, torch.Tensor):
        return value if value.is_floating_point() else value.double()
    try:
        return torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError) as error:
        raise ModelError(f"node {node!r}: {name} must be numeric, got {value!r} ({error})") from None


def check_scale(scale: torch.Tensor, node: str, family: str) -> None:
    """Scales must be finite and non-negative (0: a deterministic node)."""
    if not bool(torch.isfinite(scale).all()) or bool((scale < 0).any()):
        raise ModelError(
            f"node {node!r}: {family} scale must be finite and >= 0, got {scale.tolist()}; give the noise "
            f"standard deviation (0 for a deterministic node), or a covariance with cov= / scale_tril=")


def parse_noise(node: str, family: str, dim: int, scale=None, cov=None, scale_tril=None,
                default_scale=None) -> Noise:
    """Check the one noise form given and return its ``Noise`` (leading shapes are the family's to check)."""
    given = {k: v for k, v in (("scale", scale), ("cov", cov), ("scale_tril", scale_tril)) if v is not None}
    if len(given) > 1:
        raise ModelError(f"node {node!r}: {family} takes one noise form, got {sorted(given)}; give scale= "
                         f"(independent), cov= (full covariance) or scale_tril= (its Cholesky factor)")
    if not given:
        if default_scale is None:
            raise ModelError(f"node {node!r}: {family} needs its noise: scale= (standard deviation), cov= or "
                             f"scale_tril=")
        given = {"scale": default_scale}
    (key, value), = given.items()
    tensor = as_tensor(value, f"{family} {key}", node)
    if key == "scale":
        check_scale(tensor, node, family)
        return Noise(tensor, None, {"scale": tensor})
    if tensor.dim() < 2 or tuple(tensor.shape[-2:]) != (dim, dim):
        raise ModelError(f"node {node!r}: {family} {key} has shape {tuple(tensor.shape)}; expected ({dim}, {dim}) "
                         f"(or one ({dim}, {dim}) matrix per discrete parent value)")
    if not bool(torch.isfinite(tensor).all()):
        raise ModelError(f"node {node!r}: {family} {key} must be finite")
    if key == "scale_tril":
        if bool((tensor.triu(1) != 0).any()):
            raise ModelError(f"node {node!r}: {family} scale_tril must be lower-triangular (cov = L L^T); "
                             f"its upper triangle has non-zero entries")
        factor = tensor.double()
    else:
        factor = covariance_factor(tensor.double(), node, family)
    scale = (factor * factor).sum(-1).sqrt()
    return Noise(scale.to(tensor.dtype), factor.to(tensor.dtype), {key: tensor})


def covariance_factor(cov: torch.Tensor, node: str, family: str) -> torch.Tensor:
    """A square root of a symmetric PSD ``cov`` (Cholesky, or the eigen-factor when singular)."""
    # Checks on the values only (a learnable cov carries gradients that the check must not read).
    asymmetry = (cov - cov.transpose(-1, -2)).abs().max().detach()
    size = cov.abs().max().clamp_min(1e-300).detach()
    if float(asymmetry) > 1e-10 * float(size):
        raise ModelError(f"node {node!r}: {family} cov is not symmetric (max |C - C^T| = {float(asymmetry):.3g}); "
                         f"give a symmetric positive semi-definite covariance")
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    chol, info = torch.linalg.cholesky_ex(cov)
    if not bool((info > 0).any()):
        return chol
    values, vectors = torch.linalg.eigh(cov)
    lowest = values.amin(-1).detach()
    if bool((lowest < -1e-10 * values.abs().amax(-1).clamp_min(1e-300)).any()):
        raise ModelError(f"node {node!r}: {family} cov is not positive semi-definite (smallest eigenvalue "
                         f"{float(lowest.min()):.3g}); give a valid covariance")
    return vectors * values.clamp_min(0.0).sqrt().unsqueeze(-2)


def diagonal_log_prob(value, mean, scale) -> torch.Tensor:
    """Independent Gaussian log-density summed over the last dim ``S + (D,) -> S``.

    A zero scale is a point mass: the dimension adds 0 where ``value == mean`` and
    ``-inf`` elsewhere (a density with respect to counting measure there).
    """
    scale = scale.expand_as(mean) if scale.shape != mean.shape else scale
    zero = scale == 0
    if not bool(zero.any()):
        z = (value - mean) / scale
        return (-0.5 * z * z - torch.log(scale) - 0.5 * math.log(2 * math.pi)).sum(-1)
    safe = torch.where(zero, torch.ones_like(scale), scale)
    z = (value - mean) / safe
    dense = -0.5 * z * z - torch.log(safe) - 0.5 * math.log(2 * math.pi)
    point = torch.where(value == mean, torch.zeros_like(dense), torch.full_like(dense, -math.inf))
    return torch.where(zero, point, dense).sum(-1)


def factor_log_prob(value, mean, factor, node: str) -> torch.Tensor:
    """Full-covariance Gaussian log-density ``S + (D,) -> S`` for ``cov = factor factor^T`` (non-singular)."""
    cov = factor @ factor.transpose(-1, -2)
    chol, info = torch.linalg.cholesky_ex(cov.double())
    if bool((info > 0).any()):
        raise ModelError(f"node {node!r}: its noise covariance is singular, so it has no density to weight an "
                         f"observation by; give it full-rank noise, or use an exact engine (msp.exact)")
    residual = (value - mean).double().unsqueeze(-1)
    whitened = torch.linalg.solve_triangular(chol, residual, upper=False).squeeze(-1)
    log_det = torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
    dim = mean.shape[-1]
    return (-0.5 * (whitened * whitened).sum(-1) - log_det - 0.5 * dim * math.log(2 * math.pi)).to(mean.dtype)


def sample_noise(mean, scale, factor, generator) -> torch.Tensor:
    """``mean + factor eps`` (or ``mean + scale * eps``); zero noise returns the mean exactly."""
    noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
    if factor is None:
        return mean + scale * noise
    return mean + (factor.to(mean.dtype) @ noise.unsqueeze(-1)).squeeze(-1)


def noise_distribution(mean, scale, factor, node: str):
    """A torch distribution with this law (event dim 1), for Pyro and ``Fn`` interop."""
    if factor is not None:
        cov = factor @ factor.transpose(-1, -2)
        chol, info = torch.linalg.cholesky_ex(cov)
        if bool((info > 0).any()):
            raise ModelError(f"node {node!r}: a singular noise covariance has no torch distribution; use "
                             f"msp.compile or msp.exact for this node")
        return torch.distributions.MultivariateNormal(mean, scale_tril=chol)
    scale = scale.expand_as(mean)
    if bool((scale == 0).all()):
        import pyro.distributions

        return pyro.distributions.Delta(mean, event_dim=1)
    if bool((scale == 0).any()):
        raise ModelError(f"node {node!r}: noise that is zero in some dimensions only has no torch distribution; "
                         f"use msp.compile or msp.exact for this node")
    return torch.distributions.Independent(torch.distributions.Normal(mean, scale), 1)
