"""Layers: DBN fragments stacked into one hierarchy (the paper's §4, "future work").

A *layer* is a fragment of a two-slice DBN with one *interface* node. Stacking
layers, top first, wires each layer's interface node in as the *context* of the
layer below it: the upper layer's variable is a parent of (a prior for) the
lower layer's nodes. The stack is one ``DBN``, so one compiled filter carries
the priors down and the evidence up, and ``msp.exact`` applies to the stack
whenever the whole network admits an exact engine.

Writing a layer type needs nothing from ``inference/``: subclass ``Layer``, set
``interface`` and implement ``declare(scope)`` with ``scope.node(...)`` calls
written in *local* names. The scope namespaces them (``"reach.x"``), so two
layers may both have an ``i``; the reserved parent name ``"context"`` stands
for the interface node of the layer above (``scope.context_space`` tells its
space). A parent name that contains a ``'.'`` is taken as already qualified
(a node of another layer).

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl import cpd
>>> from motorsim_ppl.graph.layers import Layer, stack
>>> class Coin(Layer):
...     interface = "h"
...     def declare(self, scope):
...         given = ["context"] if scope.context else []
...         probs = [[0.9, 0.1], [0.1, 0.9]] if scope.context else [0.5, 0.5]
...         scope.node("h", msp.Discrete(2), init=cpd.Table(probs, given=given))
...         scope.node("o", msp.Discrete(2), cpd=cpd.Table([[0.8, 0.2], [0.2, 0.8]], given=["h"]), observed=True)
>>> net = stack(Coin("top"), Coin("bottom"))
>>> sorted(net.nodes)
['bottom.h', 'bottom.o', 'top.h', 'top.o']
>>> net.interface("top"), net.layer("bottom").context
('top.h', 'top.h')

Shapes: layers only declare; the compiled filter's shapes are those of any
DBN (values ``(B, P, *E)``, marginals ``(T, K)``).
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import ModelError
from .cpd import CPD, ParentRef, parse_parent
from .dbn import DBN

CONTEXT = "context"


class Layer:
    """Base class of a layer type.

    Subclasses set ``interface`` (the local name of the node the layer below
    receives as its context, or ``None`` for a bottom-only layer) and implement
    ``declare``. ``name`` is the layer's default namespace.
    """

    interface: str | None = None

    def __init__(self, name: str):
        if not isinstance(name, str) or not name.replace("_", "a").isalnum() or name[0].isdigit():
            raise ModelError(f"layer name {name!r} must be an identifier (letters, digits, '_'; no '.')")
        self.name = name

    def declare(self, scope: Scope) -> None:
        """Declare the layer's nodes with ``scope.node(local_name, space, cpd=..., init=...)``."""
        raise NotImplementedError(f"{type(self).__name__}.declare(scope) is not implemented")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


@dataclass(frozen=True)
class LayerInfo:
    """What a hierarchy records about one stacked layer (all names qualified)."""

    name: str
    namespace: str
    layer: Layer
    nodes: tuple[str, ...]
    interface: str | None
    context: str | None


class Scope:
    """Where one layer declares its nodes: local names in, qualified names in the network.

    ``context`` is the qualified name of the upper layer's interface node
    (``None`` for the top layer), ``context_space`` its space and
    ``context_static`` whether it never changes after slice 0.
    """

    def __init__(self, net: DBN, layer: Layer, namespace: str, context: str | None):
        self.net, self.layer, self.namespace, self.context = net, layer, namespace, context
        self.declared: list[str] = []

    @property
    def context_space(self):
        return None if self.context is None else self.net.nodes[self.context].space

    @property
    def context_static(self) -> bool:
        """Whether the context keeps its slice-0 value (a static context induces a persistent prior)."""
        return self.context is not None and self.net.nodes[self.context].static

    def qualify(self, local: str) -> str:
        """The network name of a local node name (``"x"`` -> ``"reach.x"``)."""
        if local == CONTEXT:
            if self.context is None:
                raise ModelError(f"layer {self.layer.name!r} uses the parent 'context' but it is the top layer; "
                                 f"give it a prior without context, or stack a layer above it")
            return self.context
        if "." in local or not self.namespace:
            return local
        return f"{self.namespace}.{local}"

    def resolve(self, parent, child: str = "?") -> str:
        """A parent reference (``"x"``, ``"x[t-1]"``, ``"context"``) in network names."""
        ref = parse_parent(parent, child)
        name = self.qualify(ref.name)
        return str(ParentRef(name, ref.lag))

    def node(self, local: str, space, *, cpd: CPD | None = None, init: CPD | None = None,
             observed: bool = False) -> str:
        """Declare ``local`` (see ``DBN.node``); parents in ``given`` are local names. Returns the network name."""
        if local == CONTEXT:
            raise ModelError(f"layer {self.layer.name!r}: 'context' is reserved for the upper layer's interface "
                             f"node; name the node differently")
        if not isinstance(local, str) or "." in local:
            raise ModelError(f"layer {self.layer.name!r}: node name {local!r} must be local (no '.'); the "
                             f"layer's namespace {self.namespace!r} is added for you")
        name = self.qualify(local)
        if name in self.net.nodes:
            owner = next((info.name for info in getattr(self.net, "layers", ()) if name in info.nodes), None)
            where = f"layer {owner!r}" if owner else "an earlier declaration"
            raise ModelError(f"layer {self.layer.name!r}: node {name!r} is already declared by {where}; give the "
                             f"layers distinct namespaces (stack(..., namespaces=[...]))")
        for value in (cpd, init):
            if value is not None:
                self._qualify_parents(value, name)
        self.net.node(name, space, cpd=cpd, init=init, observed=observed)
        self.declared.append(name)
        return name

    def _qualify_parents(self, cpd: CPD, node: str) -> None:
        if not isinstance(cpd, CPD):
            return  # DBN.node reports the wrong type, naming the node
        if cpd.node is not None:
            raise ModelError(f"node {node!r}: this {cpd.family} CPD already belongs to node {cpd.node!r}; "
                             f"create a new CPD object per node")
        # Rewritten before binding, so the CPD binds (and validates) in network names.
        cpd._given_raw = tuple(self.resolve(parent, node) for parent in cpd._given_raw)


