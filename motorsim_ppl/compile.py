"""Compile a declared DBN into an SMC sampler (and the inputs of exact engines).

``compile(net, particles=500, seed=0)`` validates the declaration, decides how
each slice is run and returns a ``CompiledSMC`` with ``run`` (whole sequences)
and ``init`` / ``step`` (online). The choice of method follows the graph:

* ``"bootstrap"``: every latent is drawn from its CPD, the observations weight
  (the paper's filter).
* ``"optimal"``: when the real nodes of a slice form a linear-Gaussian block
  given the sampled discrete nodes (reaching: ``u_t, x_t, z_t`` given
  ``x_{t-1}, i``), the block's latents are drawn from ``p(u_t, x_t | x_{t-1}, i, z_t)``
  and weighted by the predictive likelihood ``p(z_t | x_{t-1}, i)``.
* ``"rao_blackwell"``: when moreover no discrete node depends on a real node, the
  block is integrated out: each particle carries a Kalman mean and covariance and
  only the discrete nodes are sampled (Doucet et al. 2000).

Left unset, the method is the best the model admits (Rao-Blackwellised, then
optimal, then bootstrap).

The optimal proposal runs as sequential quasi-Monte Carlo by default
(``qmc=None``; ``inference/qmc.py``): its resampling and its Gaussian draw share one
randomised Sobol point set per stream, and it resamples every step.
"""
from __future__ import annotations

import math

import torch

from .errors import ModelError
from .graph.cpd import CPD, RealCPD
from .graph.dbn import DBN
from .graph.spaces import Discrete, Real
from .inference.proposals import PyroGuide
from .inference.smc import SMCEngine
from .observations import ObservationChecker
from .programs import Allocation, SlicePlan, SlicePrograms

METHODS = ("bootstrap", "optimal", "rao_blackwell")


def _slice_cpds(net: DBN, names, first: bool, dtype) -> dict:
    return {n: (net.nodes[n].slice0_cpd() if first else net.nodes[n].step_cpd()).cast(dtype) for n in names}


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


def slice0_configurations(net: DBN, limit: int = 1_000_000, positive_only: bool = True):
    """Joint values of the slice-0 discrete latents that have positive prior probability.

    Covers the discrete latents whose slice-0 parents are themselves covered (a
    discrete node below a real or observed node is sampled as usual). Returns
    ``{name: (K,) long}`` (empty when nothing is covered or the grid exceeds ``limit``);
    ``positive_only=False`` keeps the whole grid (modes a switching model can reach later).
    """
    structure = net.validate()
    covered: list[str] = []
    for name in structure.slice0:
        node = net.nodes[name]
        if node.observed or node.input or not isinstance(node.space, Discrete):
            continue
        if all(ref.name in covered for ref in node.slice0_cpd().parents):
            covered.append(name)
    cards = [net.nodes[n].space.card for n in covered]
    if not covered or math.prod(cards) > limit:
        return {}
    if not positive_only:
        return _grid(covered, cards)
    values = _grid(covered, cards)
    log_prior = torch.zeros(math.prod(cards), dtype=torch.float64)
    for name in covered:
        cpd = net.nodes[name].slice0_cpd()
        log_prior = log_prior + cpd.log_prob(values[name], [values[r.name] for r in cpd.parents]).double()
    # Configurations the prior rules out (e.g. a progress counter fixed at 0) get no particles.
    keep = torch.isfinite(log_prior)
    return {name: value[keep] for name, value in values.items()}


