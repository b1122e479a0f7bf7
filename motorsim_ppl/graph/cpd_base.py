"""The base of every CPD family: parent references, the ``CPD`` class and the helpers families share.

``cpd.py`` (discrete families, ``Fn``) and ``cpd_real.py`` (linear-Gaussian families)
both build on this module, so neither imports the other's internals (no import cycle);
``motorsim_ppl.graph.cpd`` re-exports every name, so imports from there keep working.
"""
from __future__ import annotations

import functools
import inspect
import math
import re
from dataclasses import dataclass

import torch

from ..errors import ModelError
from .noise import as_tensor as _tensor  # one numeric coercion for CPD arguments and noise forms
from .params import Param

_PARENT = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_.]*)\s*(\[\s*t\s*-\s*(\d+)\s*\])?\s*$")


@dataclass(frozen=True)
class ParentRef:
    """A parent reference: node ``name`` at lag 0 (same slice) or 1 (previous slice)."""

    name: str
    lag: int = 0

    def __str__(self) -> str:
        return f"{self.name}[t-1]" if self.lag else self.name


def parse_parent(text, child: str = "?") -> ParentRef:
    if isinstance(text, ParentRef):
        return text
    match = _PARENT.match(str(text))
    if not match:
        raise ModelError(f"node {child!r}: cannot parse parent {text!r}; write 'name' or 'name[t-1]'")
    lag = int(match.group(3) or 0)
    if lag > 1:
        raise ModelError(
            f"node {child!r}: parent {text!r} reaches back {lag} slices; a two-slice DBN allows lag 0 or 1 "
            f"(add an explicit copy node that persists the older value)")
    return ParentRef(match.group(1), lag)


def _check_scale(scale: torch.Tensor, node: str, family: str) -> None:
    if not bool(torch.isfinite(scale).all()) or bool((scale <= 0).any()):
        raise ModelError(
            f"node {node!r}: {family} scale must be finite and > 0, got {scale.tolist()}; "
            f"give the noise standard deviation as a positive number")


