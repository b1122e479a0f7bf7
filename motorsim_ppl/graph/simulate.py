"""Ancestral sampling of a declared DBN: the model's own generative process.

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl.models import reaching
>>> sample = msp.simulate(reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3]])), frames=5, seed=0, clamp={"i": 1})
>>> tuple(sample["z"].shape), int(sample["i"][0])
((5, 2), 1)
"""
from __future__ import annotations

import torch

from ..errors import ModelError
from .dbn import DBN


def simulate(net: DBN, frames: int, streams: int | None = None, seed: int = 0, clamp: dict | None = None,
             dtype=torch.float32, inputs: dict | None = None) -> dict:
    """Sample every node for ``frames`` slices.

    ``clamp`` fixes nodes to given values in every slice (e.g. ``{"i": 2}`` for a
    goal). ``inputs`` gives every input node's values per frame, ``(T, *E)`` (or
    ``(B, T, *E)``): inputs are taken as given, never sampled. Returns
    ``{name: (T, *E)}`` (or ``(B, T, *E)`` with ``streams``); a node absent from
    slice 0 reads NaN (real) or -1 (discrete) there.
    """
    if not isinstance(net, DBN):
        raise ModelError(f"simulate() needs an msp.DBN, got {type(net).__name__}")
    structure = net.validate()
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 1:
        raise ModelError(f"simulate: frames must be a positive integer (slice 0 included), got {frames!r}")
    if streams is not None and (not isinstance(streams, int) or isinstance(streams, bool) or streams < 1):
        raise ModelError(f"simulate: streams must be a positive integer or None, got {streams!r}")
    clamp = dict(clamp or {})
    unknown = sorted(set(clamp) - set(net.nodes))
    if unknown:
        raise ModelError(f"simulate: clamp names unknown node(s) {unknown}; nodes: {sorted(net.nodes)}")
    for name, value in clamp.items():
        _check_clamp(net, name, value)
    clamp.update(_input_frames(net, structure, inputs or {}, frames, streams))
    generator = torch.Generator().manual_seed(seed)
    batch = streams or 1
    shape = (batch, 1)
    history: dict[str, list] = {n: [] for n in net.nodes}
    previous: dict = {}
    for t in range(frames):
        order = structure.slice0 if t == 0 else structure.step_order
        values: dict = {}
        for name in order:
            node = net.nodes[name]
            cpd = (node.slice0_cpd() if t == 0 else node.step_cpd()).cast(dtype)
            if name in clamp:
                fill = torch.as_tensor(clamp[name])
                if name in structure.inputs:
                    fill = fill[:, t] if fill.dim() > 1 + len(node.space.event_shape) else fill[t]
                value = fill.expand(*shape, *fill.shape[len(fill.shape) - len(node.space.event_shape):])
                values[name] = value.long() if not node.space.event_shape else value.to(dtype)
                continue
            parents = [values[r.name] if r.lag == 0 else previous[r.name] for r in cpd.parents]
            value = cpd.sample(parents, generator, shape)
            values[name] = value.to(dtype) if value.is_floating_point() else value
        for name, node in net.nodes.items():
            if name in values:
                history[name].append(values[name][:, 0])
            else:
                missing = -1 if not node.space.event_shape else float("nan")
                filler = torch.full((batch, *node.space.event_shape), missing)
                history[name].append(filler.to(torch.long if not node.space.event_shape else dtype))
        previous = values
    out = {n: torch.stack(v, 1) for n, v in history.items()}
    return out if streams else {n: v[0] for n, v in out.items()}


def _check_clamp(net: DBN, name: str, value) -> None:
    """A clamp value must be a value of the node's space: an integer in ``0..card-1`` or a ``(D,)`` vector."""
    space = net.nodes[name].space
    tensor = torch.as_tensor(value)
    if not space.event_shape:
        card = space.card
        if tensor.is_floating_point() and not bool((tensor == tensor.round()).all()):
            raise ModelError(f"simulate: clamp[{name!r}] = {value!r} is not an integer; node {name!r} is "
                             f"Discrete({card}), so clamp it to one of 0..{card - 1}")
        if tensor.numel() == 0 or bool(((tensor < 0) | (tensor >= card)).any()):
            raise ModelError(f"simulate: clamp[{name!r}] = {value!r} is outside node {name!r}'s values "
                             f"0..{card - 1} (Discrete({card}))")
        return
    dim = space.event_shape[-1]
    if tensor.dim() == 0 or tensor.shape[-1] != dim:
        raise ModelError(f"simulate: clamp[{name!r}] has shape {tuple(tensor.shape)}; node {name!r} is Real({dim}), "
                         f"so give a vector of length {dim}")
    if not bool(torch.isfinite(tensor.double()).all()):
        raise ModelError(f"simulate: clamp[{name!r}] = {value!r} has non-finite entries")


def _input_frames(net: DBN, structure, inputs: dict, frames: int, streams) -> dict:
    """Check ``inputs``: every input node, ``frames`` frames, no other node."""
    extra = sorted(set(inputs) - set(structure.inputs))
    if extra:
        raise ModelError(f"simulate: inputs= names {extra}, which {'is' if len(extra) == 1 else 'are'} not an input "
                         f"node; input nodes: {list(structure.inputs)}")
    missing = [n for n in structure.inputs if n not in inputs]
    if missing:
        raise ModelError(f"simulate: input node(s) {missing} need values: pass inputs={{name: (T, ...) values}}")
    out = {}
    for name, value in inputs.items():
        tensor = torch.as_tensor(value)
        event = net.nodes[name].space.event_shape
        batched = tensor.dim() == 2 + len(event)
        if tensor.dim() not in (1 + len(event), 2 + len(event)) or tensor.shape[int(batched)] < frames or (
                event and tuple(tensor.shape[-len(event):]) != tuple(event)):
            raise ModelError(f"simulate: inputs of node {name!r} have shape {tuple(tensor.shape)}; expected "
                             f"({frames}, {', '.join(map(str, event))}) or (B, {frames}, ...) for {frames} frames")
        if batched:
            if tensor.shape[0] != (streams or 1):
                raise ModelError(f"simulate: inputs of node {name!r} have {tensor.shape[0]} streams, but "
                                 f"streams={streams}; pass streams=B with (B, T, ...) inputs")
            tensor = tensor.unsqueeze(2)
        out[name] = tensor
    return out
