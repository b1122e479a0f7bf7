"""The compile stage's analysis of a declaration: which method fits, which particles go where, the slice programs.

``msp.compile`` (``compile.py``) and ``msp.exact`` (``exact.py``) both plan from here;
nothing in this module runs a filter. Pipeline: declaration (``graph/``) -> planning
(this module, ``fused_plan.py``) -> engines (``inference/``) -> readouts.
"""
from __future__ import annotations

import math

import torch

from ..errors import ModelError
from ..graph.cpd import Persist, RealCPD
from ..graph.cpd_real import static_real
from ..graph.dbn import DBN
from ..graph.spaces import Discrete, Real
from .observations import ObservationChecker
from .programs import Allocation, SlicePlan, SlicePrograms

METHODS = ("bootstrap", "optimal", "rao_blackwell")


def _slice_cpds(net: DBN, names, first: bool, dtype, linear_static: bool = False) -> dict:
    """The slice's CPDs in ``dtype``; ``linear_static`` turns a static real node into its linear form.

    A real ``Persist`` (an unknown offset, a static parameter) is ``x_t = I x_{t-1}``
    with zero noise: as a noiseless ``LinearGaussian`` it joins the Gaussian block,
    so the Kalman bank, IMM and Rao-Blackwellisation carry it by state augmentation.
    """
    out = {}
    for name in names:
        node = net.nodes[name]
        cpd = node.slice0_cpd() if first else node.step_cpd()
        if linear_static and isinstance(cpd, Persist) and isinstance(node.space, Real):
            cpd = static_real(name, node.space)
        out[name] = cpd.cast(dtype)
    return out


def linear_gaussian_block(net: DBN, names, cpds: dict) -> tuple[tuple[str, ...], str | None]:
    """The real nodes of a slice if they form a linear-Gaussian block, else the reason why not.

    Requirements: every real node has a linear-Gaussian CPD family (not ``Fn``), and
    no discrete node has a real parent in the same slice (discrete nodes are
    sampled before the block).
    """
    # Input nodes are given, like sampled parents: they enter the block's offset, never its vector.
    block = tuple(n for n in names if isinstance(net.nodes[n].space, Real) and not net.nodes[n].input)
    for name in block:
        if not isinstance(cpds[name], RealCPD):
            return block, (f"node {name!r} has a {cpds[name].family} CPD, which is not linear-Gaussian; "
                           f"use Gaussian/LinearGaussian/Attractor/Kinematic or proposal='bootstrap'")
    for name in names:
        if isinstance(net.nodes[name].space, Discrete):
            for ref in cpds[name].parents:
                if ref.lag == 0 and ref.name in block:
                    return block, (f"discrete node {name!r} depends on real node {ref.name!r} in the same slice, "
                                   f"so the real block cannot be proposed jointly")
    return block, None


def rao_blackwell_reason(net: DBN, structure) -> str | None:
    """Why the real nodes cannot be integrated out (``None`` when they can)."""
    for name in structure.step_order:
        node = net.nodes[name]
        for cpd in (node.slice0_cpd(), node.step_cpd()):
            if cpd is None:
                continue
            for ref in cpd.parents:
                parent = net.nodes[ref.name]
                if isinstance(node.space, Discrete) and isinstance(parent.space, Real):
                    return (f"discrete node {name!r} depends on real node {ref.name!r}; Rao-Blackwellisation "
                            f"needs discrete nodes that do not depend on real ones")
                if ref.lag and isinstance(parent.space, Real) and parent.observed:
                    return f"node {name!r} depends on observed real node {ref.name}[t-1]"
    return None


def slice0_configurations(net: DBN, limit: int = 1_000_000, positive_only: bool = True, inputs: bool = False):
    """Joint values of the slice-0 discrete latents that have positive prior probability.

    Covers the discrete latents whose slice-0 parents are themselves covered (a
    discrete node below a real or observed node is sampled as usual). Returns
    ``{name: (K,) long}`` (empty when nothing is covered or the grid exceeds ``limit``);
    ``positive_only=False`` keeps the whole grid (modes a switching model can reach later).
    ``inputs=True`` (the exact banks): a discrete input parent counts as covered, and a row is kept when its
    prior is positive for some value of the inputs (each stream weighs it at its own, ``BankPlan.prior``).
    """
    structure = net.validate()
    discrete_inputs = [n for n in structure.inputs if isinstance(net.nodes[n].space, Discrete)] if inputs else []
    covered: list[str] = []
    for name in structure.slice0:
        node = net.nodes[name]
        if node.observed or node.input or not isinstance(node.space, Discrete):
            continue
        if all(ref.name in covered or ref.name in discrete_inputs for ref in node.slice0_cpd().parents):
            covered.append(name)
    cards = [net.nodes[n].space.card for n in covered]
    if not covered:
        return {}
    if not positive_only:
        return _grid(covered, cards) if math.prod(cards) <= limit else {}
    return _positive_grid(net, covered, limit, discrete_inputs)