def sample_categorical(probs: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Inverse-CDF draw from ``probs`` ``S + (K,)``; zero-probability values are never drawn.

    ``torch.distributions.Categorical`` clamps probabilities to ``eps``; this
    does not: a category of zero width in the CDF cannot be selected.
    """
    cdf = probs.double().cumsum(-1)
    u = torch.rand(probs.shape[:-1], dtype=torch.float64, generator=generator, device=probs.device)
    index = torch.searchsorted(cdf, (u * cdf[..., -1]).unsqueeze(-1), right=True).squeeze(-1)
    # Round-off can push u * total onto total: fall back to the last value with mass.
    arange = torch.arange(probs.shape[-1], device=probs.device)
    last_positive = ((probs > 0).long() * arange).amax(-1)
    return torch.where(index >= probs.shape[-1], last_positive, index)


def sample_categorical_rows(rows: torch.Tensor, row: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """``sample_categorical(rows[row])`` without building the ``S + (K,)`` probabilities: same draws, same bits.

    ``rows`` ``(C, K)`` holds one distribution per parent configuration and ``row``
    ``S`` picks one per draw. The CDF is summed once per row instead of once per
    draw and searched as a 1-D sequence, so the cost is ``C`` searches of ``S``
    values instead of ``O(S K)`` work (it matters for large repertoires).
    """
    cdf = rows.double().cumsum(-1)
    u = torch.rand(row.shape, dtype=torch.float64, generator=generator, device=rows.device)
    scaled = u * cdf[:, -1][row]
    index = torch.searchsorted(cdf[0], scaled, right=True)
    for config in range(1, rows.shape[0]):
        index = torch.where(row == config, torch.searchsorted(cdf[config], scaled, right=True), index)
    arange = torch.arange(rows.shape[-1], device=rows.device)
    last_positive = ((rows > 0).long() * arange).amax(-1)
    return torch.where(index >= rows.shape[-1], last_positive[row], index)


def take_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` (rows ``(K, *F)`` picked by ``index`` ``S`` -> ``S + F``) via ``index_select``.

    Same values as advanced indexing; it skips the generic indexing machinery,
    which costs more than the copy at the engine's sizes (one call per step).
    """
    return torch.index_select(table, 0, index.reshape(-1)).reshape(*index.shape, *table.shape[1:])


def gaussian_log_prob(value, mean, scale) -> torch.Tensor:
    """Diagonal Gaussian log-density summed over the last dim: ``S + (D,) -> S``."""
    z = (value - mean) / scale
    return (-0.5 * z * z - torch.log(scale) - 0.5 * math.log(2 * math.pi)).sum(-1)


def _walk_params(value, path: str):
    """``(path, Param)`` for every ``Param`` in a constructor argument (lists searched, e.g. ``weights.0``)."""
    if isinstance(value, Param):
        yield path, value
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            yield from _walk_params(item, f"{path}.{index}")
    elif isinstance(value, dict):   # Fn's named parameters
        for key, item in value.items():
            yield from _walk_params(item, f"{path}.{key}")


def _replace_params(value, replace):
    if isinstance(value, Param):
        return replace(value)
    if isinstance(value, (list, tuple)) and any(True for _ in _walk_params(value, "")):
        return type(value)(_replace_params(item, replace) for item in value)
    if isinstance(value, dict):
        return {key: _replace_params(item, replace) for key, item in value.items()}
    return value


def _record_arguments(init):
    """Wrap a family's ``__init__`` so the CPD remembers its arguments (``Param``s included) by name."""
    signature = inspect.signature(init)

    @functools.wraps(init)
    def wrapped(self, *args, **kwargs):
        if "_arguments" not in self.__dict__:  # the outermost constructor names the arguments
            bound = signature.bind(self, *args, **kwargs)
            self._arguments = {k: v for k, v in bound.arguments.items() if k != "self"}
        init(self, *args, **kwargs)

    return wrapped


def _spec_with_params(to_spec):
    """Wrap a family's ``to_spec`` so a ``Param`` argument is written as ``{"param": ...}`` (it stays learnable)."""

    @functools.wraps(to_spec)
    def wrapped(self):
        spec = to_spec(self)
        for name, value in getattr(self, "_arguments", {}).items():
            if name in spec and any(True for _ in _walk_params(value, name)):
                spec[name] = _replace_params(value, Param.to_spec)
        return spec

    return wrapped


class CPD:
    """Base class. Subclasses set ``family`` and implement the methods below.

    Any numeric argument may be an ``msp.Param`` (learnable): the family sees
    its constrained value as a tensor, and the CPD keeps its constructor
    arguments so ``params()`` lists the Params and ``rebuild`` makes the same
    CPD at other values (``msp.fit``); specs write Params as ``{"param": ...}``.
    """

    family = "CPD"
    child_space: type = object

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "__init__" in cls.__dict__:
            cls.__init__ = _record_arguments(cls.__dict__["__init__"])
        if "to_spec" in cls.__dict__:
            cls.to_spec = _spec_with_params(cls.__dict__["to_spec"])

    def params(self) -> list[tuple[str, Param]]:
        """The learnable arguments, ``[(argument path, Param), ...]`` (e.g. ``("gain", Param)``)."""
        found = []
        for name, value in getattr(self, "_arguments", {}).items():
            if name != "given":
                found.extend(_walk_params(value, name))
        return found

    def rebuild(self, replace) -> CPD:
        """A new, unbound CPD of this family with every ``Param`` ``p`` replaced by ``replace(p)``."""
        arguments = {k: _replace_params(v, replace) for k, v in self._arguments.items()}
        return type(self)(**arguments)

    def __init__(self, given=()):
        if isinstance(given, str):
            given = [given]
        self._given_raw = tuple(given)
        self.parents: tuple[ParentRef, ...] = ()
        self.node: str | None = None

    # -- declaration ---------------------------------------------------------------
    def bind(self, node: str, space, init: CPD | None = None) -> CPD:
        """Attach to ``node``: parse parents, check the child's space. Returns self."""
        if self.node is not None and self.node != node:
            raise ModelError(f"node {node!r}: this {self.family} CPD already belongs to node {self.node!r}; "
                             f"create a new CPD object per node")
        self.node = node
        if not isinstance(space, self.child_space):
            raise ModelError(f"node {node!r}: a {self.family} CPD needs a {self.child_space.__name__} node, "
                             f"not {space}")
        self.parents = tuple(parse_parent(p, node) for p in self._given_raw)
        self.space = space
        return self

    def check_parents(self, parent_spaces: list) -> None:
        """Validate shapes against the parents' spaces (called once all nodes exist)."""

    # -- numerics ------------------------------------------------------------------
    def sample(self, parents: list, generator: torch.Generator | None, shape=()) -> torch.Tensor:
        """Draw the child given its parents; ``shape`` is the batch shape ``S`` to expand to."""
        raise NotImplementedError

    def log_prob(self, value: torch.Tensor, parents: list) -> torch.Tensor:
        raise NotImplementedError

    def distribution(self, parents: list) -> torch.distributions.Distribution:
        """A torch distribution with the same law (for Pyro and ``Fn`` interop)."""
        raise NotImplementedError

    def cast(self, dtype: torch.dtype, device=None) -> CPD:
        """A copy whose real parameters live in ``dtype`` on ``device`` (tables stay float64)."""
        return self

    def to_spec(self) -> dict:
        return {"family": self.family, "given": [str(p) for p in self._given_raw]}

    def __repr__(self) -> str:
        return f"{self.family}(given={[str(p) for p in self._given_raw]})"


CPD.__init__ = _record_arguments(CPD.__init__)   # families without their own __init__ (Persist) too


def _copy_with(cpd: CPD, **tensors) -> CPD:
    clone = object.__new__(type(cpd))
    clone.__dict__.update(cpd.__dict__)
    clone.__dict__.update(tensors)
    return clone


# Public spellings for the families in other modules (cpd.py, cpd_real.py) to import.
as_tensor, check_scale, copy_with = _tensor, _check_scale, _copy_with
