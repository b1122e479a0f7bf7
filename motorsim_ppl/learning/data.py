"""Demonstrations for ``msp.fit``: checking, padding and label clamping.

Demonstrations come as ``{"z": (B, T, D)}`` (NaN-padded where they are shorter
than ``T``; ``-1`` for a discrete node) or as a list of per-demonstration dicts
``[{"z": (T_k, D)}, ...]`` of unequal lengths, padded here. Labels
``{"i": (B,)}`` clamp a static discrete latent per demonstration: the
demonstrations are grouped by label and each group is filtered with the node's
prior replaced by a point mass, so the objective is ``sum_b log p(z_b | i_b)``.

Shapes: ``B`` demonstrations, ``T`` frames (the longest), ``D`` a real node's dim.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass

import torch

from ..errors import ModelError
from ..graph.cpd import Persist, Table
from ..graph.dbn import DBN
from ..graph.spaces import Discrete


@dataclass
class Demonstrations:
    """Checked, padded demonstrations: ``observations[name]`` ``(B, T, *E)``, ``labels[name]`` ``(B,)``."""

    observations: dict
    labels: dict
    frames: torch.Tensor          # (B,) number of frames with at least one observed value

    @property
    def count(self) -> int:
        return int(self.frames.shape[0])

    def subset(self, index: torch.Tensor) -> dict:
        return {name: value[index] for name, value in self.observations.items()}


def _supplied_nodes(net: DBN) -> dict:
    """The nodes whose values come with the data: observed nodes, and exogenous inputs where declared."""
    return {n: node for n, node in net.nodes.items() if node.observed or getattr(node, "input", False)}


def _check_name(net: DBN, name: str) -> None:
    supplied = _supplied_nodes(net)
    if name not in supplied:
        close = difflib.get_close_matches(name, list(supplied), n=1)
        hint = f"did you mean {close[0]!r}?" if close else f"the observed nodes are {sorted(supplied)}"
        raise ModelError(f"msp.fit: demonstrations give node {name!r}, which is not an observed node of DBN "
                         f"{net.name!r}; {hint}")


def _one_demonstration(net: DBN, name: str, value, index: int) -> torch.Tensor:
    space = net.nodes[name].space
    discrete = isinstance(space, Discrete)
    tensor = torch.as_tensor(value)
    tensor = tensor.long() if discrete else tensor.to(torch.float64)
    if not discrete and tensor.dim() == 1 and space.dim == 1:
        tensor = tensor.unsqueeze(-1)
    expected = "(T_k,) integers" if discrete else f"(T_k, {space.dim})"
    if tensor.dim() != (1 if discrete else 2) or (not discrete and tensor.shape[-1] != space.dim):
        raise ModelError(f"msp.fit: demonstration {index} gives {name!r} with shape {tuple(tensor.shape)}, "
                         f"expected {expected}; give every demonstration of {name!r} the node's dimension "
                         f"({'one value per frame' if discrete else space.dim})")
    return tensor


def _pad(tensors: list, discrete: bool) -> torch.Tensor:
    length = max(t.shape[0] for t in tensors)
    fill = -1 if discrete else float("nan")
    out = torch.full((len(tensors), length, *tensors[0].shape[1:]), fill, dtype=tensors[0].dtype)
    for b, tensor in enumerate(tensors):
        out[b, : tensor.shape[0]] = tensor
    return out


def _stack_list(net: DBN, data: list) -> dict:
    if not data:
        raise ModelError("msp.fit: no demonstrations; give a non-empty list of {'z': (T_k, D)} dicts")
    names = set()
    for index, demo in enumerate(data):
        if not isinstance(demo, dict):
            raise ModelError(f"msp.fit: demonstration {index} is {type(demo).__name__}; give each demonstration "
                             f"as a dict {{node: (T_k, D) array}}")
        names |= set(demo)
    for name in names:
        _check_name(net, name)
    stacked = {}
    for name in sorted(names):
        missing = [i for i, demo in enumerate(data) if name not in demo]
        if missing:
            raise ModelError(f"msp.fit: demonstration {missing[0]} has no {name!r}; give every demonstration the "
                             f"same nodes (NaN frames for missing values)")
        discrete = isinstance(net.nodes[name].space, Discrete)
        stacked[name] = _pad([_one_demonstration(net, name, d[name], i) for i, d in enumerate(data)], discrete)
    return stacked


def _stack_dict(net: DBN, data: dict) -> dict:
    stacked = {}
    for name, value in data.items():
        _check_name(net, name)
        space = net.nodes[name].space
        discrete = isinstance(space, Discrete)
        tensor = torch.as_tensor(value)
        tensor = tensor.long() if discrete else tensor.to(torch.float64)
        batched = tensor.dim() == (2 if discrete else 3)
        if not batched and tensor.dim() == (1 if discrete else 2):
            tensor = tensor.unsqueeze(0)
        expected = "(B, T) integers" if discrete else f"(B, T, {space.dim})"
        if tensor.dim() != (2 if discrete else 3) or (not discrete and tensor.shape[-1] != space.dim):
            raise ModelError(f"msp.fit: {name!r} has shape {tuple(torch.as_tensor(value).shape)}, expected "
                             f"{expected} (NaN-padded), or a list of per-demonstration dicts")
        stacked[name] = tensor
    counts = {tuple(v.shape[:2]) for v in stacked.values()}
    if len(counts) > 1:
        raise ModelError(f"msp.fit: the observed nodes disagree on (demonstrations, frames): "
                         f"{ {n: tuple(v.shape[:2]) for n, v in stacked.items()} }; pad them to one shape")
    return stacked


def _present(net: DBN, name: str, value: torch.Tensor) -> torch.Tensor:
    if isinstance(net.nodes[name].space, Discrete):
        return value >= 0
    return ~torch.isnan(value).all(-1)


def check_labels(net: DBN, labels: dict | None, count: int) -> dict:
    """Labels ``{name: (B,) ints}`` for static discrete latents, checked against ``count`` demonstrations."""
    checked = {}
    for name, value in (labels or {}).items():
        if name not in net.nodes:
            close = difflib.get_close_matches(name, list(net.nodes), n=1)
            raise ModelError(f"msp.fit: labels name node {name!r}, which is not declared"
                             f"{f'; did you mean {close[0]!r}?' if close else ''}")
        node = net.nodes[name]
        if node.observed or not isinstance(node.space, Discrete) or not node.static or node.init is None:
            raise ModelError(f"msp.fit: labels can clamp a latent discrete node that keeps its slice-0 value "
                             f"(an init= CPD and Persist or no cpd); {name!r} is not one; drop it from labels")
        tensor = torch.as_tensor(value)
        if tensor.is_floating_point() and bool((tensor != torch.round(tensor)).any()):
            raise ModelError(f"msp.fit: labels[{name!r}] must be integers 0..{node.space.card - 1}")
        tensor = tensor.long().reshape(-1) if tensor.dim() <= 1 else tensor
        if tensor.dim() != 1 or tensor.shape[0] != count:
            raise ModelError(f"msp.fit: labels[{name!r}] has shape {tuple(torch.as_tensor(value).shape)}, but there "
                             f"are {count} demonstrations; give one label per demonstration, shape ({count},)")
        bad = (tensor < 0) | (tensor >= node.space.card)
        if bool(bad.any()):
            where = int(bad.nonzero()[0])
            raise ModelError(f"msp.fit: labels[{name!r}][{where}] is {int(tensor[where])}, outside "
                             f"0..{node.space.card - 1} (the values of node {name!r}); relabel as 0..K-1")
        checked[name] = tensor
    return checked


def demonstrations(net: DBN, data, labels: dict | None = None) -> Demonstrations:
    """Check and pad ``data`` (a dict or a list of dicts) and ``labels``; see the module docstring."""
    if isinstance(data, (list, tuple)):
        observations = _stack_list(net, list(data))
    elif isinstance(data, dict):
        observations = _stack_dict(net, data)
    else:
        raise ModelError(f"msp.fit: data must be {{node: (B, T, D)}} or a list of {{node: (T_k, D)}} dicts, "
                         f"got {type(data).__name__}")
    if not any(net.nodes[n].observed for n in observations):
        raise ModelError(f"msp.fit: the demonstrations give no observed node; give e.g. "
                         f"{ {n: '(B, T, D)' for n in net.validate().observed} }")
    present = torch.stack([_present(net, n, v) for n, v in observations.items() if net.nodes[n].observed])
    frames = present.any(0).sum(-1)
    empty = (frames == 0).nonzero()
    if empty.numel():
        raise ModelError(f"msp.fit: demonstration {int(empty[0])} has no observed frame (all NaN or -1); drop it "
                         f"from the data")
    return Demonstrations(observations, check_labels(net, labels, int(frames.shape[0])), frames)


def redeclare(net: DBN, replace=None, clamped: dict | None = None) -> DBN:
    """A fresh copy of ``net``: each ``Param`` ``p`` becomes ``replace(p)`` and each node of ``clamped`` is fixed.

    A clamped node keeps the value ``clamped[name]`` from slice 0 on: its init
    table becomes a point mass (for every configuration of its parents) and it
    persists. Fresh CPD objects are built from their constructor arguments, so
    the original network is never rebound.
    """
    replace = replace or (lambda param: param)
    clamped = clamped or {}
    copy = DBN(net.name)
    for name, node in net.nodes.items():
        if getattr(node, "input", False):     # an input has no distribution to copy (its Input marker CPDs)
            copy.node(name, node.space, input=True)
            continue
        init = node.init.rebuild(replace) if node.init is not None else None
        cpd = node.cpd.rebuild(replace) if node.cpd is not None else None
        if name in clamped:
            parent_cards = [net.nodes[p.name].space.card for p in node.init.parents]
            point = torch.zeros(node.space.card, dtype=torch.float64)
            point[int(clamped[name])] = 1.0
            init = Table(point.expand(*parent_cards, node.space.card).clone(),
                         given=[str(p) for p in node.init.parents])
            cpd = Persist() if cpd is not None else None
        copy.node(name, node.space, cpd=cpd, init=init, observed=node.observed)
    return copy


__all__ = ["Demonstrations", "check_labels", "redeclare", "demonstrations"]
