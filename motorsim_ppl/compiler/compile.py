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

import contextvars
import math
import time
import warnings
from functools import partial

import torch

from ..errors import ModelError
from ..graph.cpd import CPD
from ..graph.dbn import DBN
from ..graph.spaces import Discrete, Real
from ..inference.fused import FusedEngine
from ..inference.jit import check_kernels, method_refusal, require_numba
from ..inference.proposals import PyroGuide
from ..inference.smc import SMCEngine
from .bank_plan import deterministic_reason
from .block_plan import SingularObservation, check_observation_noise
from .compile_checks import (  # noqa: F401 (importable here, as before)
    check_dtype,
    elapsed_ms,
    gradient_device_refusal,
    refuse_for_fused,
    resolve_device,
    resolve_ess_threshold,
)
from .compile_jit import (  # noqa: F401 (jit_option_refusal: importable here, as before)
    TorchForOptions,
    compile_jit,
    jit_option_refusal,
    jit_torch_options,
    per_node_refusal,
)
from .exact import exact as exact_engine
from .fused_plan import build_program
from .fused_proposal import attach_proposal
from .novelty_plan import differentiated, novelty_refusal, plan_novelty
from .planning import (  # noqa: F401
    METHODS,
    best_method,
    best_method_without_rb,
    linear_gaussian_block,
    plan_slices,
    rao_blackwell_reason,
    slice0_configurations,
    stratified_allocation,
)
from .programs import SlicePrograms


class CompiledSMC:
    """A DBN compiled to a filter. ``run`` for sequences, ``init``/``step`` online.

    ``method`` says what actually runs: ``"bootstrap"``, ``"optimal"`` (``qmc`` tells SQMC
    from i.i.d.), ``"rao_blackwell"``, ``"proposal"`` (a user proposal or Pyro guide) or
    ``"exact_bank"`` (the exact Kalman bank, chosen when it is exact and no dearer than the filter).
    """

    def __init__(self, net: DBN, engine, method: str, device: str = "cpu", planning_ms: float = math.nan):
        self.net, self.engine, self.method, self.device = net, engine, method, device
        self.planning_ms = planning_ms     # wall time of the compile stage (analysis and kernel planning)
        self.reference_engine = None       # the per-node engine (``smc.py``) where the kernels run ``engine``
        self.log_priors = None             # static_log_priors(net), computed at the first run (a fixed net)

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
        """Filter whole sequences: ``{name: (T, ...) or (B, T, ...)}`` -> ``FilterResult``.

        Issues ``msp.DegeneracyWarning`` when the filter degenerated (``result.diagnostics``; see
        ``calibrate.check_run``).
        """
        from .calibrate import check_run

        result = self.engine.run(observations, progress=progress)
        check_run(self, observations, result)
        if not result.log_evidence_by_value:
            # The exact bank fills it exactly; a particle filter estimates it (inference/particle_evidence.py).
            from ..inference.particle_evidence import ParticleEvidence
            from .planning import static_log_priors

            # Planned once: the network is fixed at compile time, and the grid walk costs ~0.4 ms, 7% of a run.
            if self.log_priors is None:
                self.log_priors = static_log_priors(self.net)
            result.log_evidence_by_value = ParticleEvidence(result.marginals, result.log_evidence_increments,
                                                            self.log_priors, bool(result.injections))
        return result

    def release_buffers(self) -> int:
        """Free the memory the engine keeps between runs (the planned kernels' buffers of the last run, up to
        ``fused.REUSED_BUFFERS_MAX`` particles: 74-150 MB at 1,000 x 500); returns the bytes freed (0 where none is
        kept: the per-node engine, the exact bank). The next run makes its buffers again, same bits."""
        release = getattr(self.engine, "release_buffers", None)
        return 0 if release is None else release()

    def smooth(self, observations: dict, lag: int | None = None, progress: bool = False):
        """Smoothing marginals ``p(n_t | obs_0:T-1)`` by genealogy tracking (``inference/smoothing.py``); the
        exact bank (``method == "exact_bank"``) smooths exactly, by its Kalman/RTS smoother.

        ``lag=L`` gives fixed-lag smoothing ``p(n_t | obs_0:t+L)``. Same result type as ``run``.
        """
        from ..inference.smoothing import genealogy_smooth
        from .calibrate import check_run

        bank = getattr(self.engine, "bank", None)
        if bank is not None:   # the exact bank's own (Kalman/RTS) smoother; with a lag, on masked copies
            return bank.smooth(observations, lag=lag)
        result = genealogy_smooth(self.engine, observations, lag=lag, progress=progress, method="smc")
        check_run(self, observations, result)
        return result

    def __repr__(self) -> str:
        qmc = ", qmc=True" if getattr(self.engine, "qmc", False) else ""
        if self.method == "exact_bank":
            plan = getattr(getattr(self.engine, "bank", None), "plan", None)
            kind = "configurations on deterministic paths" if plan is not None and plan.deterministic else (
                "static configurations")
            return (f"CompiledSMC({self.net.name!r}, method='exact_bank': exact Kalman bank over "
                    f"{self.num_particles} {kind}, no sampling)")
        device = "" if self.device == "cpu" else f", device={self.device!r}"
        detector = getattr(self.engine, "novelty", None)
        novelty = "" if detector is None else f", novelty={type(detector).__name__}"
        # Which engine runs it: the planned kernels, or the per-node engine for what they do not cover.
        engine = ", per-node engine" if isinstance(self.engine, SMCEngine) else ""
        kernels = getattr(self.engine, "kernels", "torch")
        kernels = "" if kernels == "torch" else f", kernels={kernels!r}"
        runs = getattr(self.engine, "runs", None)   # kernels="numba" with Params being fitted: the torch kernels
        kernels += "" if runs is None else f" ({runs})"
        return (f"CompiledSMC({self.net.name!r}, method={self.method!r}, particles={self.num_particles}{qmc}"
                f"{novelty}{device}{kernels}{engine})")


