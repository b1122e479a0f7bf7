"""``compile(..., kernels="numba")``: the numba engines (``inference/jit/``) and what they refuse, by name.

The same planned program as the torch kernels (``fused_plan.build_program``) with its numeric plan
(``jit_plan.build_jit_program``; the Rao-Blackwellised kernel reads the program itself). What the numba kernels do
not cover -- a device other than the CPU (``jit_option_refusal``), methods (``inference/jit.method_refusal``),
observed nodes read by another node -- is a ``ModelError`` that says to compile with ``kernels="torch"``.

Params being fitted (``program.gradient``): every run of such a compile is differentiated, and the replay that
differentiates it (``inference/fused_gradient.py``, ``compiler/fused_replay.py``) reads records -- each frame's
normals, discrete draws before resampling, block configurations, ancestors -- that the torch kernels make and a numba
pass, which resamples inside the same call, does not keep. So such a compile runs the torch planned kernels on the
same plan (``TorchForGradients``, a ``FusedEngine``; ``repr`` says so): the same estimator, the same bits, as
``kernels="torch"`` at that seed. numba's kernels run compiles whose Params do not require gradients.

The planned ``KLNovelty`` score on the bootstrap runs between numba frames (``JitBootstrap.detect_then_resample``).
Options the numba passes do not run (``jit_torch_options``: ``novelty=`` otherwise, ``preserve=``, ``qmc=True``,
resampling other than systematic): a numba pass runs a stream's frame from propagation through systematic
resampling in one call, with no place for another scheme, preserving offspring or Sobol points (nor, written as the
torch kernels' hooks or under Rao-Blackwellisation, for a detector's injection before resampling).
``compile`` then plans those options on the torch kernels as ``kernels="torch"`` would (``TorchForOptions``, a
``FusedEngine``; ``repr`` names the options): the same bits at that seed. Neither fallback warns: each runs the
estimator asked for, at the torch kernels' speed, and ``repr`` says which kernels run (a warning would fire in
every fit or sweep that compiles in a loop).
"""
from __future__ import annotations

from ..errors import ModelError
from ..graph.dbn import DBN
from ..inference.fused import FusedEngine
from ..inference.jit import engine_class, method_refusal
from .compile_checks import refuse_for_fused, resolve_ess_threshold
from .fused_plan import build_program
from .jit_plan import build_jit_program
from .novelty_plan import plan_novelty
from .planning import stratified_allocation


def compile_jit(net: DBN, particles: int, seed: int, method: str, options: dict, slices=None):
    """``compile(..., kernels="numba")``'s engine: the planned program and its numeric plan (``jit_plan.py``) on the
    numba engine of ``method`` (``inference/jit/``), or ``ModelError`` naming what the numba kernels do not cover.
    ``options``: ``compile``'s (``jit_option_refusal`` names those the kernels lack).

    With ``options["novelty"]`` (the bootstrap; ``slices``, the per-node programs its binding read): the planned
    ``KLNovelty`` score between the numba bootstrap's frames (``JitBootstrap.detect_then_resample``), or ``None``
    where the numba kernels do not run that compile (a detector with its own score or hooks, Params being fitted,
    whatever they refuse): ``compile`` then runs the torch kernels (``TorchForOptions``)."""
    detector = options["novelty"]
    try:
        return _numba_engine(net, particles, seed, method, options, detector, slices)
    except ModelError:
        if detector is None:
            raise
        return None