class Hierarchy(DBN):
    """A ``DBN`` built from stacked layers; it remembers which node belongs to which layer.

    Compile it, run it and hand it to ``msp.exact`` like any ``DBN``.
    """

    def __init__(self, name: str = "hierarchy"):
        super().__init__(name)
        self.layers: tuple[LayerInfo, ...] = ()

    def layer(self, name: str) -> LayerInfo:
        for info in self.layers:
            if info.name == name:
                return info
        raise ModelError(f"hierarchy {self.name!r} has no layer {name!r}; layers: {[i.name for i in self.layers]}")

    def interface(self, name: str) -> str | None:
        """The network name of layer ``name``'s interface node."""
        return self.layer(name).interface

    def observations(self, layer: str, observations: dict) -> dict:
        """Observations keyed by layer ``layer``'s local names (``clip.observations``: ``{"z": ...}``),
        re-keyed by the network's names (``{"reach.z": ...}``), ready for ``run``.

        ``ModelError`` when a local name is not an observed node of that layer.
        """
        info = self.layer(layer)
        out = {}
        for local, value in observations.items():
            name = f"{info.namespace}.{local}" if info.namespace else local
            if name not in info.nodes or not self.nodes[name].observed:
                observed = [n for n in info.nodes if self.nodes[n].observed]
                raise ModelError(f"layer {layer!r} has no observed node {local!r} (network name {name!r}); its "
                                 f"observed nodes: {observed}")
            out[name] = value
        return out

    def to_spec(self) -> dict:
        spec = super().to_spec()
        spec["layers"] = [{"name": i.name, "namespace": i.namespace, "type": type(i.layer).__name__,
                           "nodes": list(i.nodes), "interface": i.interface, "context": i.context}
                          for i in self.layers]
        return spec


def _namespaces(layers, namespaces) -> list[str]:
    if namespaces is None:
        return [layer.name for layer in layers]
    namespaces = list(namespaces)
    if len(namespaces) != len(layers):
        raise ModelError(f"stack: {len(namespaces)} namespaces for {len(layers)} layers; give one per layer "
                         f"('' puts a layer's nodes at the top level)")
    for namespace in namespaces:
        if not isinstance(namespace, str) or (namespace and not namespace.replace("_", "a").isalnum()):
            raise ModelError(f"stack: namespace {namespace!r} must be '' or an identifier without '.'")
    return namespaces


def stack(*layers: Layer, name: str = "hierarchy", namespaces=None) -> Hierarchy:
    """Stack ``layers`` (top first) into one ``Hierarchy``.

    Layer ``k``'s interface node becomes the ``context`` of layer ``k + 1``.
    ``namespaces`` overrides the layers' names as prefixes, one per layer; an
    empty string declares that layer's nodes unprefixed.
    """
    if len(layers) == 1 and isinstance(layers[0], (list, tuple)):
        layers = tuple(layers[0])
    if not layers:
        raise ModelError("stack() needs at least one layer")
    for layer in layers:
        if not isinstance(layer, Layer):
            raise ModelError(f"stack: {layer!r} is not a Layer; subclass motorsim_ppl.graph.layers.Layer")
    names = [layer.name for layer in layers]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ModelError(f"stack: layer name(s) {duplicates} used twice; give each layer a distinct name")
    net = Hierarchy(name)
    context = None
    for index, (layer, namespace) in enumerate(zip(layers, _namespaces(layers, namespaces))):
        scope = Scope(net, layer, namespace, context)
        layer.declare(scope)
        interface = scope.qualify(layer.interface) if layer.interface is not None else None
        if interface is not None and interface not in scope.declared:
            raise ModelError(f"layer {layer.name!r}: its interface node {layer.interface!r} was not declared by "
                             f"declare(); declare it or set interface to one of {scope.declared}")
        if interface is None and index + 1 < len(layers):
            raise ModelError(f"layer {layer.name!r} has no interface node, so the layer below it "
                             f"({layers[index + 1].name!r}) has no context; set {type(layer).__name__}.interface")
        net.layers += (LayerInfo(layer.name, namespace, layer, tuple(scope.declared), interface, context),)
        context = interface
    return net


__all__ = ["CONTEXT", "Hierarchy", "Layer", "LayerInfo", "Scope", "stack"]
