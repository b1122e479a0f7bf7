"""``msp.exact(net)``: the exact engine that fits a declaration.

* all nodes discrete: forward filtering by variable elimination over the
  two-slice structure (``inference/exact_discrete.py``);
* real nodes linear-Gaussian given discrete latents that are static (the
  reaching model: the goal persists) or deterministic (a clock, a phase counter,
  a left-to-right progression: one successor per configuration; or a switch driven
  by a discrete input, one successor per configuration and input value,
  ``bank_switches.py``): a bank of
  Kalman filters, one per slice-0 configuration, run as one batched recursion
  (``exact_bank.KalmanBank``, ``inference/kalman_bank.py``); ``smooth`` gives RTS;
* switching linear-Gaussian models (``Sticky`` discrete nodes), where exact
  inference is exponential in T: ``exact(net, approximate=True)`` returns the
  interacting-multiple-model filter ``IMMApproximate`` (``inference/imm.py``),
  a deterministic *approximate* baseline;
* anything else raises ``ModelError`` naming the node and CPD in the way.
"""
from __future__ import annotations

import math

import torch

from ..errors import ModelError
from ..graph.cpd import Fn, Persist
from ..graph.dbn import DBN
from ..graph.spaces import Discrete
from .bank_plan import deterministic_reason
from .exact_bank import KalmanBank
from .imm_bank_engine import IMMBank
from .planning import plan_slices, rao_blackwell_reason, stratified_allocation


class ExactEngine:
    """Common facade: ``run(observations) -> FilterResult`` with ``method`` set."""

    method = "exact"

    def run(self, observations: dict, progress: bool = False):
        raise NotImplementedError


def exact_reason(net: DBN) -> str | None:
    """Why no exact engine fits (``None`` when one does)."""
    structure = net.validate()
    for name in structure.step_order:
        node = net.nodes[name]
        for label, cpd in (("init", node.init), ("cpd", node.cpd)):
            if isinstance(cpd, Fn):
                return (f"node {name!r} has an Fn {label} CPD (arbitrary Python code), which exact engines cannot "
                        f"integrate; declare it with a built-in family or use msp.compile for SMC")
    return None


def discrete_template(net: DBN, dtype=torch.float64):
    """The two-slice factors of an all-discrete DBN as plain tensors (``inference.exact_discrete.TwoSlice``)."""
    from ..inference.exact_discrete import Factor, TwoSlice

    structure = net.validate()
    cards = {n: node.space.card for n, node in net.nodes.items()}

    def factor(name, cpd, first):
        if isinstance(cpd, Persist) and not first:
            return Factor(name, ((name, 1),), None)
        parents = tuple((ref.name, 0 if first else ref.lag) for ref in cpd.parents)
        parent_cards = [cards[p] for p, _ in parents]
        table = cpd.full_table(parent_cards).to(dtype).expand(*parent_cards, cards[name])
        return Factor(name, parents, table)

    first = tuple(factor(n, net.nodes[n].slice0_cpd(), True) for n in structure.slice0)
    step = tuple(factor(n, net.nodes[n].step_cpd(), False) for n in structure.step_order)
    # Inputs are evidence with an all-ones factor: their value is known and adds no likelihood.
    return TwoSlice(cards, first, step, tuple(structure.observed) + tuple(structure.inputs))


def discrete_forward(net: DBN, dtype=torch.float64, on_collapse: str = "raise"):
    """``DiscreteForward`` for an all-discrete ``net``, checking observations like ``msp.compile``."""
    from ..inference.exact_discrete import DiscreteForward
    from .observations import ObservationChecker

    structure = net.validate()
    checker = ObservationChecker({n: net.nodes[n].space for n in structure.observed}, dtype=dtype,
                                 inputs={n: net.nodes[n].space for n in structure.inputs})
    return DiscreteForward(discrete_template(net, dtype), checker.sequence, on_collapse=on_collapse, dtype=dtype)


def configuration_transition(net: DBN, discrete: list, values: dict) -> torch.Tensor:
    """``log p(k_t = j | k_{t-1} = i)`` over joint configurations ``(K, K)`` from the step CPD tables.

    ``values[name]`` is ``(K,)``: the node's value in each configuration.
    """
    num = len(next(iter(values.values()))) if values else 1
    previous = {n: v.unsqueeze(1) for n, v in values.items()}    # (K, 1): i
    current = {n: v.unsqueeze(0) for n, v in values.items()}     # (1, K): j
    probability = torch.ones(num, num, dtype=torch.float64)
    for name in discrete:
        cpd = net.nodes[name].step_cpd()
        for ref in cpd.parents:
            if ref.name not in values:
                raise ModelError(f"node {name!r}: parent {ref!s} is not a discrete latent; the IMM filter needs "
                                 f"discrete nodes that depend only on discrete latents")
        parent_cards = [net.nodes[r.name].space.card for r in cpd.parents]
        table = cpd.full_table(parent_cards).double().expand(*parent_cards, net.nodes[name].space.card)
        index = [previous[r.name] if r.lag else current[r.name] for r in cpd.parents]
        probability = probability * table[(*index, current[name])].expand(num, num)
    return torch.log(probability)