def _numba_engine(net: DBN, particles: int, seed: int, method: str, options: dict, detector, slices):
    refusal = method_refusal(method) or jit_option_refusal(options)
    if refusal is not None:
        raise ModelError(refusal)
    engine_type = engine_class(method)   # imports numba (or says how to install it)
    try:
        refuse_for_fused(net, method)
    except ModelError as error:
        raise ModelError(f"kernels='numba': {error}; compile with kernels='torch'") from None
    spread = stratified_allocation(net, particles) if options["allocation"] == "stratified" else None
    try:
        program = build_program(net, particles, spread, options["dtype"], method=method)
    except ModelError as error:
        raise ModelError(f"kernels='numba': {error}; compile with kernels='torch'") from None
    ess_threshold = resolve_ess_threshold(options["ess_threshold"], False)
    if program.gradient and detector is not None:
        return None   # the torch kernels' replay of a detector's injections
    if program.gradient:   # the replay reads the torch kernels' records (module docstring)
        return TorchForGradients(program, particles, ess_threshold, seed, on_collapse=options["on_collapse"])
    fed_back = program.first.fed_back + program.step.fed_back
    if fed_back:
        raise ModelError(f"kernels='numba': node {fed_back[0]!r} is observed and read by another node, which only the "
                         f"torch kernels plan (compiler/fused_observed.py); compile with kernels='torch'")
    if program.method != method:   # a discrete chain: nothing to integrate, the bootstrap's kernels (plan_program)
        engine_type = engine_class(program.method)
    novelty = None
    if detector is not None:
        novelty = plan_novelty(net, detector, slices, program)
        if program.method != "bootstrap" or not novelty.fast or novelty.hooks:
            return None
    # The Rao-Blackwellised kernel reads the planned program itself (its block, flat CDFs and strides).
    jit = program if program.method == "rao_blackwell" else build_jit_program(net, program, particles, spread)
    if novelty is not None:
        return engine_type(jit, particles, ess_threshold, seed, on_collapse=options["on_collapse"], novelty=novelty)
    return engine_type(jit, particles, ess_threshold, seed, on_collapse=options["on_collapse"])


class TorchForGradients(FusedEngine):
    """``kernels="numba"`` with Params being fitted: the torch planned kernels on the same plan, since the replay
    that differentiates every run of this compile reads the records they make (module docstring). Its runs are
    those of ``kernels="torch"`` at the same seed, bit for bit."""

    kernels = "numba"   # what was asked (``repr``); ``runs`` says what runs
    runs = "torch kernels: Params being fitted, the differentiated run replays the torch kernels' records"


class TorchForOptions(FusedEngine):
    """``kernels="numba"`` with options the numba passes do not run (``jit_torch_options``): the torch planned
    kernels with those options, planned by ``compile`` as for ``kernels="torch"`` (module docstring). Its runs are
    those of ``kernels="torch"`` at the same seed, bit for bit."""

    kernels = "numba"   # what was asked (``repr``); ``runs`` says what runs and which options sent it there

    def __init__(self, *args, asked: tuple[str, ...], **kwargs):
        super().__init__(*args, **kwargs)
        self.asked = tuple(asked)
        self.runs = f"torch kernels: the numba passes do not run {', '.join(self.asked)}"


def jit_torch_options(options: dict) -> tuple[str, ...]:
    """The ``compile`` options that the numba passes do not run, as ``repr`` names them (``()`` when none):
    ``compile`` plans them on the torch kernels (``TorchForOptions``)."""
    asked = []
    if options["novelty"] is not None:
        asked.append(f"novelty={type(options['novelty']).__name__}")
    if options["preserve"] is not None:
        asked.append(f"preserve={options['preserve']!r}")
    if options["qmc"]:
        asked.append("qmc=True")
    if options["resampling"] not in (None, "systematic"):
        scheme = options["resampling"]
        asked.append(f"resampling={scheme if isinstance(scheme, str) else getattr(scheme, '__name__', 'callable')!r}")
    return tuple(asked)


def jit_option_refusal(options: dict) -> str | None:
    """Why these ``compile`` options cannot run with ``kernels="numba"`` at all (``None`` when they can): the
    options the numba passes lack run on the torch kernels (``jit_torch_options``); a device other than the CPU
    does not."""
    if options["device"] != "cpu":
        return (f"kernels='numba' runs on the CPU; device={options['device']!r} runs with kernels='torch' (the "
                f"planned torch kernels run there)")
    return None


def per_node_refusal(asked: tuple[str, ...]) -> str:
    """``kernels="numba"`` with the torch-only options ``asked`` where the torch kernels do not plan them either:
    the per-node engine would run, which is not what ``kernels=`` asks for, so the compile says so."""
    return (f"kernels='numba' with {', '.join(asked)}: the planned kernels do not run this model with these options "
            f"(only the per-node engine does, docs/engine.md); compile with kernels='torch'")


__all__ = ["TorchForGradients", "TorchForOptions", "compile_jit", "jit_option_refusal", "jit_torch_options",
           "per_node_refusal"]