class ExactBankEngine:
    """``msp.exact``'s Kalman bank behind the filter's interface (``run``, ``init``, ``step``).

    One "particle" per positive-prior configuration of the static (or deterministic) discrete latents,
    weighted by its exact posterior; nothing is sampled, so ``seed`` changes nothing.
    """

    novelty = None   # what callers read off a particle engine: no detector, no SQMC, never resampled
    qmc = False
    ess_threshold = 0.0

    def __init__(self, bank):
        self.bank = bank
        self.engine = getattr(bank, "engine", None)   # the bank's online filter, where it has one

    @property
    def num_particles(self) -> int:
        return int(self.bank.num_configs)

    @property
    def program(self):
        return self.engine.program

    def init(self, streams: int | None = None, seed: int | None = None):
        if hasattr(self.bank, "init"):
            return self.bank.init(streams)
        return self.engine.init(streams, seed)

    def step(self, state, frame: dict):
        return (self.bank if hasattr(self.bank, "step") else self.engine).step(state, frame)

    def run(self, observations: dict, progress: bool = False):
        result = self.bank.run(observations, progress=progress)
        result.method = "exact_bank"
        return result


def exact_bank_choice(net: DBN, particles: int):
    """The exact Kalman bank when it fits the default compile, else ``(None, reason)``.

    It fits when the discrete latents are static (``Persist``) or deterministic (one-hot transitions given
    discrete latents and discrete inputs: a clock, a switch a known input drives, ``bank_plan.deterministic_reason``),
    the real nodes are linear-Gaussian given them, and their positive-prior joint
    configurations number no more than ``particles``: the bank is then exact and runs
    no more filters than the particle filter has particles. A prior that reads a discrete input
    (``g_0`` given ``k_0``) counts the configurations positive under some value of it, the ones
    ``msp.exact``'s bank runs (``slice0_configurations(inputs=True)``).
    """
    structure = net.validate()
    discrete = [n for n in structure.latent if isinstance(net.nodes[n].space, Discrete)]
    if not discrete or not any(isinstance(net.nodes[n].space, Real) for n in structure.latent):
        return None, "no real latents to integrate (the bank is a bank of Kalman filters)"
    moving = [n for n in discrete if not net.nodes[n].static and deterministic_reason(net, n, discrete) is not None]
    if moving:
        return None, f"discrete node {moving[0]!r} changes over time ({net.nodes[moving[0]].cpd.family})"
    configs = slice0_configurations(net, inputs=True)
    count = next(iter(configs.values())).shape[0] if configs else 0
    if not configs or set(configs) != set(discrete):
        return None, "some discrete latent cannot be enumerated in slice 0"
    if count > particles:
        return None, f"{count} positive-prior configurations exceed the {particles} particles"
    try:
        bank = exact_engine(net)
    except ModelError as error:
        return None, str(error)
    if getattr(bank, "method", None) != "kalman_bank":
        return None, f"msp.exact runs {getattr(bank, 'method', '?')}, not a Kalman bank"
    return bank, None


