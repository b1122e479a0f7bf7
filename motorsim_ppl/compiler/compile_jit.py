"""``compile(..., kernels="numba")``: the numba engines (``inference/jit/``) and what they refuse, by name.

The same planned program as the torch kernels (``fused_plan.build_program``) with its numeric plan
(``jit_plan.build_jit_program``; the Rao-Blackwellised kernel reads the program itself). What the numba kernels do
not cover -- options (``jit_option_refusal``), methods (``inference/jit.method_refusal``), observed nodes read by
another node -- is a ``ModelError`` that says to compile with ``kernels="torch"``.

Params being fitted (``program.gradient``): every run of such a compile is differentiated, and the replay that
differentiates it (``inference/fused_gradient.py``, ``compiler/fused_replay.py``) reads records -- each frame's
normals, discrete draws before resampling, block configurations, ancestors -- that the torch kernels make and a numba
pass, which resamples inside the same call, does not keep. So such a compile runs the torch planned kernels on the
same plan (``TorchForGradients``, a ``FusedEngine``; ``repr`` says so): the same estimator, the same bits, as
``kernels="torch"`` at that seed. numba's kernels run compiles whose Params do not require gradients.
"""
from __future__ import annotations

from ..errors import ModelError
from ..graph.dbn import DBN
from ..inference.fused import FusedEngine
from ..inference.jit import engine_class, method_refusal
from .compile_checks import refuse_for_fused, resolve_ess_threshold
from .fused_plan import build_program
from .jit_plan import build_jit_program
from .planning import stratified_allocation


def compile_jit(net: DBN, particles: int, seed: int, method: str, options: dict):
    """``compile(..., kernels="numba")``'s engine: the planned program and its numeric plan (``jit_plan.py``) on the
    numba engine of ``method`` (``inference/jit/``), or ``ModelError`` naming what the numba kernels do not cover.
    ``options``: ``compile``'s (``jit_option_refusal`` names those the kernels lack)."""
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
    if program.gradient:   # the replay reads the torch kernels' records (module docstring)
        return TorchForGradients(program, particles, ess_threshold, seed, on_collapse=options["on_collapse"])
    fed_back = program.first.fed_back + program.step.fed_back
    if fed_back:
        raise ModelError(f"kernels='numba': node {fed_back[0]!r} is observed and read by another node, which only the "
                         f"torch kernels plan (compiler/fused_observed.py); compile with kernels='torch'")
    # The Rao-Blackwellised kernel reads the planned program itself (its block, flat CDFs and strides).
    jit = program if method == "rao_blackwell" else build_jit_program(net, program, particles, spread)
    return engine_type(jit, particles, ess_threshold, seed, on_collapse=options["on_collapse"])


class TorchForGradients(FusedEngine):
    """``kernels="numba"`` with Params being fitted: the torch planned kernels on the same plan, since the replay
    that differentiates every run of this compile reads the records they make (module docstring). Its runs are
    those of ``kernels="torch"`` at the same seed, bit for bit."""

    kernels = "numba"   # what was asked (``repr``); ``runs`` says what runs
    runs = "torch kernels: Params being fitted, the differentiated run replays the torch kernels' records"


def jit_option_refusal(options: dict) -> str | None:
    """Why these ``compile`` options cannot run on the numba kernels (``None`` when they can)."""
    unset = {"novelty": None, "preserve": None, "qmc": None, "backend": None}
    asked = [name for name, default in unset.items() if options[name] not in (default, False)
             and not (name == "backend" and options[name] == "fused")]
    if options["resampling"] not in (None, "systematic"):
        asked.append(f"resampling={options['resampling']!r}")
    if asked:
        return (f"kernels='numba' runs its filters with systematic resampling; it does not cover "
                f"{', '.join(asked)}: compile with kernels='torch'")
    if options["device"] != "cpu":
        return (f"kernels='numba' runs on the CPU; device={options['device']!r} runs with kernels='torch' (the "
                f"planned torch kernels run there)")
    return None


__all__ = ["TorchForGradients", "compile_jit", "jit_option_refusal"]
