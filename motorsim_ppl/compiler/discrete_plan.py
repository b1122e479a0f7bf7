"""The planned kernels of discrete nodes (Table, Sticky): a flat row-offset CDF, or past ``MAX_TABLE`` entries a
row search (``fused_tables.py``), and the parent lookups every planned kernel reads.

A discrete CPD over parents with ``C`` joint configurations and ``K`` values is one flat CDF of ``C K``
entries, row ``r`` spanning ``[2 r, 2 r + 1.5]``: a single ``searchsorted`` of ``u + 2 r`` samples every
particle's row at once (``sample.draw`` hands the same table to the numba kernels), and one ``take`` from the
flat log-table weighs an observed value. ``fused_plan.py`` assembles these kernels into slices.

Shapes: a node's values ``(B, P)`` int64, its uniforms ``(B, P)`` float64; tables ``(C, K)``.
"""
from __future__ import annotations

import math

import torch

from ..graph import cpd as cpds
from ..inference.fused_state import DiscreteDraw
from .fused_tables import sticky_kernels, table_kernels

MAX_TABLE = 1 << 22   # flat CDF entries (parent configurations x values) a discrete node may use


def lookup(ref):
    """``fn(current, previous) -> value`` of a parent reference."""
    name = ref.name
    if ref.lag:
        return lambda current, previous: previous[name]
    return lambda current, previous: current[name]


def parent_rows(cpd, refs, spaces, constants):
    """Row index of the discrete parents ``refs`` (constant nodes dropped): ``(fn, cards kept, keep mask)``."""
    kept = [(ref, spaces[ref.name].card) for ref in refs if ref.name not in constants]
    lookups = [(lookup(ref), card) for ref, card in kept]
    strides = [math.prod(card for _, card in kept[i + 1:]) for i in range(len(kept))]

    def row(current, previous):
        value = None
        for (fn, _), stride in zip(lookups, strides):
            part = fn(current, previous)
            value = part * stride if value is None and stride != 1 else (
                part if value is None else torch.add(value, part, alpha=stride))
        return value

    keep = [ref.name not in constants for ref in refs]
    return (row if kept else None), math.prod(card for _, card in kept), keep


def reduce_constant_axes(table, keep):
    """Drop the axes of constant (cardinality-1) parents from ``(*parent_cards, ...)``."""
    index = tuple(slice(None) if k else 0 for k in keep)
    return table[index] if index else table


def discrete_table(node, cpd, spaces):
    """``(*parent_cards, K)`` float64 probabilities of a discrete CPD over its declared parents."""
    cards = [spaces[ref.name].card for ref in cpd.parents]
    return cpd.full_table(cards).double().expand(*cards, spaces[node].card)


def discrete_kernels(node, cpd, spaces, constants):
    """``(sample_fn, log_prob_fn)`` of a Table/Sticky node via a flat CDF and a flat log-table."""
    card = spaces[node].card
    row, configs, keep = parent_rows(cpd, cpd.parents, spaces, constants)
    if configs * card > MAX_TABLE:
        return large_discrete_kernels(node, cpd, spaces, constants)
    probs = reduce_constant_axes(discrete_table(node, cpd, spaces), keep).reshape(configs, card)
    cdf = probs.cumsum(-1) / probs.sum(-1, keepdim=True)
    # From the last value with mass on, every entry is 1.5: round-off in u + 2 r can
    # then neither pass the row's end nor select a trailing zero-probability value.
    last = (probs > 0).long().mul(torch.arange(card)).amax(-1, keepdim=True)
    cdf = torch.where(torch.arange(card) >= last, 1.5, cdf)
    # Row r spans [2 r, 2 r + 1.5]: one sorted sequence for every parent configuration.
    flat = (cdf + 2.0 * torch.arange(configs, dtype=torch.float64).unsqueeze(-1)).reshape(-1).contiguous()
    log_flat = torch.log(probs).reshape(-1).contiguous()

    def sample(current, previous, noise):
        out = current[node]
        if row is None:
            torch.searchsorted(flat, noise[node], right=True, out=out)
            return
        rows = row(current, previous)
        torch.searchsorted(flat, torch.add(noise[node], rows, alpha=2.0), right=True, out=out)
        out.sub_(rows, alpha=card)

    def log_prob(current, previous, value):
        index = value if row is None else torch.add(value, row(current, previous), alpha=card)
        return torch.take(log_flat, index), 1.0

    # What compiled kernels (``inference/jit``) read instead of calling the closure: the same flat CDF.
    sample.draw = DiscreteDraw(node, flat.cpu().numpy(), card, parent_strides(cpd.parents, spaces, constants))
    return sample, log_prob


def large_discrete_kernels(node, cpd, spaces, constants):
    """``(sample_fn, log_prob_fn)`` of a Table/Sticky node over more than ``MAX_TABLE`` entries, without the flat
    CDF (``fused_tables.py``): each particle's row gathered and searched; a Sticky node as keep-or-redraw."""
    card = spaces[node].card
    if isinstance(cpd, cpds.Sticky):
        refs = cpd.parents[1:]   # the redraw's parents: those of the init CPD (parent 0 is node[t-1])
        redraw_row, configs, keep = parent_rows(cpd, refs, spaces, constants)
        cards = [spaces[ref.name].card for ref in refs]
        redraw = torch.full((1, card), 1.0 / card, dtype=torch.float64) if cpd.redraw is None else \
            reduce_constant_axes(cpd.redraw.full_table(cards).double().expand(*cards, card), keep).reshape(-1, card)
        return sticky_kernels(node, float(cpd.stay), redraw, redraw_row, MAX_TABLE)
    row, configs, keep = parent_rows(cpd, cpd.parents, spaces, constants)
    probs = reduce_constant_axes(discrete_table(node, cpd, spaces), keep).reshape(configs, card)
    return table_kernels(node, probs, row, MAX_TABLE)


def parent_strides(refs, spaces, constants) -> tuple:
    """``((name, lag, stride), ...)`` of the discrete parents ``refs`` (constant nodes dropped): the row of a
    flat table is ``sum stride * value``, as ``parent_rows`` computes it."""
    kept = [ref for ref in refs if ref.name not in constants]
    cards = [spaces[ref.name].card for ref in kept]
    return tuple((ref.name, ref.lag, math.prod(cards[i + 1:])) for i, ref in enumerate(kept))
