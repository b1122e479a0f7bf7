"""Learnable parameters: ``msp.Param`` wherever a CPD takes a number or an array.

>>> import motorsim_ppl as msp
>>> gain = msp.Param(1.0, positive=True)
>>> float(gain.value)
1.0

A ``Param`` holds an *unconstrained* float64 tensor ``theta`` and maps it to
the constrained value the CPD uses, so that gradient steps on ``theta`` can
never leave the valid set:

* no bounds: ``value = theta``;
* ``positive=True`` or ``lower=a``: ``value = a + exp(theta)`` (``a = 0`` for ``positive``);
* ``upper=b`` only: ``value = b - exp(theta)``;
* ``lower=a, upper=b``: ``value = a + (b - a) sigmoid(theta)``;
* a ``Table``'s probabilities (set by ``Table`` itself): ``value = softmax(theta)``
  over the last axis with ``theta = log p``; a zero probability is ``theta = -inf``
  and stays zero (its gradient is zero), so a table stays normalised and keeps
  its structural zeros.

A value on or outside its bounds is a ``ModelError``: the transform could not
represent it. ``msp.fit`` optimises ``theta`` and returns a network whose
``Param`` objects hold the learned values (same constraints), so a fitted
network can be saved (``net.save``), loaded (``DBN.load``) and refined again.

Shapes: a ``Param`` has the shape of the number or array it stands for.
"""
from __future__ import annotations

import math

import torch

from ..errors import ModelError


def _as_float64(value, what: str) -> torch.Tensor:
    if isinstance(value, Param):
        raise ModelError(f"{what}: a Param cannot wrap another Param; pass the number or array")
    try:
        tensor = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError) as error:
        raise ModelError(f"{what} must be numeric, got {value!r} ({error})") from None
    return tensor.detach().clone()


