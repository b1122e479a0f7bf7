"""Plan the compiled kernels (``kernels="numba"``) from a declared DBN: every node as one row of integer codes.

The planned engine's ``FusedProgram`` (``fused_plan.build_program``) fixes the buffers: slots, noise and
uniform rows, carried rows, the observation checks. This adds what the numba kernels read in place of
its closures (``inference/jit/plan.py``'s layout): a discrete CPD as the same flat row-offset CDF and
flat log-table, a real CPD as its ``linear_form`` at each configuration ``k`` of its discrete parents,
``mean = bias[k] + sum_p W_p[k] parent_p``, ``value = mean + scale[k] * noise`` (Gaussian, LinearGaussian,
Attractor, Kinematic alike). What the kernels do not cover is a ``ModelError`` naming the node and
the fix (``kernels="torch"``): other families (``Fn``), full-covariance noise, an observed node without noise.

Shapes: tables ``(C, K)`` (discrete) and ``(C, D)``, ``(C, D, D_p)`` (real), flattened into one float64 pool.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import ModelError
from ..graph import cpd as cpds
from ..graph.dbn import DBN
from ..graph.spaces import Discrete, Real
from ..inference.jit import plan as codes
from ..inference.jit.plan import JitProgram, JitSlice

DISCRETE_FAMILIES = (cpds.Table, cpds.Sticky)
REAL_FAMILIES = (cpds.Gaussian, cpds.LinearGaussian, cpds.Attractor, cpds.Kinematic)
HALF_LOG_TWO_PI = 0.5 * math.log(2 * math.pi)
TORCH = "compile with kernels='torch' (the default), which covers it"


class SliceWriter:
    """Collects one slice's op rows, parent rows and float pool."""

    def __init__(self):
        self.ops, self.refs, self.parents, self.floats, self.allocated = [], [], [], [], []

    def pool(self, values) -> int:
        """Append ``values`` (any shape) to the float pool; their offset."""
        offset = len(self.floats)
        self.floats.extend(np.asarray(values, dtype=np.float64).reshape(-1).tolist())
        return offset

    def op(self, **fields) -> None:
        row = [0] * codes.OP_WIDTH
        for name, value in fields.items():
            row[getattr(codes, name.upper())] = int(value)
        self.ops.append(row)

    def done(self, particles: int) -> JitSlice:
        return JitSlice(ops=np.asarray(self.ops, dtype=np.int64).reshape(-1, codes.OP_WIDTH),
                        refs=np.asarray(self.refs, dtype=np.int64).reshape(-1, 3),
                        parents=np.asarray(self.parents, dtype=np.int64).reshape(-1, 5),
                        floats=np.asarray(self.floats or [0.0], dtype=np.float64),
                        allocated=np.asarray(self.allocated, dtype=np.int64).reshape(-1, particles))


def discrete_refs(writer: SliceWriter, refs, spaces, program) -> tuple[int, int]:
    """Rows of ``writer.refs`` for the non-constant discrete ``refs``; ``(first row, count)``. The joint index
    is row-major over them, as ``fused_plan``'s tables are laid out."""
    kept = [ref for ref in refs if ref.name not in program.constants]
    start = len(writer.refs)
    for i, ref in enumerate(kept):
        stride = math.prod(spaces[r.name].card for r in kept[i + 1:])
        writer.refs.append([int(bool(ref.lag)), program.discrete_slots[ref.name], stride])
    return start, len(kept)


def discrete_tables(cpd, spaces, program) -> tuple[np.ndarray, np.ndarray]:
    """``(flat CDF, flat log-table)`` of a Table/Sticky CPD over its non-constant parents (``(C K,)`` each).

    Row ``r`` of the CDF is offset by ``2 r``, and from the last value with mass on every entry is
    ``2 r + 1.5`` (as ``fused_plan.discrete_kernels`` lays it out; ``common.discrete_value`` searches it).
    """
    card = cpd.space.card
    cards = [spaces[ref.name].card for ref in cpd.parents]
    probs = cpd.full_table(cards).double().expand(*cards, card)
    index = tuple(0 if ref.name in program.constants else slice(None) for ref in cpd.parents)
    probs = (probs[index] if index else probs).reshape(-1, card)
    cdf = probs.cumsum(-1) / probs.sum(-1, keepdim=True)
    last = (probs > 0).long().mul(torch.arange(card)).amax(-1, keepdim=True)
    cdf = torch.where(torch.arange(card) >= last, 1.5, cdf)
    flat = cdf + 2.0 * torch.arange(probs.shape[0], dtype=torch.float64).unsqueeze(-1)
    return flat.reshape(-1).numpy(), torch.log(probs).reshape(-1).numpy()


