"""``msp.exact(net)``: the exact engine that fits a declaration.

* all nodes discrete: forward filtering by variable elimination over the
  two-slice structure (``inference/exact_discrete.py``);
* real nodes linear-Gaussian given static discrete nodes (the reaching model:
  the goal persists): a bank of Kalman filters, one per joint configuration of
  the discrete latents -- the Rao-Blackwellised program run once per
  configuration with its prior as weight, never resampled;
* anything else raises ``ModelError`` naming the node and CPD in the way.
"""
from __future__ import annotations

import math

import torch

from .compile import plan_slices, rao_blackwell_reason, stratified_allocation
from .errors import ModelError
from .graph.cpd import Fn
from .graph.dbn import DBN
from .graph.spaces import Discrete
from .inference.smc import SMCEngine


class ExactEngine:
    """Common facade: ``run(observations) -> FilterResult`` with ``method`` set."""

    method = "exact"

    def run(self, observations: dict, progress: bool = False):
        raise NotImplementedError


class KalmanBank(ExactEngine):
    """Exact filtering for conditionally linear-Gaussian DBNs with static discrete latents.

    Every joint configuration ``k`` of the discrete latents runs one Kalman
    filter; its weight is ``p(k) p(obs_0:t | k)``, so ``marginal`` is exact and
    ``log_evidence = log sum_k p(k) p(obs | k)``.
    """

    method = "kalman_bank"

    def __init__(self, net: DBN, dtype=torch.float64):
        structure = net.validate()
        discrete = [n for n in structure.latent if isinstance(net.nodes[n].space, Discrete)]
        missing = [n for n in discrete if n not in structure.slice0]
        if missing:
            raise ModelError(f"node {missing[0]!r} has no slice-0 value; the Kalman bank needs every discrete "
                             f"latent in slice 0")
        num_configs = math.prod(net.nodes[n].space.card for n in discrete)
        if num_configs > 200_000:
            raise ModelError(f"the Kalman bank would need {num_configs} filters (discrete latents {discrete}); "
                             f"use SMC instead")
        allocation = stratified_allocation(net, num_configs)
        uncovered = sorted(set(discrete) - set(allocation.values if allocation else ()))
        if uncovered:
            raise ModelError(f"node {uncovered[0]!r} depends on an observed node in slice 0, so the Kalman bank "
                             f"cannot enumerate it; use SMC")
        program = plan_slices(net, "rao_blackwell", dtype=dtype, allocation=allocation)
        self.net, self.num_configs = net, num_configs
        # One particle per configuration, never resampled: the weights are exact.
        self.engine = SMCEngine(program, num_configs, ess_threshold=0.0, on_collapse="continue")

    def run(self, observations: dict, progress: bool = False):
        result = self.engine.run(observations, progress=progress)
        result.method = self.method
        return result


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


def exact(net: DBN, dtype=torch.float64) -> ExactEngine:
    """The exact engine that fits ``net``, or ``ModelError`` saying why none does."""
    reason = exact_reason(net)
    if reason is not None:
        raise ModelError(reason)
    structure = net.validate()
    if all(isinstance(net.nodes[n].space, Discrete) for n in structure.step_order):
        from .inference.exact_discrete import DiscreteForward

        return DiscreteForward(net)
    rb = rao_blackwell_reason(net, structure)
    if rb is not None:
        raise ModelError(f"no exact engine for DBN {net.name!r}: {rb}")
    for name in structure.latent:
        node = net.nodes[name]
        if isinstance(node.space, Discrete) and not node.static:
            raise ModelError(
                f"no exact engine for DBN {net.name!r}: discrete node {name!r} changes over time "
                f"({node.cpd.family}), so exact inference over the real nodes is exponential in T; "
                f"use msp.inference.IMM (approximate) or SMC")
    return KalmanBank(net, dtype=dtype)


__all__ = ["ExactEngine", "KalmanBank", "exact", "exact_reason"]
