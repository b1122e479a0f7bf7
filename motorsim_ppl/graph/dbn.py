"""The declarative two-slice dynamic Bayesian network.

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl import cpd
>>> net = msp.DBN("toy")
>>> net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]),
...          cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8]], given=["h[t-1]"]))
>>> net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.8, 0.2], [0.3, 0.7]], given=["h"]), observed=True)
>>> net.validate().step_order
('h', 'o')

A node belongs to slice 0 when it has an ``init`` CPD, or when its ``cpd`` has no
``[t-1]`` parent and all its parents are in slice 0 (Murphy 2002, §2.2). A node
with an ``init`` but no ``cpd`` is static: it keeps its slice-0 value (``Persist``).
The DBN *holds* an ``nx.DiGraph`` (``net.graph``) of intra-slice (``lag=0``) and
inter-slice (``lag=1``) edges; it does not subclass one.
"""
from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from pathlib import Path

import networkx as nx

from ..errors import ModelError
from . import cpd as cpds
from .spaces import Discrete, Real, space_from_spec


@dataclass(frozen=True)
class Node:
    """One declared node. ``cpd`` serves slices ``t >= 1``, ``init`` slice 0."""

    name: str
    space: Discrete | Real
    cpd: cpds.CPD | None
    init: cpds.CPD | None
    observed: bool
    input: bool = False           # an exogenous input: supplied with the observations, no likelihood

    def slice0_cpd(self) -> cpds.CPD | None:
        return self.init if self.init is not None else self.cpd

    def step_cpd(self) -> cpds.CPD:
        return self.cpd if self.cpd is not None else self.static_cpd

    @property
    def static(self) -> bool:
        """True when the value never changes after slice 0 (no cpd, or ``Persist``)."""
        return self.cpd is None or isinstance(self.cpd, cpds.Persist)

    def __post_init__(self):
        if self.cpd is None:
            object.__setattr__(self, "static_cpd", cpds.Persist().bind(self.name, self.space))


@dataclass(frozen=True)
class Structure:
    """What validation derives: slice membership and topological orders."""

    slice0: tuple[str, ...]       # nodes present in slice 0, in topological order
    step_order: tuple[str, ...]   # all nodes of a slice t >= 1, in topological order
    observed: tuple[str, ...]
    latent: tuple[str, ...]
    inputs: tuple[str, ...] = ()  # exogenous inputs (neither observed nor latent), in step order


