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

import math

import torch

from ..errors import ModelError
from ..shapes import broadcast_shapes
from .cpd_base import (  # noqa: F401  (re-exported: motorsim_ppl.graph.cpd is where CPDs are imported from)
    CPD,
    ParentRef,
    gaussian_log_prob,
    parse_parent,
    sample_categorical,
    sample_categorical_rows,
    take_rows,
)
from .cpd_base import as_tensor as _tensor
from .cpd_base import check_scale as _check_scale  # noqa: F401  (kept for families added here)
from .cpd_base import copy_with as _copy_with
from .params import Param, decode
from .spaces import Discrete, Real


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
        probs = probs.expand(*broadcast_shapes(probs.shape[:-1], value.shape), probs.shape[-1])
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
    ``params={"a": msp.Param(0.5), "b": 2.0}`` passes named numbers to the callable as
    keyword arguments (float64 tensors), ``fn(*parents, a=..., b=...)``; Params among
    them are learnable (``msp.fit(..., engine="svi")``).
    """

    family = "Fn"

    def __init__(self, fn, given=(), params=None):
        super().__init__(given)
        if not callable(fn):
            raise ModelError(f"Fn needs a callable, got {fn!r}")
        if params is not None and (not isinstance(params, dict) or not all(isinstance(k, str) for k in params)):
            raise ModelError(f"Fn params must be a dict {{keyword name: number or msp.Param}}, got {params!r}; "
                             f"the callable receives them as keyword arguments")
        self.fn = fn
        self.fn_params = dict(params or {})

    def keywords(self) -> dict:
        """The named parameters' values (Params constrained, differentiable), as the callable receives them."""
        return {k: v.value if isinstance(v, Param) else torch.as_tensor(v, dtype=torch.float64)
                for k, v in self.fn_params.items()}

    def bind(self, node, space, init=None):
        self.child_space = type(space)
        return super().bind(node, space, init)

    def distribution(self, parents):
        return self.fn(*parents, **self.keywords())

    def _checked(self, dist, shape=()):
        """``dist`` batched as ``shape`` with the child's event shape, or ``ModelError`` saying what came back."""
        node = getattr(self, "node", "?")
        if not isinstance(dist, torch.distributions.Distribution):
            raise ModelError(f"node {node!r}: its Fn returned {type(dist).__name__}, not a torch/Pyro distribution")
        event = tuple(getattr(self.space, "event_shape", ())) if getattr(self, "space", None) is not None else None
        if event is not None and tuple(dist.event_shape) != event:
            missing = len(event) - len(dist.event_shape)
            hint = (f"; wrap it as torch.distributions.Independent(dist, {missing}) (Pyro: dist.to_event({missing}))"
                    if missing > 0 else "")
            raise ModelError(f"node {node!r}: its Fn returned a distribution with event shape "
                             f"{tuple(dist.event_shape)}, expected {event} (the node's space){hint}")
        if shape and tuple(dist.batch_shape) != tuple(shape):
            try:
                if torch.broadcast_shapes(tuple(dist.batch_shape), tuple(shape)) != tuple(shape):
                    raise RuntimeError
                dist = dist.expand(shape)
            except (RuntimeError, ValueError):
                raise ModelError(
                    f"node {node!r}: its Fn returned batch shape {tuple(dist.batch_shape)}, which does not broadcast "
                    f"to the (streams, particles) shape {tuple(shape)}; build the distribution from the parents' "
                    f"values (each (streams, particles, *event)) so it is batched over them") from None
        return dist

    def sample(self, parents, generator, shape=()):
        dist = self._checked(self.distribution(parents), shape)
        # torch distributions draw from the global RNG: seed it from our generator so
        # runs stay reproducible and resumable.
        seed = int(torch.randint(0, 2**62, (), generator=generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            value = dist.sample()
        return value.long() if isinstance(self.space, Discrete) else value

    def log_prob(self, value, parents):
        dist = self.distribution(parents)
        shape = tuple(value.shape[:value.dim() - len(getattr(self.space, "event_shape", ()))])
        return self._checked(dist, shape).log_prob(value)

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
