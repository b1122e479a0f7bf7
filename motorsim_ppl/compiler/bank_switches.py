"""Discrete latents switched by a known input: each configuration's path, planned once as a successor table.

A discrete latent whose step table is one-hot for every value of its parents, discrete *input* parents
included (``g_t ~ Table(g[t-1], k)`` with ``k`` a cue, a clock or a trial phase given per frame and per
stream), still follows one path per configuration: the path is fixed by the configuration *and* the
inputs. The Kalman bank then stays exact with ``K`` filters at every frame -- each member moves to its own
successor, picked by the frame's input value, stream by stream.

At compile time (``plan_switches``) the joint values of the discrete latents that any input sequence can
reach from the slice-0 configurations are enumerated (a closure, ``S`` states), with

    successor[s, w] = the state after s when the switching inputs' joint value is w     (S, W)

and the map *mode* of each state (the joint value the real nodes read: ``BankPlan.read_by_real``). A run
gathers each stream's paths, ``state[t, b, k] = successor[state[t - 1, b, k], w[b, t]]`` (``switch_paths``):
``T`` lookups of ``(B, K)``, no branching.

Shapes: ``B`` streams, ``T`` frames, ``K`` configurations, ``S`` reachable states, ``W`` joint switching-input
values, ``D`` modes.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from ..errors import ModelError
from ..graph.dbn import DBN
from ..graph.spaces import Discrete

MAX_STATES = 200_000


class SwitchPlan(NamedTuple):
    """The successor table of input-switched discrete latents (see the module docstring).

    ``slots`` ``((input, lag), ...)`` the switching inputs' slots and ``cards`` their cardinalities
    (``w`` is their joint value, ``np.ravel_multi_index`` order); ``states`` ``{name: (S,)}`` each reachable
    joint value; ``successor`` ``(S, W)``; ``start`` ``(K,)`` each configuration's slice-0 state;
    ``mode_of_state`` ``(S,)``; ``modes`` ``{name: (D,)}`` the joint values the maps are planned for.
    """

    slots: tuple
    cards: tuple
    states: dict
    successor: np.ndarray
    start: np.ndarray
    mode_of_state: np.ndarray
    modes: dict


def switching_inputs(net: DBN, discrete: list) -> list:
    """The ``(input, lag)`` slots the step CPDs of the moving discrete latents read (sorted)."""
    inputs = set(net.validate().inputs)
    return sorted({(ref.name, ref.lag) for name in discrete if not net.nodes[name].static
                   for ref in net.nodes[name].step_cpd().parents if ref.name in inputs})


def _successors(net: DBN, order: list, previous: dict, switch: dict) -> dict:
    """The next joint value ``{name: (M,)}`` from ``previous`` ``{name: (M,)}`` and the switching inputs'
    values ``{(input, lag): (M,)}``: each step CPD's one-hot row, in step order."""
    current: dict = {}
    for name in order:
        node = net.nodes[name]
        if node.static:
            current[name] = previous[name]
            continue
        cpd = node.step_cpd()
        parents = [switch[(r.name, r.lag)] if (r.name, r.lag) in switch else
                   (previous[r.name] if r.lag else current[r.name]) for r in cpd.parents]
        current[name] = cpd.probs(parents).argmax(-1)
    return current