def _grid(names, cards) -> dict:
    grid = torch.arange(math.prod(cards))
    values, stride = {}, math.prod(cards)
    for name, card in zip(names, cards):
        stride //= card
        values[name] = (grid // stride) % card
    return values


def stratified_allocation(net: DBN, num_particles: int, positive_only: bool = True) -> Allocation | None:
    """Spread ``num_particles`` over the positive-prior joint values of the slice-0 discrete latents.

    Returns ``None`` when there is nothing to allocate or more configurations than
    particles (then some hypotheses would get none and sampling is as good).
    """
    configs = slice0_configurations(net, positive_only=positive_only)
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
        cpds = _slice_cpds(net, order, first, dtype)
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
    return SlicePrograms(plans[0], plans[1], spaces, checker, mode=method, dtype=dtype,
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


class CompiledSMC:
    """A DBN compiled to a particle filter. ``run`` for sequences, ``init``/``step`` online."""

    def __init__(self, net: DBN, engine: SMCEngine, method: str):
        self.net, self.engine, self.method = net, engine, method

    @property
    def num_particles(self) -> int:
        return self.engine.num_particles

    @property
    def program(self) -> SlicePrograms:
        return self.engine.program

    def init(self, streams: int | None = None, seed: int | None = None):
        """The state before frame 0 (``streams`` inferred from the first frame when ``None``)."""
        return self.engine.init(streams, seed)

    def step(self, state, frame: dict):
        """Filter one frame ``{name: value}``; returns the new state."""
        return self.engine.step(state, frame)

    def run(self, observations: dict, progress: bool = False):
        """Filter whole sequences: ``{name: (T, ...) or (B, T, ...)}`` -> ``FilterResult``."""
        return self.engine.run(observations, progress=progress)

    def __repr__(self) -> str:
        qmc = ", qmc=True" if getattr(self.engine, "qmc", False) else ""
        return f"CompiledSMC({self.net.name!r}, method={self.method!r}, particles={self.num_particles}{qmc})"


def compile(net: DBN, particles: int = 500, seed: int = 0, proposal: str | None = None,
            resampling=None, ess_threshold: float | None = None, novelty=None,
            rao_blackwellize: bool | None = None, on_collapse: str = "raise", allocation: str = "stratified",
            preserve: str | None = None, preserve_threshold: float = 1e-4, dtype=torch.float32,
            backend: str = "generic", qmc: bool | None = None) -> CompiledSMC:
    """Compile ``net`` into a vectorised SMC sampler.

    Parameters
    ----------
    particles : number of particles ``P`` per stream.
    seed : seed of the filter's own ``torch.Generator`` (same seed, same bits).
    proposal : ``"bootstrap"``, ``"optimal"``, ``None`` for the best the model admits, a callable
        ``(t, previous, frame, generator) -> {name: (value, log_q)}`` or a Pyro guide with
        ``init``/``step`` (``inference/proposals.py``); the engine weights by ``p / q``.
    resampling : ``"systematic"`` (``None``: the default), ``"stratified"``, ``"multinomial"``, ``"residual"``
        or a callable.
    ess_threshold : resample a stream when its ESS falls below ``ess_threshold * particles``
        (``None``: 0.5, or 1.0 -- every step, as SQMC does -- when ``qmc`` is on).
    novelty : a novelty detector with rejuvenation (``msp.inference.KLNovelty()``), or ``None``.
    rao_blackwellize : integrate the linear-Gaussian block out (``None``: when admissible and
        ``proposal`` is unset).
    on_collapse : ``"raise"`` (``InferenceError`` naming the frame) or ``"continue"`` (``-inf`` evidence).
    allocation : ``"stratified"`` spreads the slice-0 particles evenly over the joint values of the
        discrete latents (weighted by their prior; see ``programs.Allocation``) when there are at least
        as many particles as values; ``"prior"`` samples them from the prior (the paper's filter).
    preserve : name of a discrete latent (e.g. ``"i"``) whose values keep at least one particle through
        resampling while their posterior mass exceeds ``preserve_threshold``
        (``inference.resampling.preserving``); ``None`` resamples with ``resampling`` alone.
    qmc : sequential quasi-Monte Carlo (Gerber & Chopin 2015; ``inference/qmc.py``): particles in
        Hilbert order, resampled and (optimal proposal) moved with one randomised Sobol point set
        per stream. ``None``: on for the optimal proposal when ``resampling`` and ``preserve`` are
        unset, off otherwise; ``True`` with an explicit ``resampling`` or ``preserve`` is an error.
    backend : ``"generic"`` (default) or ``"fused"``: the bootstrap filter on precomputed kernels
        (``fused_plan.py``, ``inference/fused.py``), ``run`` only, several times faster; it refuses
        options and CPD families it does not support with ``ModelError``.
    """
    if not isinstance(net, DBN):
        raise ModelError(f"compile() needs an msp.DBN, got {type(net).__name__}")
    if not isinstance(particles, int) or isinstance(particles, bool) or particles < 1:
        raise ModelError(f"particles must be a positive integer, got {particles!r}")
    if on_collapse not in ("raise", "continue"):
        raise ModelError(f"on_collapse must be 'raise' or 'continue', got {on_collapse!r}")
    net.validate()
    if backend not in ("generic", "fused"):
        raise ModelError(f"backend must be 'generic' or 'fused', got {backend!r}")
    if backend == "fused":
        from .fused_plan import compile_fused

        if qmc:
            raise ModelError("backend='fused' has no SQMC (qmc=True); use backend='generic'")
        _refuse_for_fused(net)
        return compile_fused(net, particles, seed, proposal, resampling or "systematic",
                             _ess_threshold(ess_threshold, False), novelty, rao_blackwellize, on_collapse,
                             allocation, preserve, dtype)
    if rao_blackwellize:
        method = "rao_blackwell"
    elif proposal is None:
        method = best_method(net) if rao_blackwellize is None else best_method_without_rb(net)
    elif proposal in ("bootstrap", "optimal"):
        method = proposal
    elif callable(proposal) or (hasattr(proposal, "init") and hasattr(proposal, "step")):
        method = "bootstrap"
    else:
        raise ModelError(f"unknown proposal {proposal!r}; choose 'bootstrap', 'optimal', a callable "
                         f"(see inference/proposals.py) or a Pyro guide with init/step")
    if allocation not in ("stratified", "prior"):
        raise ModelError(f"allocation must be 'stratified' or 'prior', got {allocation!r}")
    spread = stratified_allocation(net, particles) if allocation == "stratified" else None
    user_proposal = None
    if proposal is not None and not isinstance(proposal, str):
        user_proposal = proposal if not hasattr(proposal, "step") else PyroGuide(proposal)
        if isinstance(user_proposal, PyroGuide):
            user_proposal.num_particles = particles
    program = plan_slices(net, method, dtype=dtype, allocation=spread, proposal=user_proposal)
    if preserve is not None and preserve not in program.discrete_cards:
        raise ModelError(f"preserve={preserve!r} must name a discrete latent node; discrete latents: "
                         f"{sorted(program.discrete_cards)}")
    qmc = _use_qmc(qmc, method, resampling, preserve)
    engine = SMCEngine(program, particles, resampling=resampling or "systematic",
                       ess_threshold=_ess_threshold(ess_threshold, qmc), on_collapse=on_collapse, novelty=novelty,
                       seed=seed, preserve=preserve, preserve_threshold=float(preserve_threshold), qmc=qmc)
    return CompiledSMC(net, engine, method)


def _refuse_for_fused(net: DBN) -> None:
    """The fused kernels know diagonal, positive noise and unindexed weights only: name what they lack."""
    for name, node in net.nodes.items():
        if node.input:
            raise ModelError(f"backend='fused' does not take input nodes ({name!r}); use backend='generic'")
        for cpd in (node.init, node.cpd):
            if not isinstance(cpd, RealCPD):
                continue
            if cpd.noise_factor is not None or bool((cpd.scale == 0).any()) or any(
                    getattr(cpd, "_weight_indexed", ())):
                raise ModelError(f"backend='fused' needs positive independent noise and unindexed weights; node "
                                 f"{name!r} has a full covariance, zero noise or mode-indexed weights: use "
                                 f"backend='generic'")


def _ess_threshold(ess_threshold, qmc: bool) -> float:
    if ess_threshold is None:
        return 1.0 if qmc else 0.5
    if not 0.0 <= float(ess_threshold) <= 1.0:
        raise ModelError(f"ess_threshold must lie in [0, 1], got {ess_threshold!r}")
    return float(ess_threshold)


def _use_qmc(qmc, method: str, resampling, preserve) -> bool:
    """Resolve ``compile(qmc=...)``: ``None`` means on for the optimal proposal with default resampling."""
    if qmc is None:
        return method == "optimal" and resampling is None and preserve is None
    if qmc and resampling is not None:
        raise ModelError(f"qmc=True draws its own resampling points; leave resampling unset (got {resampling!r}) "
                         f"or pass qmc=False")
    if qmc and preserve is not None:
        raise ModelError(f"qmc=True cannot be combined with preserve={preserve!r}: pass qmc=False to keep "
                         f"hypotheses alive with inference.resampling.preserving")
    return bool(qmc)


def best_method_without_rb(net: DBN) -> str:
    try:
        plan_slices(net, "optimal")
        return "optimal"
    except ModelError:
        return "bootstrap"


__all__ = ["CPD", "CompiledSMC", "METHODS", "best_method", "compile", "plan_slices"]
