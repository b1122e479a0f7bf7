"""Conditional probability distributions (CPDs) of a DBN node.

Every family takes ``given=[...]``: the parents in order, each a node name of the
same slice (``"x"``) or of the previous slice (``"x[t-1]"``). A CPD is bound to
its node when the node is declared (``DBN.node``), which checks its shapes
against the node's space and resolves implicit parents (``Persist``, ``Sticky``).

Shapes
------
Parent values arrive batched over any leading dims ``S`` (``(B, P)`` inside the
SMC engine): discrete ``S`` (int64), real ``S + (D,)``. ``sample`` returns the
child's values ``S + E`` and ``log_prob`` returns ``S``.

Real families are linear-Gaussian given their discrete parents: ``linear_form``
returns the weights, bias and noise scale so that exact engines, the optimal
proposal and Rao-Blackwellisation can be derived from the declaration.
"""
from __future__ import annotations

import functools
import inspect
import math
import re
from dataclasses import dataclass

import torch

from ..errors import ModelError
from .params import Param, decode
from .spaces import Discrete, Real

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


def _tensor(value, name: str, node: str) -> torch.Tensor:
    if isinstance(value, Param):
        return value.value
    if isinstance(value, torch.Tensor):
        return value if value.is_floating_point() else value.double()
    try:
        return torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError) as error:
        raise ModelError(f"node {node!r}: {name} must be numeric, got {value!r} ({error})") from None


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


def _replace_params(value, replace):
    if isinstance(value, Param):
        return replace(value)
    if isinstance(value, (list, tuple)) and any(True for _ in _walk_params(value, "")):
        return type(value)(_replace_params(item, replace) for item in value)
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


# ---------------------------------------------------------------------------------
# Discrete families
# ---------------------------------------------------------------------------------
class DiscreteCPD(CPD):
    child_space = Discrete

    def full_table(self, parent_cards: list[int]) -> torch.Tensor:
        """Probabilities ``(*parent_cards, card)`` for exact engines (float64)."""
        raise NotImplementedError

    def probs(self, parents: list) -> torch.Tensor:
        """Probabilities of the child, ``S + (card,)``."""
        raise NotImplementedError

    def sample(self, parents, generator, shape=()):
        probs = self.probs(parents)
        return sample_categorical(probs.expand(*shape, probs.shape[-1]) if shape else probs, generator)

    def log_prob(self, value, parents):
        probs = self.probs(parents)
        probs = probs.expand(*torch.broadcast_shapes(probs.shape[:-1], value.shape), probs.shape[-1])
        index = value.long().clamp(0, probs.shape[-1] - 1).expand(probs.shape[:-1]).unsqueeze(-1)
        # log(0) = -inf exactly: zero probabilities stay zero.
        return torch.log(torch.gather(probs, -1, index).squeeze(-1))

    def distribution(self, parents):
        return torch.distributions.Categorical(probs=self.probs(parents))