def plan_switches(net: DBN, discrete: list, configurations: dict, keyed: list) -> SwitchPlan:
    """The closure of the states reachable from ``configurations`` ``{name: (K,)}`` under every switching-input
    value, their successor table and modes (``keyed``: the latents the real nodes read, the mode's key)."""
    slots = switching_inputs(net, discrete)
    cards = tuple(net.nodes[name].space.card for name, _ in slots)
    count = math.prod(cards)
    grid = [torch.as_tensor(g) for g in np.unravel_index(np.arange(count), cards)]
    order = [n for n in net.validate().step_order if n in configurations]
    index: dict = {}
    rows: list = []

    def intern(key: tuple) -> int:
        if key not in index:
            index[key] = len(rows)
            rows.append(key)
        return index[key]

    with torch.no_grad():
        start_rows = torch.stack([configurations[n].cpu().long() for n in order], -1)      # (K, L)
        start = np.array([intern(tuple(r)) for r in start_rows.tolist()], dtype=np.int64)
        successor: list = []
        done = 0
        while done < len(rows):                       # breadth first: each pass expands the states new in the last
            frontier = torch.tensor(rows[done:], dtype=torch.long)                            # (F, L)
            done = len(rows)
            previous = {n: frontier[:, i].repeat_interleave(count) for i, n in enumerate(order)}
            switch = {slot: g.repeat(len(frontier)) for slot, g in zip(slots, grid)}
            after = _successors(net, order, previous, switch)
            joint = torch.stack([after[n].long() for n in order], -1).tolist()                 # (F W, L)
            successor.extend(intern(tuple(r)) for r in joint)
            if len(rows) > MAX_STATES:
                raise ModelError(f"the input-switched discrete latents {order} reach more than {MAX_STATES:,} joint "
                                 f"values; the Kalman bank would plan maps for each -- use msp.compile for SMC")
    states = torch.tensor(rows, dtype=torch.long).reshape(len(rows), len(order))
    values = {n: states[:, i] for i, n in enumerate(order)}
    key = torch.stack([values[n] for n in keyed], -1)
    unique, mode_of_state = torch.unique(key, dim=0, return_inverse=True)
    return SwitchPlan(tuple(slots), cards, values, np.asarray(successor, dtype=np.int64).reshape(len(rows), count),
                      start, mode_of_state.numpy().astype(np.int64), {n: unique[:, i] for i, n in enumerate(keyed)})


def switch_index(plan: SwitchPlan, inputs: dict, previous: dict | None = None) -> np.ndarray:
    """The switching inputs' joint value ``w`` ``(B, C)`` of each stream and frame from ``{input: (B, C)}``;
    a slot read at ``[t-1]`` takes the frame before (``previous`` ``{input: (B,)}`` before the first frame;
    ``None``: the first frame is frame 0, where no step reads it)."""
    parts = []
    for name, lag in plan.slots:
        value = np.asarray(inputs[name]).astype(np.int64)
        if lag:
            before = value[:, :1] if previous is None else np.asarray(previous[name]).astype(np.int64).reshape(-1, 1)
            value = np.concatenate([before, value[:, :-1]], 1)
        parts.append(value)
    return np.ravel_multi_index(parts, plan.cards)


def switch_paths(plan: SwitchPlan, switch: np.ndarray, streams: int) -> np.ndarray:
    """Each stream's and configuration's state per frame ``(T, B, K)`` from ``w`` ``(B, T)``: slice 0's
    configuration, then one successor lookup a frame."""
    frames = switch.shape[1]
    path = np.empty((frames, streams, len(plan.start)), dtype=np.int64)
    if frames:
        path[0] = plan.start
    for t in range(1, frames):
        path[t] = plan.successor[path[t - 1], switch[:, t, None]]
    return path


def step_path(plan: SwitchPlan, before: np.ndarray | None, switch: np.ndarray, streams: int) -> np.ndarray:
    """The states ``(B, K)`` of one online frame: slice 0's (``before`` ``None``), else the successors of
    ``before`` ``(B, K)`` under this frame's ``w`` ``(B, 1)``."""
    if before is None:
        return np.broadcast_to(plan.start, (streams, len(plan.start))).copy()
    return plan.successor[before, switch[:, :1]]


def is_switching_input(net: DBN, name: str) -> bool:
    """``name`` is a discrete input node (what a switched latent may read beside discrete latents)."""
    return name in net.validate().inputs and isinstance(net.nodes[name].space, Discrete)


__all__ = ["SwitchPlan", "is_switching_input", "plan_switches", "step_path", "switch_index", "switch_paths",
           "switching_inputs"]