class Param:
    """A learnable number or array for a CPD argument; see the module docstring.

    Parameters
    ----------
    value : the initial value (number, list or array).
    positive : the value must stay > 0 (a scale, a gain); same as ``lower=0``.
    lower, upper : strict bounds (numbers); the value must lie strictly inside.

    Shapes: ``value`` any shape; ``unconstrained`` the same shape.
    """

    def __init__(self, value, positive: bool = False, lower=None, upper=None):
        value = _as_float64(value, "Param value")
        if positive and lower is not None and float(lower) < 0:
            raise ModelError(f"Param(positive=True, lower={lower}): a positive Param has lower bound 0; drop one")
        if positive and lower is None:
            lower = 0.0
        self.positive = bool(positive)
        self.lower = None if lower is None else float(lower)
        self.upper = None if upper is None else float(upper)
        self.simplex = False
        if self.lower is not None and self.upper is not None and not self.lower < self.upper:
            raise ModelError(f"Param bounds lower={self.lower} and upper={self.upper}: lower must be < upper")
        self._check_inside(value)
        self.unconstrained = self.inverse(value)

    # -- the transform ---------------------------------------------------------------------
    def _check_inside(self, value: torch.Tensor) -> None:
        if not bool(torch.isfinite(value).all()):
            raise ModelError(f"Param value must be finite, got {value.tolist()}; give a finite initial value")
        low, high = self.lower, self.upper
        below = low is not None and bool((value <= low).any())
        above = high is not None and bool((value >= high).any())
        if below or above:
            bounds = f"({'-inf' if low is None else low}, {'inf' if high is None else high})"
            raise ModelError(f"Param value {value.tolist()} lies outside its bounds {bounds} (bounds are strict); "
                             f"start it strictly inside, or widen lower/upper")

    def inverse(self, value: torch.Tensor) -> torch.Tensor:
        """The unconstrained tensor whose ``transform`` is ``value`` (strictly inside the bounds; not tables)."""
        low, high = self.lower, self.upper
        if low is not None and high is not None:
            unit = (value - low) / (high - low)
            return torch.log(unit) - torch.log1p(-unit)
        if low is not None:
            return torch.log(value - low)
        if high is not None:
            return torch.log(high - value)
        return value

    def transform(self, unconstrained: torch.Tensor) -> torch.Tensor:
        """The constrained value of ``unconstrained`` (differentiable)."""
        if self.simplex:
            return torch.softmax(unconstrained, -1)
        low, high = self.lower, self.upper
        if low is not None and high is not None:
            value = low + (high - low) * torch.sigmoid(unconstrained)
        elif low is not None:
            value = low + torch.exp(unconstrained)
        elif high is not None:
            value = high - torch.exp(unconstrained)
        else:
            return unconstrained
        # sigmoid and exp saturate in floating point (sigmoid(40) == 1.0): keep the bounds strict.
        return self._strict(value)

    def _strict(self, value: torch.Tensor) -> torch.Tensor:
        def inward(bound, toward):
            bound = torch.tensor(bound, dtype=value.dtype)
            return torch.nextafter(bound, torch.tensor(toward, dtype=value.dtype))

        if self.lower is not None:
            value = torch.maximum(value, inward(self.lower, math.inf))
        if self.upper is not None:
            value = torch.minimum(value, inward(self.upper, -math.inf))
        return value

    @property
    def value(self) -> torch.Tensor:
        """The constrained value (float64; differentiable in ``unconstrained``)."""
        return self.transform(self.unconstrained)

    @property
    def shape(self) -> tuple:
        return tuple(self.unconstrained.shape)

    # -- variants ----------------------------------------------------------------------------
    def as_simplex(self, what: str = "Table probs") -> Param:
        """This Param as a probability table over its last axis (softmax parameterisation)."""
        if self.simplex:
            return self
        if self.positive or self.lower is not None or self.upper is not None:
            raise ModelError(f"{what}: a Param for a probability table is kept on the simplex (softmax); "
                             f"drop positive/lower/upper")
        value = self.unconstrained
        if value.dim() < 1 or bool((value < 0).any()) or bool(((value.sum(-1) - 1).abs() > 1e-6).any()):
            raise ModelError(f"{what}: a Param table must be non-negative with rows (the last axis) summing to 1; "
                             f"normalise it before wrapping it in msp.Param")
        clone = object.__new__(Param)
        clone.__dict__.update(self.__dict__)
        clone.simplex = True
        # log(0) = -inf: a structural zero stays zero under softmax.
        clone.unconstrained = torch.log(value)
        return clone

    def with_unconstrained(self, unconstrained: torch.Tensor) -> Param:
        """The same constraint at another unconstrained value (used by ``msp.fit``; keeps autograd)."""
        clone = object.__new__(Param)
        clone.__dict__.update(self.__dict__)
        clone.unconstrained = unconstrained
        return clone

    # -- files -------------------------------------------------------------------------------
    def to_spec(self) -> dict:
        spec = {"value": self.value.detach().tolist()}
        if self.simplex:
            spec["simplex"] = True
        if self.positive:
            spec["positive"] = True
        elif self.lower is not None:
            spec["lower"] = self.lower
        if self.upper is not None:
            spec["upper"] = self.upper
        return {"param": spec}

    @classmethod
    def from_spec(cls, spec: dict) -> Param:
        body = spec["param"]
        value = _as_float64(body["value"], "Param value")
        if body.get("simplex"):
            return cls(value).as_simplex()
        return cls(value, positive=body.get("positive", False), lower=body.get("lower"), upper=body.get("upper"))

    def __repr__(self) -> str:
        bounds = "simplex" if self.simplex else ", ".join(
            f"{k}={v}" for k, v in (("lower", self.lower), ("upper", self.upper)) if v is not None)
        value = self.value.detach()
        shown = f"{float(value):.6g}" if value.dim() == 0 else f"shape={tuple(value.shape)}"
        return f"Param({shown}{', ' + bounds if bounds else ''})"


def is_param_spec(value) -> bool:
    return isinstance(value, dict) and set(value) == {"param"}


def decode(value):
    """Turn ``{"param": ...}`` entries of a CPD spec (also inside lists) back into ``Param`` objects."""
    if is_param_spec(value):
        return Param.from_spec(value)
    if isinstance(value, list) and any(is_param_spec(v) or isinstance(v, list) for v in value):
        return [decode(v) for v in value]
    return value


__all__ = ["Param", "decode", "is_param_spec"]