def choose_method(net: DBN, proposal, rao_blackwellize) -> str:
    """The particle method: what ``proposal`` and ``rao_blackwellize`` ask for, or the best the model admits."""
    if rao_blackwellize:
        return "rao_blackwell"
    if proposal is None:
        return best_method(net) if rao_blackwellize is None else best_method_without_rb(net)
    if proposal in ("bootstrap", "optimal"):
        if proposal == "optimal" and not any(isinstance(net.nodes[n].space, Real) for n in net.validate().latent):
            return "bootstrap"   # no real latents: the optimal proposal has nothing to propose
        return proposal
    if callable(proposal) or (hasattr(proposal, "init") and hasattr(proposal, "step")):
        return "proposal"
    raise ModelError(f"unknown proposal {proposal!r}; choose 'bootstrap', 'optimal', a callable "
                     f"(see inference/proposals.py) or a Pyro guide with init/step")


def compile(net: DBN, particles: int = 500, seed: int = 0, proposal: str | None = None,
            resampling=None, ess_threshold: float | None = None, novelty=None,
            rao_blackwellize: bool | None = None, on_collapse: str = "raise", allocation: str = "stratified",
            preserve: str | None = None, preserve_threshold: float = 1e-4, dtype=torch.float32,
            backend: str | None = None, qmc: bool | None = None, device="cpu", kernels: str = "torch") -> CompiledSMC:
    """Compile ``net`` into a vectorised filter.

    Parameters
    ----------
    particles : number of particles ``P`` per stream.
    seed : seed of the filter's own ``torch.Generator`` (same seed, same bits).
    proposal : ``"bootstrap"``, ``"optimal"``, ``None`` for the best the model admits, a callable
        ``(t, previous, frame, generator) -> {name: (value, log_q)}`` or a Pyro guide with
        ``init``/``step`` (``inference/proposals.py``); the engine weights by ``p / q``.
        Left unset with static discrete latents, no novelty detector and ``rao_blackwellize``
        unset, the exact Kalman bank runs when its configurations number at most ``particles``
        (``method == "exact_bank"``).
    resampling : ``"systematic"`` (``None``: the default), ``"stratified"``, ``"multinomial"``, ``"residual"``
        or a callable.
    ess_threshold : resample a stream when its ESS falls below ``ess_threshold * particles``
        (``None``: 0.5, or 1.0 -- every step, as SQMC does -- when ``qmc`` is on).
    novelty : a novelty detector with rejuvenation (``msp.inference.KLNovelty()``), or ``None``.
    rao_blackwellize : integrate the linear-Gaussian block out (``None``: when admissible and
        ``proposal`` is unset); ``True`` keeps the Rao-Blackwellised particle filter even where the
        exact bank would fit.
    on_collapse : ``"raise"`` (``InferenceError`` naming the frame) or ``"continue"`` (``-inf`` evidence).
    allocation : ``"stratified"`` spreads the slice-0 particles evenly over the joint values of the
        discrete latents (weighted by their prior; see ``programs.Allocation``) when there are at least
        as many particles as values; ``"prior"`` samples them from the prior (the paper's filter).
    preserve : name of a discrete latent (e.g. ``"i"``) whose values keep at least one particle through
        resampling while their posterior mass exceeds ``preserve_threshold``
        (``inference.resampling.preserving``); ``None`` resamples with ``resampling`` alone.
    qmc : sequential quasi-Monte Carlo (Gerber & Chopin 2015; ``inference/qmc.py``): particles in
        Hilbert order, resampled and moved with one randomised Sobol point set per stream and frame (the
        optimal proposal's block draw; the bootstrap and Rao-Blackwellised kernels' uniforms and normals).
        ``None``: on for the optimal proposal when ``resampling`` and ``preserve`` are
        unset, off otherwise; ``True`` with an explicit ``resampling`` or ``preserve`` is an error.
    backend : ``None`` or ``"fused"`` (accepted for compatibility; changes nothing): every method runs on
        kernels planned at compile time where the model admits them (docs/engine.md lists where it does not).
        ``"generic"`` is deprecated (a ``DeprecationWarning``): it runs ``compile_reference``.
    device : ``"cpu"`` (default) or ``"cuda"``: where the engine's tensors live.
    kernels : ``"torch"`` (default) or ``"numba"``: the bootstrap or Rao-Blackwellised filter's frames as compiled
        numba passes
        (``inference/jit/``; opt-in, ``pip install motorsim-ppl[jit]``; the first compile ever takes seconds,
        later processes load the cache); what they do not cover is a ``ModelError`` naming the fix. With CPD
        parameters that require gradients (the gradient replay reads their records), or with ``novelty`` (but
        the bootstrap's ``KLNovelty()``, which runs between numba frames), ``preserve``, ``qmc=True`` or a
        ``resampling`` other than systematic (which a numba pass has no place for), the torch planned kernels run
        instead, ``repr`` says so and why, with the bits of ``kernels="torch"``.
    """
    started = time.perf_counter()
    if not isinstance(net, DBN):
        raise ModelError(f"compile() needs an msp.DBN, got {type(net).__name__}")
    if not isinstance(particles, int) or isinstance(particles, bool) or particles < 1:
        raise ModelError(f"particles must be a positive integer, got {particles!r}")
    if on_collapse not in ("raise", "continue"):
        raise ModelError(f"on_collapse must be 'raise' or 'continue', got {on_collapse!r}")
    if backend not in (None, "generic", "fused"):
        raise ModelError(f"backend={backend!r} is not an option: every method runs on one engine; drop the "
                         f"argument ('fused' is accepted and changes nothing)")
    if backend == "generic":
        warnings.warn("compile(backend='generic') is deprecated: every method runs on the planned kernels; the "
                      "per-node reference engine they are tested against is msp.compile_reference(net, ...)",
                      DeprecationWarning, stacklevel=2)
    per_node = backend == "generic" or _PER_NODE.get()
    if per_node and kernels != "torch":
        raise ModelError(f"kernels={kernels!r} runs the planned engine; the per-node reference engine "
                         f"(msp.compile_reference, backend='generic') has torch kernels only: drop kernels=")
    if allocation not in ("stratified", "prior"):
        raise ModelError(f"allocation must be 'stratified' or 'prior', got {allocation!r}")
    device = resolve_device(device)
    check_dtype(dtype)
    check_kernels(kernels)
    net.validate()
    refusal = gradient_device_refusal(net, device)
    if refusal is not None:
        raise ModelError(refusal)
    torch_for = ()   # kernels="numba" with options only the torch kernels run (``compile_jit.TorchForOptions``)
    if kernels == "numba" and not per_node:
        method = choose_method(net, proposal, rao_blackwellize)
        jit_options = dict(resampling=resampling, ess_threshold=ess_threshold, novelty=novelty,
                           on_collapse=on_collapse, allocation=allocation, preserve=preserve, dtype=dtype,
                           backend=backend, qmc=qmc, device=device)
        torch_for = jit_torch_options(jit_options)
        if not torch_for:
            engine = compile_jit(net, particles, seed, method, jit_options)
            return CompiledSMC(net, engine, method, planning_ms=elapsed_ms(started))
        if len(torch_for) == 1 and novelty is not None and method == "bootstrap":   # the planned KLNovelty runs there
            spread = stratified_allocation(net, particles) if allocation == "stratified" else None
            slices = plan_slices(net, method, dtype=dtype, allocation=spread)
            novelty.binding(slices)   # bad node names: an error, as on the torch kernels
            engine = compile_jit(net, particles, seed, method, jit_options, slices=slices)
            if engine is not None:
                return CompiledSMC(net, engine, method, planning_ms=elapsed_ms(started))
        refusal = method_refusal(method) or jit_option_refusal(jit_options)   # with these options too
        if refusal is not None:
            raise ModelError(refusal)
        require_numba()   # what was asked needs it, as the fallback for fitted Params does (or says how to install)
    defaults = (proposal is None and novelty is None and rao_blackwellize is None and resampling is None
                and preserve is None and qmc is None and ess_threshold is None and allocation == "stratified")
    if defaults and not per_node:
        bank, _ = exact_bank_choice(net, particles)
        if bank is not None:
            if device != "cpu":
                raise ModelError(f"device={device!r}: the exact bank runs on the CPU; pass rao_blackwellize=True "
                                 f"for the Rao-Blackwellised particle filter on {device}")
            return CompiledSMC(net, ExactBankEngine(bank), "exact_bank", planning_ms=elapsed_ms(started))
    method = choose_method(net, proposal, rao_blackwellize)
    spread = stratified_allocation(net, particles) if allocation == "stratified" else None
    user_proposal = None
    if method == "proposal":
        user_proposal = proposal if not hasattr(proposal, "step") else PyroGuide(proposal)
        if isinstance(user_proposal, PyroGuide) or hasattr(user_proposal, "num_particles"):
            # At t = 0 ``previous`` is empty, so a proposal learns P from this attribute (issue 17).
            user_proposal.num_particles = particles
    program = plan_slices(net, "bootstrap" if method == "proposal" else method, dtype=dtype, allocation=spread,
                          proposal=user_proposal)
    if preserve is not None and preserve not in program.discrete_cards:
        raise ModelError(f"preserve={preserve!r} must name a discrete latent node; discrete latents: "
                         f"{sorted(program.discrete_cards)}")
    options = dict(novelty=novelty, preserve=preserve, resampling=resampling, qmc=qmc, on_collapse=on_collapse,
                   dtype=dtype, device=device)
    kernels = novelty_kernels = None
    if novelty is not None:
        novelty.binding(program)   # bad node names are an error on either engine, named at compile time
    if method == "proposal" and device != "cpu":
        raise ModelError(f"device={device!r}: a user proposal draws from the filter's generator as a CPU tensor "
                         f"(torch.randn(..., generator=generator)); compile it with device='cpu'")
    if not per_node and kernel_refusal(net, method, options) is None:
        kernels = planned_kernels(net, particles, spread, dtype, method, device, user_proposal)
        if kernels is not None and novelty is not None:
            novelty_kernels = plan_novelty(net, novelty, program, kernels, device)
            if kernels.gradient:   # the replay writes the planned injection again, or calls a detector's hooks again
                novelty_kernels = differentiated(novelty_kernels, kernels)
    elif method == "optimal":   # the planned block's check that holds for both engines, without planning the block
        check_observation_noise(net)
    qmc = _use_qmc(qmc, method, resampling, preserve)
    if device != "cpu" and kernels is None:
        raise ModelError(f"device={device!r}: method {method!r} with these options runs on the CPU engine only")
    reference = SMCEngine(program, particles, resampling=resampling or "systematic",
                          ess_threshold=resolve_ess_threshold(ess_threshold, qmc), on_collapse=on_collapse,
                          novelty=novelty, seed=seed, preserve=preserve, preserve_threshold=float(preserve_threshold),
                          qmc=qmc)
    if kernels is None:
        if torch_for:
            raise ModelError(per_node_refusal(torch_for))
        return CompiledSMC(net, reference, method, device=device, planning_ms=elapsed_ms(started))
    # (kernels="numba" with torch-only options: the same engine, named for what was asked and why it runs here)
    engine_type = partial(TorchForOptions, asked=torch_for) if torch_for else FusedEngine
    engine = engine_type(kernels, particles, resolve_ess_threshold(ess_threshold, qmc), seed, qmc=qmc,
                         novelty=novelty_kernels, resampling=resampling, on_collapse=on_collapse, preserve=preserve,
                         preserve_threshold=float(preserve_threshold))
    compiled = CompiledSMC(net, engine, method, device=device, planning_ms=elapsed_ms(started))
    compiled.reference_engine = reference
    return compiled


