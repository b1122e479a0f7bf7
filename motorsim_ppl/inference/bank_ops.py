"""The array backends of the Kalman bank's recursions (``kalman_bank.py``): one set of primitives on NumPy
(float64, CPU, the fastest for small problems) and one on torch (autograd, any device).

The recursions are written once on these primitives (``ops.cholesky``, ``ops.solve_lower``,
``ops.lower_factor`` ...); ``backend_ops("numpy" | "torch")`` picks the set. ``lower_factor`` is the
square-root step: ``T`` lower-triangular with ``T T^T = A A^T`` for ``A = [pieces...]``, by a QR of ``A^T``.

Shapes: batched matrices ``(..., n, n)``; ``pieces`` ``(..., n, k_i)``.
"""
from __future__ import annotations

import functools

import numpy as np
import torch


@functools.lru_cache(maxsize=32)
def _lower_mask(num: int) -> np.ndarray:
    return np.tril(np.ones((num, num)))


class BackendOps:
    """What both backends share, written once on their primitives."""

    @classmethod
    def cholesky(cls, x, strict: bool = False):
        """Lower Cholesky factor; ``strict``: ``None`` when ``x`` is not positive-definite."""
        lower = cls.cholesky_or_none(x)
        if lower is not None or strict:
            return lower
        # Singular only when a noise scale is 0 in an observed direction: a jitter of
        # 1e-12 of the scale keeps the factor finite (as inference.gaussian.condition does).
        scale = max(cls.max_abs(cls.diagonal(x)), 1e-300)
        lower = cls.cholesky_or_none(x + 1e-12 * scale * cls.asarray(np.eye(x.shape[-1]), x))
        if lower is None:
            raise np.linalg.LinAlgError("covariance not positive-definite even with a jitter of 1e-12 of its scale")
        return lower


class NumpyOps(BackendOps):
    """Array operations for the numpy backend (float64, CPU)."""

    stack, einsum, log, abs = (staticmethod(f) for f in (np.stack, np.einsum, np.log, np.abs))

    @staticmethod
    def cholesky_or_none(x):
        """Lower Cholesky factor, or ``None`` when ``x`` is not positive-definite."""
        try:
            return np.linalg.cholesky(x)
        except np.linalg.LinAlgError:
            return None

    @staticmethod
    def solve_lower(lower, right):
        return np.linalg.solve(lower, right)

    @staticmethod
    def diagonal(x):
        return np.diagonal(x, axis1=-2, axis2=-1)

    @staticmethod
    def max_abs(x):
        return float(np.abs(x).max()) if x.size else 0.0

    @staticmethod
    def zeros(shape, like):
        return np.zeros(shape)

    @staticmethod
    def sum_squares(x):
        """``sum(x^2)`` over the last axis in one pass."""
        return np.einsum("...i,...i->...", x, x)

    @staticmethod
    def lower_factor(pieces):
        """Lower-triangular ``T`` of the LQ factorisation of ``[pieces...]`` (``T T^T = A A^T``), by QR of ``A^T``.

        ``mode="raw"`` leaves ``R^T`` in the lower triangle of LAPACK's output (the Householder
        vectors above it): one mask product instead of ``mode="r"``'s ``triu``.
        """
        matrix = np.concatenate(pieces, -1)
        raw, _ = np.linalg.qr(matrix.swapaxes(-1, -2), mode="raw")
        num = matrix.shape[-2]
        return raw[..., :num] * _lower_mask(num)

    @staticmethod
    def diag_embed(x):
        return x[..., None] * np.eye(x.shape[-1])

    @staticmethod
    def repeat_cat(pieces):
        """Stack ``[(array, count)]`` along a new leading axis, each array repeated ``count`` times."""
        stacked = np.stack([a for a, _ in pieces])
        if all(count == 1 for _, count in pieces):
            return stacked
        return np.repeat(stacked, [count for _, count in pieces], axis=0)

    @staticmethod
    def asarray(x, like):
        return np.asarray(x, dtype=np.float64)


class TorchOps(BackendOps):
    """Array operations for the torch backend (autograd, any device)."""

    stack, einsum, log, abs = (staticmethod(f) for f in (torch.stack, torch.einsum, torch.log, torch.abs))

    @staticmethod
    def cholesky_or_none(x):
        """Lower Cholesky factor, or ``None`` when ``x`` is not positive-definite."""
        lower, info = torch.linalg.cholesky_ex(x)
        return None if bool((info > 0).any()) else lower

    @staticmethod
    def solve_lower(lower, right):
        return torch.linalg.solve_triangular(lower, right, upper=False)

    @staticmethod
    def diagonal(x):
        return x.diagonal(dim1=-2, dim2=-1)

    @staticmethod
    def max_abs(x):
        return float(x.detach().abs().max()) if x.numel() else 0.0

    @staticmethod
    def zeros(shape, like):
        return torch.zeros(shape, dtype=like.dtype, device=like.device)

    @staticmethod
    def sum_squares(x):
        """``sum(x^2)`` over the last axis."""
        return (x * x).sum(-1)

    @staticmethod
    def lower_factor(pieces):
        """Lower-triangular ``T`` of the LQ factorisation of ``[pieces...]``; Q only when gradients need it."""
        matrix = torch.cat(pieces, -1).transpose(-1, -2)
        return torch.linalg.qr(matrix, mode="reduced" if matrix.requires_grad else "r").R.transpose(-1, -2)

    @staticmethod
    def diag_embed(x):
        return torch.diag_embed(x.to(torch.float64))

    @staticmethod
    def repeat_cat(pieces):
        """Stack ``[(tensor, count)]`` along a new leading axis, each tensor repeated ``count`` times."""
        return torch.cat([a.unsqueeze(0).expand(count, *a.shape) for a, count in pieces])

    @staticmethod
    def asarray(x, like):
        return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def lq_lower(pieces):
    """Lower-triangular ``T`` with ``T T^T = A A^T`` for ``A = [pieces...]`` (numpy; LQ by QR of ``A^T``)."""
    return NumpyOps.lower_factor(pieces)


def backend_ops(name: str):
    """The operations of backend ``"numpy"`` or ``"torch"``."""
    return NumpyOps if name == "numpy" else TorchOps


__all__ = ["BackendOps", "NumpyOps", "TorchOps", "backend_ops", "lq_lower"]