class Table(DiscreteCPD):
    """Conditional probability table; ``probs`` has shape ``(*parent_cards, card)``.

    Rows (the last axis) must sum to 1 within 1e-6; all parents must be discrete.
    """

    family = "Table"

    def __init__(self, probs, given=()):
        super().__init__(given)
        if isinstance(probs, Param):
            # A learnable table stays normalised: softmax over its last axis.
            probs = probs.as_simplex(f"Table probs (given={list(self._given_raw)})")
            self._arguments["probs"] = probs
        self.table = probs

    def bind(self, node, space, init=None):
        super().bind(node, space, init)
        table = _tensor(self.table, "Table probs", node)
        if table.dim() < 1 or table.shape[-1] != space.card:
            raise ModelError(f"node {node!r}: Table probs have shape {tuple(table.shape)}, but the last axis must "
                             f"be the node's {space.card} values: expected shape (*parent_cards, {space.card})")
        if table.dim() - 1 != len(self.parents):
            raise ModelError(f"node {node!r}: Table probs have {table.dim() - 1} parent axes, shape "
                             f"{tuple(table.shape)}, but given={[str(p) for p in self.parents]} names "
                             f"{len(self.parents)} parents: expected shape (*parent_cards, {space.card})")
        if not bool(torch.isfinite(table).all()) or bool((table < 0).any()):
            raise ModelError(f"node {node!r}: Table probs must be finite and non-negative")
        sums = table.sum(-1)
        bad = (sums - 1).abs() > 1e-6
        if bool(bad.any()):
            where = tuple(int(i) for i in bad.nonzero()[0]) if table.dim() > 1 else ()
            raise ModelError(f"node {node!r}: Table row {list(where)} sums to {float(sums[where]):.6g}, not 1 "
                             f"(within 1e-6); normalise each row over the last axis")
        self.table = table / sums.unsqueeze(-1)
        return self

    def check_parents(self, parent_spaces):
        for ref, space in zip(self.parents, parent_spaces):
            if not isinstance(space, Discrete):
                raise ModelError(f"node {self.node!r}: Table parent {str(ref)!r} is {space}; a Table can only "
                                 f"condition on Discrete parents (use Fn for a real-valued parent)")
        expected = tuple(s.card for s in parent_spaces) + (self.space.card,)
        if tuple(self.table.shape) != expected:
            raise ModelError(f"node {self.node!r}: Table probs have shape {tuple(self.table.shape)}, expected "
                             f"{expected} for parents {[str(p) for p in self.parents]} and {self.space.card} values")

    def probs(self, parents):
        table = self.table
        if not parents:
            return table
        return table[tuple(p.long() for p in parents)]

    def sample(self, parents, generator, shape=()):
        card = self.space.card
        configs = self.table.numel() // card
        # Row-wise search pays when the parent configurations are few next to the values.
        if configs > 1 and 2 * configs > card:
            return super().sample(parents, generator, shape)
        row = torch.zeros((), dtype=torch.long, device=self.table.device)
        for parent, parent_card in zip(parents, self.table.shape[:-1]):
            row = row * parent_card + parent.long()
        row = row.expand(*shape) if shape else row
        return sample_categorical_rows(self.table.reshape(configs, card), row, generator)

    def full_table(self, parent_cards):
        return self.table

    def cast(self, dtype, device=None):
        return _copy_with(self, table=self.table.to(device=device))

    def to_spec(self):
        return {**super().to_spec(), "probs": self.table.tolist()}


class Persist(CPD):
    """The node keeps its previous value: ``x_t = x_{t-1}`` (parent ``self[t-1]`` implicit)."""

    family = "Persist"

    def bind(self, node, space, init=None):
        if self._given_raw:
            raise ModelError(f"node {node!r}: Persist takes no parents (its parent is {node}[t-1])")
        self._given_raw = (f"{node}[t-1]",)
        self.node = None
        self.child_space = type(space)
        super().bind(node, space, init)
        self._given_raw = ()
        return self

    def sample(self, parents, generator, shape=()):
        return parents[0].clone()

    def log_prob(self, value, parents):
        same = value == parents[0]
        if isinstance(self.space, Real):
            same = same.all(-1)
        zero = torch.zeros(same.shape, dtype=torch.float64, device=value.device)
        return torch.where(same, zero, torch.full_like(zero, -math.inf))

    def full_table(self, parent_cards):
        return torch.eye(self.space.card, dtype=torch.float64)

    def probs(self, parents):
        return torch.nn.functional.one_hot(parents[0].long(), self.space.card).double()

    def distribution(self, parents):
        if isinstance(self.space, Discrete):
            return torch.distributions.Categorical(probs=self.probs(parents))
        import pyro.distributions

        return pyro.distributions.Delta(parents[0], event_dim=1)


class Input(CPD):
    """An exogenous input (``net.node(name, space, input=True)``): given each frame, never inferred.

    Its value arrives with the observations (a control, a time-varying index) and
    adds no likelihood term: ``log_prob`` is zero and, as a discrete factor, its
    table is all ones. It has no parents and cannot be sampled: a missing input
    is an error (``observations.py`` names the frame).
    """

    family = "Input"

    def bind(self, node, space, init=None):
        self.child_space = type(space)
        return super().bind(node, space, init)

    def sample(self, parents, generator, shape=()):
        raise ModelError(f"input node {self.node!r} has no distribution to sample from; supply its value in "
                         f"every frame with the observations (e.g. {{{self.node!r}: values}})")

    def log_prob(self, value, parents):
        shape = value.shape if isinstance(self.space, Discrete) else value.shape[:-1]
        return torch.zeros(shape, dtype=torch.float64, device=value.device)

    def full_table(self, parent_cards):
        return torch.ones(self.space.card, dtype=torch.float64)

    def to_spec(self):
        return {"family": self.family, "given": []}