def _positive_grid(net: DBN, covered: list, limit: int, inputs: list = ()) -> dict:
    """The positive-prior rows of the grid over ``covered`` (row-major, first name slowest), built node by node.

    Each node is crossed with the rows kept so far and its zero-probability values dropped at once, so
    deterministic nodes (a clock, a switch-time counter: one-hot priors) add no factor to the work: the full
    product would be the cards' product, often past ``limit``, although few rows have positive prior.
    A node reading discrete ``inputs`` keeps a row positive under some joint value of theirs.
    """
    cards = [net.nodes[n].space.card for n in inputs]
    input_grid = {n: v.unsqueeze(-1) for n, v in _grid(inputs, cards).items()}      # (V, 1) each
    values: dict = {}
    rows = 1
    for name in covered:
        card = net.nodes[name].space.card
        if rows * card > 32 * limit:        # the crossing itself would not fit in memory
            return {}
        values = {n: v.repeat_interleave(card) for n, v in values.items()}
        values[name] = torch.arange(card).repeat(rows)
        cpd = net.nodes[name].slice0_cpd()
        parents = [input_grid[r.name] if r.name in input_grid else values[r.name] for r in cpd.parents]
        keep = torch.isfinite(cpd.log_prob(values[name], parents).double())         # (R,) or (V, R)
        if keep.dim() > 1:
            keep = keep.any(0)
        values = {n: v[keep] for n, v in values.items()}
        rows = int(keep.sum())
        if rows > limit:
            return {}
    return values


def static_log_priors(net: DBN, limit: int = 1_000_000) -> dict:
    """``{name: (K,) float64}`` prior ``log p(name = v)`` of each static discrete latent covered in slice 0.

    The other slice-0 discrete latents are summed out over their joint grid (at most
    ``limit`` configurations); a value the prior rules out reads ``-inf``.
    """
    values = slice0_configurations(net, limit, positive_only=False)
    if not values:
        return {}
    log_prior = torch.zeros(next(iter(values.values())).shape[0], dtype=torch.float64)
    for name in values:
        cpd = net.nodes[name].slice0_cpd()
        log_prior = log_prior + cpd.log_prob(values[name], [values[r.name] for r in cpd.parents]).double()
    priors = {}
    for name, value in values.items():
        if net.nodes[name].static:
            card = net.nodes[name].space.card
            grouped = torch.full((card, value.shape[0]), -math.inf, dtype=torch.float64)
            grouped[value, torch.arange(value.shape[0])] = log_prior
            priors[name] = torch.logsumexp(grouped, -1)
    return priors


def _grid(names, cards) -> dict:
    grid = torch.arange(math.prod(cards))
    values, stride = {}, math.prod(cards)
    for name, card in zip(names, cards):
        stride //= card
        values[name] = (grid // stride) % card
    return values


def stratified_allocation(net: DBN, num_particles: int, positive_only: bool = True,
                          inputs: bool = False) -> Allocation | None:
    """Spread ``num_particles`` over the positive-prior joint values of the slice-0 discrete latents.

    Returns ``None`` when there is nothing to allocate or more configurations than
    particles (then some hypotheses would get none and sampling is as good).
    """
    configs = slice0_configurations(net, positive_only=positive_only, inputs=inputs)
    if not configs:
        return None
    num_configs = next(iter(configs.values())).shape[0]
    if num_configs > num_particles:
        return None
    # Contiguous blocks, not p mod K: a periodic layout aliases with the periodic
    # grid of systematic resampling and can wipe out whole hypotheses.
    config = torch.arange(num_particles) * num_configs // num_particles
    counts = torch.bincount(config, minlength=num_configs).double()
    return Allocation({name: value[config] for name, value in configs.items()},
                      torch.log(counts[config] / num_particles))


def plan_slices(net: DBN, method: str, dtype=torch.float32, allocation=None, proposal=None) -> SlicePrograms:
    """Turn a validated DBN into ``SlicePrograms`` for ``method`` (one of ``METHODS``)."""
    structure = net.validate()
    spaces = {n: node.space for n, node in net.nodes.items()}
    # An input is read from the frame like an observation; its Input CPD adds no likelihood.
    observed = set(structure.observed) | set(structure.inputs)
    plans = []
    for first, order in ((True, structure.slice0), (False, structure.step_order)):
        cpds = _slice_cpds(net, order, first, dtype, linear_static=method != "bootstrap")
        block: tuple[str, ...] = ()
        if method != "bootstrap":
            block, reason = linear_gaussian_block(net, order, cpds)
            if reason is None and method == "rao_blackwell":
                reason = rao_blackwell_reason(net, structure)
            if reason is not None:
                raise ModelError(f"cannot use {method!r} on DBN {net.name!r}: {reason}")
        plans.append(SlicePlan.build(order, cpds, observed & set(order), spaces, block))
    checker = ObservationChecker({n: spaces[n] for n in structure.observed}, dtype=dtype,
                                 inputs={n: spaces[n] for n in structure.inputs})
    return SlicePrograms(plans[0], plans[1], spaces, checker, method=method, dtype=dtype,
                         allocation=allocation, proposal=proposal)


def best_method(net: DBN) -> str:
    """The most accurate method the declaration admits."""
    structure = net.validate()
    if not any(isinstance(net.nodes[n].space, Real) for n in structure.latent):
        return "bootstrap"
    for method in ("rao_blackwell", "optimal"):
        try:
            plan_slices(net, method)
            return method
        except ModelError:
            continue
    return "bootstrap"


def best_method_without_rb(net: DBN) -> str:
    try:
        plan_slices(net, "optimal")
        return "optimal"
    except ModelError:
        return "bootstrap"