def imm_approximate(net: DBN, dtype=torch.float64, batched: bool = True):
    """The IMM filter (approximate) for a switching linear-Gaussian ``net``; see ``inference/imm.py``.

    ``batched`` (default): the numpy IMM on the Kalman bank's planned maps (``exact_bank.IMMBank``)
    where it applies (no observed discrete node, no input, no parameter that needs gradients);
    otherwise, or with ``batched=False``, the torch program below.

    The per-mode Kalman step is the Rao-Blackwellised program with every
    discrete latent held at its configuration (``Persist``); the switching
    itself is the IMM's mixing step, with the transition built from the CPDs.
    """
    from ..inference.imm import IMMApproximate

    structure = net.validate()
    reason = exact_reason(net) or rao_blackwell_reason(net, structure)
    if reason is not None:
        raise ModelError(f"no IMM filter for DBN {net.name!r}: {reason}")
    discrete = [n for n in structure.latent if isinstance(net.nodes[n].space, Discrete)]
    missing = [n for n in discrete if n not in structure.slice0]
    if missing:
        raise ModelError(f"node {missing[0]!r} has no slice-0 value; the IMM filter needs every discrete latent "
                         f"in slice 0 (give it an init= CPD)")
    num_modes = math.prod(net.nodes[n].space.card for n in discrete)
    allocation = stratified_allocation(net, num_modes, positive_only=False)
    uncovered = sorted(set(discrete) - set(allocation.values if allocation else ()))
    if uncovered:
        raise ModelError(f"node {uncovered[0]!r} depends on an observed node in slice 0, so the IMM filter "
                         f"cannot enumerate it; use SMC")
    for name in structure.step_order:
        for ref in net.nodes[name].step_cpd().parents:
            if (not isinstance(net.nodes[name].space, Discrete) and ref.lag and ref.name in discrete
                    and not net.nodes[ref.name].static):
                raise ModelError(f"node {name!r} reads the switching node {ref!s}; the IMM filter merges the "
                                 f"previous mode away, so real nodes may read switching nodes of the same slice only")
    observed_discrete = [n for n in structure.observed if isinstance(net.nodes[n].space, Discrete)]
    if batched and not observed_discrete and not structure.inputs:
        # The batched numpy IMM on the bank's planned maps (inference/imm_bank.py); parameters that
        # need gradients keep the torch program below.
        try:
            bank = IMMBank(net, torch.zeros(num_modes, num_modes, dtype=torch.float64), dtype=dtype)
        except ModelError:
            bank = None
        if bank is not None:
            bank.log_transition = configuration_transition(net, discrete, bank.plan.configurations)
            return bank
    program = plan_slices(net, "rao_blackwell", dtype=dtype, allocation=allocation)
    held = {n: Persist().bind(n, net.nodes[n].space) for n in discrete}
    program.step_plan.cpds = {**program.step_plan.cpds, **held}   # a fresh dict: the net's CPDs are untouched
    return IMMApproximate(program, configuration_transition(net, discrete, allocation.values))


def exact(net: DBN, dtype=torch.float64, approximate: bool = False, on_collapse: str = "raise",
          device="cpu") -> ExactEngine:
    """The exact engine that fits ``net``, or ``ModelError`` saying why none does.

    ``approximate=True``: where exact inference is exponential (a switching
    linear-Gaussian model with ``Sticky`` discrete nodes) return the approximate
    IMM filter (``method == "imm_approximate"``) instead of raising; models with
    an exact engine still get the exact one. ``device``: where the engine's tensors
    live (the Kalman bank; results are identical on the CPU either way).
    """
    reason = exact_reason(net)
    if reason is not None:
        raise ModelError(reason)
    structure = net.validate()
    if all(isinstance(net.nodes[n].space, Discrete) for n in structure.step_order):
        return discrete_forward(net, dtype=dtype, on_collapse=on_collapse)
    rb = rao_blackwell_reason(net, structure)
    if rb is not None:
        raise ModelError(f"no exact engine for DBN {net.name!r}: {rb}")
    discrete = [n for n in structure.latent if isinstance(net.nodes[n].space, Discrete)]
    for name in discrete:
        why = deterministic_reason(net, name, discrete)
        if why is not None:
            if approximate:
                return imm_approximate(net, dtype=dtype)
            raise ModelError(
                f"no exact engine for DBN {net.name!r}: {why}; use "
                f"msp.exact(net, approximate=True) for the IMM filter (IMMApproximate, approximate) or "
                f"msp.compile for SMC")
    return KalmanBank(net, dtype=dtype, device=device, on_collapse=on_collapse)


__all__ = ["ExactEngine", "KalmanBank", "configuration_transition", "discrete_forward", "discrete_template", "exact",
           "exact_reason", "imm_approximate"]
