"""Checking and slicing observations against a declaration.

Observations align with slices: ``obs[name][t]`` is frame ``t``, slice 0 first.
Discrete nodes take integer arrays ``(T,)`` or ``(B, T)`` with ``-1`` for a
missing frame; real nodes take ``(T, D)`` or ``(B, T, D)`` with ``NaN`` for a
missing coordinate. Missing data are per dimension: a frame ``[1.0, nan]``
conditions on its first coordinate and leaves the second unobserved, so the
presence mask of a real node is per component (``(B, T, D)``, one frame
``(B, D)``) and that of a discrete node per frame (``(B, T)``). Anything else
raises ``ModelError`` naming the node and the expected shape.

``masked_log_prob`` is the density of the present coordinates only: the
marginal of the observation model on the rows that were seen,

    log p(z_t[o] | parents) = log N(z_t[o]; mu[o], Sigma[o, o]),   o = present coordinates,

exact for diagonal and full covariances (a missing row is replaced by a unit
variance with zero residual, which adds exactly ``-log(2 pi) / 2``, removed again).

Input nodes (``net.node(name, space, input=True)``) are supplied in the same dict
and the same shapes, in every frame: they carry no likelihood, so a missing input
(``NaN`` in any coordinate, or ``-1``) cannot be skipped and raises ``ModelError``
naming the frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import ModelError
from ..graph.spaces import Discrete


@dataclass(frozen=True)
class ObservedNode:
    name: str
    space: object
    input: bool = False

    @property
    def discrete(self) -> bool:
        return isinstance(self.space, Discrete)

    def expected(self, online: bool) -> str:
        if self.discrete:
            return "() or (B,) integers" if online else "(T,) or (B, T) integers"
        d = self.space.dim
        return f"({d},) or (B, {d})" if online else f"(T, {d}) or (B, T, {d})"


def _as_tensor(value, node: ObservedNode, online: bool) -> torch.Tensor:
    try:
        tensor = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as error:
        raise ModelError(f"observations of node {node.name!r} are not numeric ({error}); expected shape "
                         f"{node.expected(online)}") from None
    if tensor.dtype == torch.bool or tensor.is_complex():
        raise ModelError(f"observations of node {node.name!r} have dtype {tensor.dtype}; expected "
                         f"{'integers' if node.discrete else 'floats'} of shape {node.expected(online)}")
    return tensor


def check_discrete(tensor: torch.Tensor, node: ObservedNode) -> tuple[torch.Tensor, torch.Tensor]:
    """Values and presence mask of a discrete observation (any shape)."""
    if tensor.is_floating_point():
        bad = torch.isfinite(tensor) & (tensor != torch.round(tensor))
        if bool(bad.any()) or not bool(torch.isfinite(tensor).all()):
            raise ModelError(f"observations of discrete node {node.name!r} must be integers in "
                             f"0..{node.space.card - 1} (or -1 for missing); got non-integer values")
    tensor = tensor.long()
    bad = (tensor < -1) | (tensor >= node.space.card)
    if bool(bad.any()):
        where = tuple(int(i) for i in bad.nonzero()[0])
        if node.input and int(tensor[where]) != -1:
            # (B, T) in a sequence, (B,) in an online frame: say which frame and stream, as a missing input does
            at = f"frame {where[1]} (stream {where[0]})" if len(where) > 1 else f"stream {where[0]} of this frame"
            raise ModelError(f"input node {node.name!r} is {int(tensor[where])} at {at}, outside its values "
                             f"0..{node.space.card - 1}; give each frame one of the {node.space.card} values")
        raise ModelError(f"observation of discrete node {node.name!r} at index {where} is {int(tensor[where])}, "
                         f"outside 0..{node.space.card - 1} (use -1 for a missing frame)")
    present = tensor >= 0
    return tensor.clamp_min(0), present


def check_real(tensor: torch.Tensor, node: ObservedNode, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    tensor = tensor.to(dtype)
    if tensor.device.type == "cpu" and tensor.dtype in (torch.float32, torch.float64) and not tensor.requires_grad:
        # On the CPU by NumPy: the same values and mask, in a fifth of the torch calls' time on a clip
        array = tensor.numpy()
        if not np.isinf(array).any():
            missing = np.isnan(array)
            return torch.from_numpy(np.where(missing, array.dtype.type(0), array)), torch.from_numpy(~missing)
    if bool(torch.isinf(tensor).any()):
        where = tuple(int(i) for i in torch.isinf(tensor).nonzero()[0])
        raise ModelError(f"observation of node {node.name!r} at index {where} is infinite; "
                         f"use NaN for a missing frame")
    present = ~torch.isnan(tensor)
    return torch.nan_to_num(tensor, nan=0.0), present


def frame_present(present: torch.Tensor, discrete: bool) -> torch.Tensor:
    """``(B,)`` bool: did the frame carry any evidence for the node (any coordinate present)?"""
    return present if discrete else present.any(-1)


def seen_log_prob(cpd, value: torch.Tensor, parents: list, seen: torch.Tensor, shape) -> torch.Tensor:
    """``log p(value | parents)`` float64 ``shape`` for the streams that ``seen`` ``(B,)`` marks, exactly 0 for the
    others, and the CPD never evaluated at their (zero-filled) values: a missing value is skipped, never weighed.

    ``torch.where(seen, cpd.log_prob(value, parents), 0)`` is right in value but not in gradient: where the
    zero-fill has probability 0 (a table entry of 0) its log is ``-inf``, and the gradient through the unselected
    branch is ``0 * inf = NaN``. Tensors whose first axis is the ``B`` streams (``value``, per-stream parents) are
    taken at the seen rows; the others (broadcast) as they are.
    """
    if bool(seen.all()):
        return cpd.log_prob(value, parents).double().expand(shape)
    streams = seen.shape[0]
    zeros = torch.zeros(shape, dtype=torch.float64, device=value.device)
    if not bool(seen.any()):
        return zeros
    rows = seen.nonzero()[:, 0]

    def rows_of(tensor):
        return tensor.index_select(0, rows) if tensor.dim() and tensor.shape[0] == streams else tensor

    log_p = cpd.log_prob(rows_of(value), [rows_of(parent) for parent in parents]).double()
    return zeros.index_put((rows,), log_p.expand(rows.shape[0], *zeros.shape[1:]))


def masked_log_prob(distribution, value: torch.Tensor, present: torch.Tensor, node: str = "?") -> torch.Tensor:
    """Log-density of the present coordinates of ``value`` under ``distribution`` (the marginal on them).

    Shapes: ``value`` ``S + (D,)``, ``present`` broadcastable to it (bool); returns ``S``.
    ``distribution``: ``Independent(Normal)`` / ``Normal`` (per-coordinate terms summed over
    the present ones) or ``MultivariateNormal`` (the missing rows and columns swapped for
    the identity, residual zero: its Cholesky factor is the marginal's, padded). A coordinate
    that is missing adds exactly zero, as a wholly missing frame does.
    """
    present = present.to(torch.bool).expand(value.shape)
    base = distribution
    while isinstance(base, torch.distributions.Independent):
        base = base.base_dist
    if isinstance(base, torch.distributions.Normal):
        terms = base.log_prob(value)
        return torch.where(present, terms, torch.zeros((), dtype=terms.dtype, device=terms.device)).sum(-1)
    if isinstance(base, torch.distributions.MultivariateNormal):
        cov, mean = base.covariance_matrix.double(), base.mean.double()
        pair = present.unsqueeze(-1) & present.unsqueeze(-2)
        eye = torch.eye(value.shape[-1], dtype=torch.float64, device=value.device)
        marginal = torch.distributions.MultivariateNormal(torch.where(present, mean, 0.0), torch.where(pair, cov, eye))
        missing = (~present).double().sum(-1)
        return marginal.log_prob(torch.where(present, value.double(), 0.0)) + 0.5 * missing * math.log(2 * math.pi)
    raise ModelError(f"node {node!r}: a frame has some coordinates missing (NaN) and others present, but its CPD's "
                     f"distribution {type(distribution).__name__} cannot be marginalised per coordinate (Normal, "
                     f"Independent(Normal) and MultivariateNormal can); mark the whole frame NaN instead")


class ObservationChecker:
    """Validates observation dicts for a fixed set of observed nodes (and input nodes, ``inputs``)."""

    def __init__(self, observed: dict, dtype=torch.float32, inputs: dict | None = None):
        self.nodes = {name: ObservedNode(name, space) for name, space in observed.items()}
        self.nodes.update({name: ObservedNode(name, space, True) for name, space in (inputs or {}).items()})
        self.dtype = dtype

    def _keys(self, observations: dict) -> None:
        if not isinstance(observations, dict):
            raise ModelError(f"observations must be a dict {{node name: values}}, got {type(observations).__name__}")
        unknown = sorted(set(observations) - set(self.nodes))
        if unknown:
            raise ModelError(f"observations given for {unknown}, which {'is' if len(unknown) == 1 else 'are'} not "
                             f"an observed node (nor an input node); observed and input nodes: {sorted(self.nodes)}")
        missing = sorted(set(self.nodes) - set(observations))
        inputs = [n for n in missing if self.nodes[n].input]
        if inputs:
            raise ModelError(f"no values for input node(s) {inputs}; an input is supplied with the observations "
                             f"in every frame (same shapes as an observation)")
        if missing:
            raise ModelError(f"no observations for observed node(s) {missing}; pass an array for each "
                             f"(NaN / -1 marks a missing frame)")

    def sequence(self, observations: dict):
        """Check a whole sequence; returns ``(values, present, streams, squeeze, T)``.

        ``values[name]`` is ``(B, T, *E)``; ``present[name]`` is bool ``(B, T, D)`` for a real
        node (per coordinate) and ``(B, T)`` for a discrete one.
        """
        self._keys(observations)
        if not self.nodes:
            raise ModelError("this DBN has no observed node and no input node, so an observation dict cannot say "
                             "how many frames to run; declare a node observed=True (or an input=True node to "
                             "filter the prior given inputs), or use msp.simulate(net, frames=T) for the prior")
        values, present, shapes = {}, {}, {}
        for name, node in self.nodes.items():
            tensor = _as_tensor(observations[name], node, online=False)
            event = 0 if node.discrete else 1
            if tensor.dim() not in (1 + event, 2 + event) or (event and tensor.shape[-1] != node.space.dim):
                raise ModelError(f"observations of node {name!r} have shape {tuple(tensor.shape)}; expected "
                                 f"{node.expected(online=False)}")
            batched = tensor.dim() == 2 + event
            tensor = tensor if batched else tensor.unsqueeze(0)
            if node.discrete:
                values[name], present[name] = check_discrete(tensor, node)
            else:
                values[name], present[name] = check_real(tensor, node, self.dtype)
            shapes[name] = (tuple(tensor.shape[:2]), batched)
            if node.input:
                _check_input_present(present[name], name)
        distinct = {shape for shape, _ in shapes.values()}
        if len(distinct) != 1:
            raise ModelError(f"observed nodes disagree on (streams, frames): "
                             f"{ {n: s for n, (s, _) in shapes.items()} }; give every node the same B and T")
        (streams, frames), = distinct
        if frames == 0:
            raise ModelError("observations have zero frames; give at least one frame")
        squeeze = not any(b for _, b in shapes.values())
        return values, present, streams, squeeze, frames

    def frame(self, frame: dict, streams: int | None):
        """Check one online frame; returns ``({name: (values (B, *E), present)}, B, squeeze)``.

        ``present`` is ``(B, D)`` for a real node, ``(B,)`` for a discrete one.
        """
        self._keys(frame)
        out, batch, squeeze = {}, set(), True
        for name, node in self.nodes.items():
            tensor = _as_tensor(frame[name], node, online=True)
            event = 0 if node.discrete else 1
            if tensor.dim() not in (event, event + 1) or (event and tensor.shape[-1] != node.space.dim):
                raise ModelError(f"observation frame of node {name!r} has shape {tuple(tensor.shape)}; expected "
                                 f"{node.expected(online=True)}")
            if tensor.dim() == event + 1:
                squeeze = False
            else:
                tensor = tensor.unsqueeze(0)
            checked = check_discrete(tensor, node) if node.discrete else check_real(tensor, node, self.dtype)
            if node.input and not bool(checked[1].all()):
                raise ModelError(f"input node {name!r} is missing (NaN / -1) in this frame; an input has no "
                                 f"distribution to fall back on, so give its value in every frame")
            out[name] = checked
            batch.add(tensor.shape[0])
        if len(batch) != 1 or (streams and batch != {streams} and batch != {1}):
            raise ModelError(f"observation frame has stream counts {sorted(batch)}, but the filter runs "
                             f"{streams} streams; give every node (B, ...) with the same B")
        return out, batch.pop(), squeeze


def _check_input_present(present: torch.Tensor, name: str) -> None:
    """An input has no distribution to predict it from: a missing frame is an error naming it."""
    if not bool(present.all()):
        stream, frame = (int(i) for i in (~present).nonzero()[0][:2])
        raise ModelError(f"input node {name!r} is missing (NaN / -1) at frame {frame} (stream {stream}); an input "
                         f"has no distribution to fall back on, so give its value in every frame")