class Sticky(DiscreteCPD):
    """Keeps its value with probability ``stay``, else redraws.

    The redraw uses the node's ``init`` CPD given its (current-slice) parents, or
    the uniform distribution when the node has no ``init``. Parents: ``self[t-1]``
    followed by the init CPD's parents.
    """

    family = "Sticky"

    def __init__(self, stay, given=()):
        super().__init__(given)
        self.stay = stay

    def bind(self, node, space, init=None):
        if self._given_raw:
            raise ModelError(f"node {node!r}: Sticky takes no given=; its parents are {node}[t-1] and the "
                             f"parents of the node's init CPD")
        stay = _tensor(self.stay, "Sticky stay", node)
        if stay.dim() != 0 or not (0.0 <= float(stay) <= 1.0):
            raise ModelError(f"node {node!r}: Sticky stay must be a probability in [0, 1], got {self.stay!r}")
        # A plain number stays a float (as before); a Param stays a tensor so its gradient flows.
        self.stay = stay if isinstance(self.stay, Param) else float(stay)
        if init is not None and not isinstance(init, DiscreteCPD):
            raise ModelError(f"node {node!r}: Sticky redraws from the init CPD, which must be discrete")
        self.redraw = init
        extra = [str(p) for p in init.parents] if init is not None else []
        if any(p.lag for p in (init.parents if init is not None else ())):
            raise ModelError(f"node {node!r}: the init CPD of a Sticky node cannot have [t-1] parents")
        self._given_raw = (f"{node}[t-1]", *extra)
        super().bind(node, space, init)
        self._given_raw = ()
        return self

    def _redraw_probs(self, parents, like):
        if self.redraw is None:
            card = self.space.card
            return torch.full((*like.shape, card), 1.0 / card, dtype=torch.float64, device=like.device)
        return self.redraw.probs(parents[1:]).expand(*like.shape, self.space.card)

    def probs(self, parents):
        previous = parents[0].long()
        keep = torch.nn.functional.one_hot(previous, self.space.card).double()
        return self.stay * keep + (1 - self.stay) * self._redraw_probs(parents, previous)

    def full_table(self, parent_cards):
        card = self.space.card
        keep = torch.eye(card, dtype=torch.float64).reshape(card, *([1] * (len(parent_cards) - 1)), card)
        if self.redraw is None:
            redraw = torch.full((card,), 1.0 / card, dtype=torch.float64)
        else:
            redraw = self.redraw.full_table(parent_cards[1:])
        return self.stay * keep + (1 - self.stay) * redraw.unsqueeze(0)

    def cast(self, dtype, device=None):
        redraw = self.redraw.cast(dtype, device) if self.redraw is not None else None
        return _copy_with(self, redraw=redraw)

    def to_spec(self):
        return {"family": self.family, "given": [], "stay": float(self.stay)}


class Fn(CPD):
    """Any callable of the parents' values returning a torch/Pyro distribution.

    The distribution must be batched over the particle dims (``batch_shape == S``)
    with the child's event shape. SMC only: exact engines refuse ``Fn`` by name.
    """

    family = "Fn"

    def __init__(self, fn, given=()):
        super().__init__(given)
        if not callable(fn):
            raise ModelError(f"Fn needs a callable, got {fn!r}")
        self.fn = fn

    def bind(self, node, space, init=None):
        self.child_space = type(space)
        return super().bind(node, space, init)

    def distribution(self, parents):
        return self.fn(*parents)

    def sample(self, parents, generator, shape=()):
        dist = self.fn(*parents)
        if shape and tuple(dist.batch_shape) != tuple(shape):
            dist = dist.expand(shape)
        # torch distributions draw from the global RNG: seed it from our generator so
        # runs stay reproducible and resumable.
        seed = int(torch.randint(0, 2**62, (), generator=generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            value = dist.sample()
        return value.long() if isinstance(self.space, Discrete) else value

    def log_prob(self, value, parents):
        return self.fn(*parents).log_prob(value)

    def to_spec(self):
        raise ModelError(f"node {self.node!r}: an Fn CPD wraps Python code and has no file form; "
                         f"replace it with a built-in family to save the spec")


# The real (linear-Gaussian) families live in cpd_real.py; re-exported here so
# ``motorsim_ppl.graph.cpd`` stays the one place to import CPDs from.
from .cpd_real import Attractor, Gaussian, Kinematic, LinearForm, LinearGaussian, RealCPD  # noqa: E402, F401

FAMILIES = {cls.family: cls for cls in (Table, Persist, Sticky, Gaussian, LinearGaussian, Attractor, Kinematic)}


def cpd_from_spec(spec: dict) -> CPD:
    family = spec.get("family")
    if family not in FAMILIES:
        raise ModelError(f"unknown CPD family {family!r} in spec; expected one of {sorted(FAMILIES)}")
    args = {k: decode(v) for k, v in spec.items() if k != "family"}
    if family in ("Persist", "Sticky"):
        args.pop("given", None)
    return FAMILIES[family](**args)