def linear_tables(name, cpd, spaces, program, observed: bool):
    """A real CPD's ``linear_form`` at every configuration of its discrete parents:
    ``(discrete refs, bias (C, D), scale (C, D), [(real parent ref, weight (C, D, D_p))])``."""
    if not isinstance(cpd, REAL_FAMILIES):
        raise ModelError(f"node {name!r}: kernels='numba' has no kernel for the {cpd.family} family (it covers "
                         f"Table, Persist, Sticky, Gaussian, LinearGaussian, Attractor, Kinematic); {TORCH}")
    if cpd.noise_factor is not None:
        raise ModelError(f"node {name!r}: kernels='numba' covers independent noise (scale=) only, not a full "
                         f"covariance (cov= / scale_tril=); {TORCH}")
    cpd = cpd.cast(torch.float64, "cpu")
    refs = []
    for ref in cpd.parents:
        if isinstance(spaces[ref.name], Discrete) and ref.name not in program.constants and ref not in refs:
            refs.append(ref)
    cards = [spaces[r.name].card for r in refs]
    count = math.prod(cards)
    grid, stride, values = torch.arange(count), count, {}
    for ref, card in zip(refs, cards):
        stride //= card
        values[ref] = (grid // stride) % card
    parents = [values.get(ref, torch.zeros(count, dtype=torch.long)) if isinstance(spaces[ref.name], Discrete)
               else torch.zeros(count, spaces[ref.name].dim, dtype=torch.float64) for ref in cpd.parents]
    form = cpd.linear_form(parents)
    dim = spaces[name].dim
    scale = form.scale.expand(count, dim)
    if observed and not bool((scale > 0).all()):
        raise ModelError(f"node {name!r}: an observed node needs positive noise for its density, got scale "
                         f"{scale.min().item()}; {TORCH}")
    weights = [(cpd.parents[i], w.expand(count, dim, spaces[cpd.parents[i].name].dim))
               for i, w in sorted(form.weights.items())]
    return refs, form.bias.expand(count, dim), scale, weights


def shared_or_indexed(table: torch.Tensor) -> tuple[np.ndarray, bool]:
    """``(table, indexed)``: the first row alone when every configuration's row is the same."""
    if bool((table == table[:1]).all()):
        return table[:1].numpy(), False
    return table.numpy(), True


def real_op(writer, kind, name, cpd, spaces, program, source: int, constant: float = 0.0) -> None:
    """A ``SAMPLE_REAL`` / ``OBSERVE_REAL`` row: the linear form's tables into the pool."""
    refs, bias, scale, weights = linear_tables(name, cpd, spaces, program, kind == codes.OBSERVE_REAL)
    ref_start, ref_count = discrete_refs(writer, refs, spaces, program)
    bias_table, bias_indexed = shared_or_indexed(bias)
    scale_table, scale_indexed = shared_or_indexed(scale)
    with np.errstate(divide="ignore"):   # a deterministic latent's scale 0: its log and inverse are never read
        scale_offset = writer.pool(np.concatenate([scale_table.ravel(), np.log(scale_table).ravel(),
                                                   (1.0 / scale_table).ravel()]))
    parent_start = len(writer.parents)
    for ref, weight in weights:
        table, indexed = shared_or_indexed(weight)
        writer.parents.append([int(bool(ref.lag)), program.real_slots[ref.name][0], table.shape[-1],
                               writer.pool(table), int(indexed)])
    # The density's particle-free constant ``constant`` (the planned engine's, added to the evidence by the run):
    # per observed coordinate the kernel adds -0.5 z^2 - log s_d - log(2 pi) / 2 - constant / D.
    dim = spaces[name].dim
    log_table = writer.pool([-HALF_LOG_TWO_PI - constant / dim])
    target = program.real_slots[name][0] if kind == codes.SAMPLE_REAL else 0
    writer.op(kind=kind, target=target, size=dim, source=source, refs=ref_start, ref_count=ref_count,
              table=writer.pool(bias_table), log_table=log_table, parents=parent_start,
              parent_count=len(weights), scale=scale_offset, scale_indexed=scale_indexed,
              bias_indexed=bias_indexed, configs=bias.shape[0])


def discrete_op(writer, kind, name, cpd, spaces, program, source: int) -> None:
    """A ``SAMPLE_DISCRETE`` / ``OBSERVE_DISCRETE`` row: the flat CDF and log-table into the pool."""
    if not isinstance(cpd, DISCRETE_FAMILIES):
        raise ModelError(f"node {name!r}: kernels='numba' has no kernel for the {cpd.family} family (it covers "
                         f"Table, Persist, Sticky, Gaussian, LinearGaussian, Attractor, Kinematic); {TORCH}")
    flat, log_flat = discrete_tables(cpd, spaces, program)
    ref_start, ref_count = discrete_refs(writer, cpd.parents, spaces, program)
    target = program.discrete_slots[name] if kind == codes.SAMPLE_DISCRETE else 0
    writer.op(kind=kind, target=target, size=spaces[name].card, source=source, refs=ref_start,
              ref_count=ref_count, table=writer.pool(flat), log_table=writer.pool(log_flat))


def plan_slice(net: DBN, order, first: bool, program, part, packed: dict, allocated: dict,
               particles: int) -> JitSlice:
    """Slice 0 (``first``) or the step: one op per node in topological order (``part``: the ``FusedSlice`` whose
    noise and uniform rows the kernels read)."""
    writer, spaces = SliceWriter(), {n: node.space for n, node in net.nodes.items()}
    constants = {name: constant for name, _, constant in part.observations}
    for name in order:
        node = net.nodes[name]
        discrete = isinstance(node.space, Discrete)
        if name in program.constants and not node.observed:
            continue
        if node.input:
            writer.op(kind=codes.INPUT_DISCRETE if discrete else codes.INPUT_REAL, size=1 if discrete else
                      node.space.dim, target=program.discrete_slots[name] if discrete else program.real_slots[name][0],
                      source=packed[name])
            continue
        cpd = node.slice0_cpd() if first else node.step_cpd()
        if node.observed:
            if discrete:
                discrete_op(writer, codes.OBSERVE_DISCRETE, name, cpd, spaces, program, packed[name])
            else:
                real_op(writer, codes.OBSERVE_REAL, name, cpd, spaces, program, packed[name], constants[name])
        elif name in allocated:
            writer.op(kind=codes.ALLOCATED, target=program.discrete_slots[name], source=len(writer.allocated))
            writer.allocated.extend(allocated[name].long().reshape(-1).tolist())
        elif isinstance(cpd, cpds.Persist):
            parent = cpd.parents[0]
            source = program.discrete_slots[parent.name] if discrete else program.real_slots[parent.name][0]
            writer.op(kind=codes.COPY_DISCRETE if discrete else codes.COPY_REAL, size=1 if discrete else
                      node.space.dim, target=program.discrete_slots[name] if discrete else program.real_slots[name][0],
                      source=source, lag=int(bool(parent.lag)))
        elif discrete:
            discrete_op(writer, codes.SAMPLE_DISCRETE, name, cpd, spaces, program, part.uniform_rows[name])
        else:
            real_op(writer, codes.SAMPLE_REAL, name, cpd, spaces, program, part.noise_rows[name][0])
    return writer.done(particles)


def build_jit_program(net: DBN, program, particles: int, allocation=None) -> JitProgram:
    """The numba kernels' plan beside ``program`` (the ``FusedProgram`` of the bootstrap method), or ``ModelError``
    naming the node the kernels do not cover."""
    structure = net.validate()
    packed, offset = {}, 0
    for name in list(structure.observed) + list(structure.inputs):
        space = net.nodes[name].space
        packed[name], offset = offset, offset + (space.dim if isinstance(space, Real) else 1)
    allocated = {} if allocation is None else {n: v for n, v in allocation.values.items()
                                               if n not in program.constants}
    marginals, offset = [], 0
    for name, card in program.discrete_cards.items():
        if name not in program.constants:
            marginals.append((name, offset, card, program.discrete_slots[name]))
            offset += card
    return JitProgram(
        fused=program,
        first=plan_slice(net, structure.slice0, True, program, program.first, packed, allocated, particles),
        step=plan_slice(net, structure.step_order, False, program, program.step, packed, {}, particles),
        packed=tuple((n, o, net.nodes[n].space.dim if isinstance(net.nodes[n].space, Real) else 1,
                      isinstance(net.nodes[n].space, Real)) for n, o in packed.items()),
        marginals=tuple(marginals))


__all__ = ["build_jit_program"]