_PER_NODE = contextvars.ContextVar("per_node", default=False)   # set by compile_reference for its compile


def compile_reference(net: DBN, particles: int = 500, seed: int = 0, **options) -> CompiledSMC:
    """``net`` on the per-node reference engine: what ``compile(net, **options)`` computes, another way.

    ``inference/smc.py`` drives ``programs.SlicePrograms``: each node's CPD samples and scores on ``(B, P, *E)``
    particles, node by node, with ``inference/resampling.py``'s schemes. It is slower than the planned kernels and
    written independently of them, so tests hold the kernels to it where no exact answer exists; the method is
    chosen as ``compile`` chooses it, but a particle filter always runs (never the exact bank). Same options as
    ``compile`` but ``backend`` and ``kernels``; same result types.
    """
    refused = sorted({"backend", "kernels"} & set(options))
    if refused:
        raise ModelError(f"compile_reference() takes compile()'s options but {refused}: it is the per-node engine")
    token = _PER_NODE.set(True)
    try:
        return compile(net, particles, seed, **options)
    finally:
        _PER_NODE.reset(token)


def kernel_refusal(net: DBN, method: str, options: dict) -> str | None:
    """Why ``method`` with ``options`` cannot run on planned kernels (``None`` when it can).

    The kernels cover the bootstrap, optimal and Rao-Blackwellised filters over Table/Persist/Sticky/
    Gaussian/LinearGaussian/Attractor/Kinematic nodes with any noise (diagonal, full, zero), input nodes
    (read at [t] by a block), any resampling scheme of ``inference/resampling.py``, ``preserve``, SQMC, novelty
    detectors (``novelty_plan.novelty_refusal``), float32 or float64 values (``check_dtype`` refuses any other, on
    both engines) and either ``on_collapse``; anything
    else runs on the per-node engine (``smc.py``). docs/engine.md tabulates every condition that falls back, and
    where it is decided.
    """
    if method not in ("bootstrap", "optimal", "rao_blackwell", "proposal"):
        return f"method {method!r}"
    kernels = "bootstrap" if method == "proposal" else method   # a user proposal runs on the bootstrap kernels
    # (Params that require gradients with a detector run planned too: ``novelty_plan.differentiated`` lays the
    # blocks out so that the replay of a differentiated run, ``inference/fused_gradient.py``, writes its injections
    # again.)
    if options["novelty"] is not None and novelty_refusal(options["novelty"], kernels) is not None:
        return "options ['novelty']"
    try:
        refuse_for_fused(net, kernels)
    except ModelError as error:
        return str(error)
    return None


def planned_kernels(net: DBN, particles: int, spread, dtype, method: str, device: str = "cpu", proposal=None):
    """The ``FusedProgram`` of ``net`` on ``device``, or ``None`` when a node's family or wiring has no kernel.

    ``method="proposal"``: the bootstrap kernels with ``proposal`` (a callable, or a ``PyroGuide``) planned in
    (``fused_proposal.attach_proposal``).
    """
    try:
        if method != "proposal":
            return build_program(net, particles, spread, dtype, method=method, device=device)
        program = build_program(net, particles, spread, dtype, method="bootstrap", device=device, propose=True)
        with torch.device(device):
            return attach_proposal(net, program, proposal, () if spread is None else tuple(spread.values))
    except SingularObservation:
        raise   # an error on both engines (the per-node engine's optimal proposal weighs by the same delta)
    except ModelError:
        return None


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


__all__ = ["CPD", "CompiledSMC", "ExactBankEngine", "METHODS", "best_method", "choose_method", "compile",
           "exact_bank_choice", "plan_slices", "resolve_device"]
