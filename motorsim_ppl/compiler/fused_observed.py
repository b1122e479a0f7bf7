"""Observed nodes that other nodes read (``h_t | o_{t-1}``, ``y_t | y_{t-1}``) on the planned bootstrap kernels.

Such a node gets a slot in the value buffers, as a latent node does, so its children read it as any parent
(``current[name]``, or ``previous[name]`` at ``[t-1]``, gathered by resampling with the other carried rows).
Each frame the engine puts the observed value beside the slot (``current[name, "observed"]``: ``(D, B, 1)``
with NaN where missing, or ``(B, 1)`` with -1) and the node's kernel fills the slot with it; where a stream
(or a coordinate) is missing, the slot holds a draw from the node's CPD instead, as the per-node engine
draws it (``programs.SlicePrograms._observed``), so children always see a full value. The weight is the
node's density of the present coordinates, as for any observed node.

The Gaussian block (optimal proposal, Rao-Blackwellisation) conditions on an observation inside the
block and has no column for one read as a parent: those methods refuse such a node
(``fed_back_nodes``) and run on the per-node engine.

Shapes: a real slot ``(D, B, P)``, its observed value ``(D, B, 1)``; a discrete slot ``(B, P)``, its value ``(B, 1)``.
"""
from __future__ import annotations

import torch

from ..errors import ModelError


def fed_back_nodes(net, structure, method: str) -> frozenset:
    """The observed nodes some node's CPD reads; ``ModelError`` naming one when ``method`` has a Gaussian block."""
    observed = set(structure.observed)
    found = {}
    for name, node in net.nodes.items():
        for cpd in (node.init, node.cpd):
            for ref in (cpd.parents if cpd is not None else ()):
                if ref.name in observed:
                    found.setdefault(ref.name, (name, ref))
    if found and method != "bootstrap":
        parent, (child, ref) = next(iter(found.items()))
        raise ModelError(f"node {child!r} depends on observed node {str(ref)!r}: the planned Gaussian block "
                         f"({method}) conditions on observations it does not read as parents; the per-node engine "
                         f"runs it, or pass proposal='bootstrap' for the planned kernels")
    return frozenset(found)


def observed_value_kernel(name: str, sample, discrete: bool):
    """``fn(current, previous, noise)``: the slot of observed node ``name`` gets the frame's value, and a draw of
    ``sample`` (the node's CPD kernel) where the value is missing."""

    def kernel(current, previous, noise):
        out, value = current[name], current.get((name, "observed"))
        if value is None:   # no value this frame at all: the CPD's draw
            sample(current, previous, noise)
            return
        missing = value < 0 if discrete else torch.isnan(value)
        if bool(missing.any()):
            sample(current, previous, noise)
            out.copy_(torch.where(missing, out, value.to(out.dtype)))
        else:
            out.copy_(value.expand_as(out))

    return kernel
