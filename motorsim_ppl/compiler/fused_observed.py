"""Observed nodes that other nodes read (``h_t | o_{t-1}``, ``y_t | y_{t-1}``) on the planned bootstrap kernels.

Such a node gets a slot in the value buffers, as a latent node does, so its children read it as any parent
(``current[name]``, or ``previous[name]`` at ``[t-1]``, gathered by resampling with the other carried rows).
Each frame the engine puts the observed value beside the slot (``current[name, "observed"]``: ``(D, B, 1)``
with NaN where missing, or ``(B, 1)`` with -1) and the node's kernel fills the slot with it; where a stream
(or a coordinate) is missing, the slot holds a draw from the node's CPD instead, as the per-node engine
draws it (``programs.SlicePrograms._observed``), so children always see a full value. The weight is the
node's density of the present coordinates, as for any observed node.

With the optimal proposal or Rao-Blackwellisation the Gaussian block holds the real observed nodes. One read at
``[t]`` by another block node is conditioned on in the block (its weight in the intra-slice system), exact
whether present or missing. One read at ``[t-1]`` is "pinned" (``block_plan._positions``,
``fused_block.GaussianBlock.pin``): the block writes its slot as a latent row, the observed value exactly where
it is present (zero posterior covariance), and where it is missing the block's posterior of it given the
present coordinates: the optimal proposal draws it jointly with the latents, which is the optimal proposal on
the state augmented by the missing value, exact as the per-node engine's draw from the node's CPD is.
(Rao-Blackwellisation would carry the missing value in the Kalman state; the per-node planning refuses a
real observed node read at ``[t-1]`` for it, ``planning.rao_blackwell_reason``, so the compile does too.) A
discrete observed node gets its value, or a draw from its CPD where missing, as on the bootstrap kernels:
its parents are discrete or sampled, so that draw is exact for every method.

Shapes: a real slot ``(D, B, P)``, its observed value ``(D, B, 1)``; a discrete slot ``(B, P)``, its value ``(B, 1)``.
"""
from __future__ import annotations

import torch

from ..graph.spaces import Real


def fed_back_nodes(net, structure, method: str) -> frozenset:
    """The observed nodes some node's CPD reads (any method: see the module's note on the Gaussian block)."""
    observed = set(structure.observed)
    found = {}
    for name, node in net.nodes.items():
        for cpd in (node.init, node.cpd):
            for ref in (cpd.parents if cpd is not None else ()):
                if ref.name in observed:
                    found.setdefault(ref.name, (name, ref))
    return frozenset(found)


def pinned_nodes(net, structure, fed_back) -> frozenset:
    """The real observed nodes read at ``[t-1]``, whose slots the Gaussian block writes (``GaussianBlock.pin``)."""
    lagged = {ref.name for n in structure.step_order for ref in net.nodes[n].step_cpd().parents if ref.lag}
    return frozenset(n for n in fed_back if n in lagged and isinstance(net.nodes[n].space, Real))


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