class DBN:
    """A two-slice DBN template; see the module docstring."""

    def __init__(self, name: str = "dbn"):
        self.name = name
        self.nodes: dict[str, Node] = {}
        self.graph = nx.DiGraph(name=name)
        self._structure: Structure | None = None

    # -- declaration -------------------------------------------------------------------
    def node(self, name: str, space, *, cpd=None, init=None, observed: bool = False, input: bool = False) -> None:
        """Declare a node (checks its CPDs against its space at once; the graph at ``validate``).

        ``input=True`` declares an exogenous input (a control ``u_t``, a time-varying
        index): it takes no CPD, its value is supplied with the observations in every
        frame (slice 0 included) and it adds no likelihood term.
        """
        if not isinstance(name, str) or not name.replace("_", "a").replace(".", "a").isalnum() or name[0].isdigit():
            raise ModelError(f"node name {name!r} must be an identifier (letters, digits, '_', '.')")
        if name in self.nodes:
            raise ModelError(f"node {name!r} is declared twice; give each node a unique name")
        if not isinstance(space, (Discrete, Real)):
            raise ModelError(f"node {name!r}: space must be msp.Discrete(card) or msp.Real(dim), got {space!r}")
        if input:
            if cpd is not None or init is not None or observed:
                raise ModelError(f"input node {name!r} takes no cpd=, init= or observed=: its value is supplied "
                                 f"with the observations in every frame and has no distribution")
            cpd, init = cpds.Input(), cpds.Input()
        if cpd is None and init is None:
            raise ModelError(f"node {name!r} has neither cpd= nor init=; give it at least one CPD")
        if observed and cpd is None:
            raise ModelError(f"observed node {name!r} has no cpd=: an observation needs a CPD (e.g. "
                             f"cpd.Gaussian(scale, given=['x'])) for every slice")
        for label, value in (("cpd", cpd), ("init", init)):
            if value is not None and not isinstance(value, cpds.CPD):
                raise ModelError(f"node {name!r}: {label}= must be a CPD from msp.cpd, got {value!r}")
        if init is not None:
            init.bind(name, space)
            if any(p.lag for p in init.parents):
                raise ModelError(f"node {name!r}: init CPD (slice 0) cannot have [t-1] parents "
                                 f"{[str(p) for p in init.parents if p.lag]}; slice 0 has no previous slice")
        if cpd is not None:
            cpd.bind(name, space, init)
        node = Node(name, space, cpd, init, bool(observed), bool(input))
        self.nodes[name] = node
        self.graph.add_node(name, space=space, observed=node.observed, input=node.input)
        self._structure = None

    def __getitem__(self, name: str) -> Node:
        if name not in self.nodes:
            raise ModelError(self._unknown(name, "node"))
        return self.nodes[name]

    def _unknown(self, name: str, what: str, child: str | None = None) -> str:
        close = difflib.get_close_matches(name, list(self.nodes), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else f"; declared nodes: {sorted(self.nodes)}"
        where = f"node {child!r}: {what}" if child else what
        return f"{where} {name!r} is not a declared node{hint}"

    # -- validation ------------------------------------------------------------------
    def validate(self) -> Structure:
        """Check the whole declaration; returns the derived ``Structure`` (cached)."""
        if self._structure is not None:
            return self._structure
        if not self.nodes:
            raise ModelError(f"DBN {self.name!r} has no nodes; declare some with net.node(...)")
        self._rebuild_graph()
        slice0 = self._slice0_members()
        for node in self.nodes.values():
            for cpd in (node.init, node.cpd):
                if cpd is not None:
                    cpd.check_parents([self.nodes[p.name].space for p in cpd.parents])
            self._check_slice_references(node, slice0)
        step_order = self._topological(lambda n: self.nodes[n].step_cpd(), self.nodes, "slice t>=1")
        order0 = self._topological(lambda n: self.nodes[n].slice0_cpd(), slice0, "slice 0")
        observed = tuple(n for n in step_order if self.nodes[n].observed)
        inputs = tuple(n for n in step_order if self.nodes[n].input)
        latent = tuple(n for n in step_order if not self.nodes[n].observed and not self.nodes[n].input)
        self._structure = Structure(order0, step_order, observed, latent, inputs)
        return self._structure

    def _rebuild_graph(self) -> None:
        self.graph.remove_edges_from(list(self.graph.edges))
        for node in self.nodes.values():
            for label, cpd in (("cpd", node.cpd), ("init", node.init)):
                if cpd is None:
                    continue
                for ref in cpd.parents:
                    if ref.name not in self.nodes:
                        raise ModelError(self._unknown(ref.name, f"{label} parent", node.name))
                    key = (ref.name, node.name)
                    lags = self.graph.edges[key]["lags"] if self.graph.has_edge(*key) else set()
                    self.graph.add_edge(*key, lags=lags | {(label, ref.lag)})

    def _slice0_members(self) -> set[str]:
        members: dict[str, bool] = {}

        def in_slice0(name: str, stack: tuple = ()) -> bool:
            if name in members:
                return members[name]
            node = self.nodes[name]
            if node.init is not None:
                members[name] = True
            elif name in stack:  # an intra-slice cycle; reported by _topological
                return False
            else:
                parents = node.cpd.parents
                members[name] = all(p.lag == 0 and in_slice0(p.name, stack + (name,)) for p in parents)
            return members[name]

        return {n for n in self.nodes if in_slice0(n)}

    def _check_slice_references(self, node: Node, slice0: set[str]) -> None:
        if node.name in slice0:
            cpd = node.slice0_cpd()
            for ref in cpd.parents:
                if ref.name not in slice0:
                    raise ModelError(
                        f"node {node.name!r} is in slice 0 but its parent {ref.name!r} is not (it has no init "
                        f"CPD and depends on the previous slice); give {ref.name!r} an init= CPD")
        for ref in node.step_cpd().parents:
            if ref.lag and ref.name not in slice0:
                raise ModelError(
                    f"node {node.name!r} uses {ref.name}[t-1], but {ref.name!r} has no value in slice 0 to start "
                    f"from; give {ref.name!r} an init= CPD")

    def _topological(self, cpd_of, names, label: str) -> tuple[str, ...]:
        graph = nx.DiGraph()
        graph.add_nodes_from(names)
        for name in names:
            cpd = cpd_of(name)
            for ref in cpd.parents if cpd is not None else ():
                if ref.lag == 0:
                    graph.add_edge(ref.name, name)
        try:
            cycle = nx.find_cycle(graph)
        except nx.NetworkXNoCycle:
            declared = list(self.nodes)
            return tuple(nx.lexicographical_topological_sort(graph, key=declared.index))
        path = " -> ".join([u for u, _ in cycle] + [cycle[0][0]])
        raise ModelError(f"cycle inside {label}: {path}; break it by making one of these parents a "
                         f"previous-slice parent ('name[t-1]')")

    # -- views ------------------------------------------------------------------------
    def parents(self, name: str, slice0: bool = False) -> tuple[cpds.ParentRef, ...]:
        node = self[name]
        cpd = node.slice0_cpd() if slice0 else node.step_cpd()
        return cpd.parents

    def __repr__(self) -> str:
        return f"DBN({self.name!r}, nodes={list(self.nodes)})"

    # -- specs -------------------------------------------------------------------------
    def to_spec(self) -> dict:
        """A JSON-ready dict that ``DBN.from_spec`` turns back into an equal network."""
        nodes = []
        for node in self.nodes.values():
            entry = {"name": node.name, "space": node.space.to_spec(), "observed": node.observed}
            if node.input:
                nodes.append({**entry, "input": True})
                continue
            if node.cpd is not None:
                entry["cpd"] = node.cpd.to_spec()
            if node.init is not None:
                entry["init"] = node.init.to_spec()
            nodes.append(entry)
        return {"format": "motorsim-ppl/dbn", "version": 1, "name": self.name, "nodes": nodes}

    @classmethod
    def from_spec(cls, spec: dict) -> DBN:
        if spec.get("format", "motorsim-ppl/dbn") != "motorsim-ppl/dbn":
            raise ModelError(f"not a motorsim-ppl DBN spec (format={spec.get('format')!r})")
        if not isinstance(spec, dict):
            raise ModelError(f"a DBN spec is a JSON object with 'nodes', got {type(spec).__name__}")
        nodes = spec.get("nodes")
        if not isinstance(nodes, list):
            raise ModelError("DBN spec: 'nodes' must be a list of node entries "
                             "({'name': ..., 'space': {...}, 'cpd': {...}}), got " + repr(type(nodes).__name__))
        net = cls(spec.get("name", "dbn"))
        for index, entry in enumerate(nodes):
            _check_entry(entry, index)
            where = f"DBN spec, node {entry['name']!r}"
            try:
                space = space_from_spec(entry["space"])
                cpd = cpds.cpd_from_spec(entry["cpd"]) if "cpd" in entry else None
                init = cpds.cpd_from_spec(entry["init"]) if "init" in entry else None
            except ModelError as error:
                raise ModelError(f"{where}: {error}") from None
            except (KeyError, TypeError, ValueError) as error:
                raise ModelError(f"{where}: malformed space or CPD entry ({type(error).__name__}: {error}); "
                                 f"save a working DBN with DBN.save to see the expected form") from None
            net.node(entry["name"], space, cpd=cpd, init=init, observed=entry.get("observed", False),
                     input=entry.get("input", False))
        return net

    def save(self, path) -> Path:
        """Write the spec as JSON (``.json``)."""
        path = Path(path)
        path.write_text(json.dumps(self.to_spec(), indent=1))
        return path

    @classmethod
    def load(cls, path) -> DBN:
        """Read a spec written by ``save``; ``ModelError`` naming the file, node and field at fault."""
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"DBN.load: no such file {str(path)!r}")
        try:
            spec = json.loads(path.read_text())
        except json.JSONDecodeError as error:
            raise ModelError(f"DBN.load: {str(path)!r} is not a DBN spec saved with DBN.save: not valid JSON "
                             f"(line {error.lineno}, column {error.colno}: {error.msg})") from None
        try:
            return cls.from_spec(spec)
        except ModelError as error:
            raise ModelError(f"DBN.load({str(path)!r}): {error}") from None

    # -- rendering ---------------------------------------------------------------------
    def to_dot(self) -> str:
        from .render import to_dot

        return to_dot(self)

    def draw(self, path=None, ax=None):
        """Draw the two-slice graph with matplotlib; saves a PNG when ``path`` is given."""
        from .render import draw

        return draw(self, path=path, ax=ax)


def _check_entry(entry, index: int) -> None:
    """A spec's node entry has a name and a space (``{'type': 'Discrete', 'card': K}`` or ``Real`` with ``dim``)."""
    if not isinstance(entry, dict):
        raise ModelError(f"DBN spec: node entry {index} must be an object, got {type(entry).__name__}")
    if "name" not in entry:
        raise ModelError(f"DBN spec: node entry {index} has no 'name' (keys: {sorted(entry)})")
    for key in ("space",):
        if key not in entry:
            raise ModelError(f"DBN spec, node {entry['name']!r}: no {key!r}; give e.g. \"space\": "
                             f"{{\"type\": \"Discrete\", \"card\": 3}} or {{\"type\": \"Real\", \"dim\": 2}}")
    space = entry["space"]
    if not isinstance(space, dict):
        raise ModelError(f"DBN spec, node {entry['name']!r}: 'space' must be an object, got {space!r}")
    needed = {"Discrete": "card", "Real": "dim"}.get(space.get("type"))
    if needed is not None and needed not in space:
        raise ModelError(f"DBN spec, node {entry['name']!r}: a {space['type']} space needs {needed!r}, got {space!r}")
