"""``compile(..., kernels="numba")``: the numba engines (``inference/jit/``) and what they refuse, by name.

The same planned program as the torch kernels (``fused_plan.build_program``) with its numeric plan
(``jit_plan.build_jit_program``; the Rao-Blackwellised kernel reads the program itself). What the numba kernels do
not cover -- options (``jit_option_refusal``), methods (``inference/jit.method_refusal``), observed nodes read by
another node, Params being fitted -- is a ``ModelError`` that says to compile with ``kernels="torch"``.
"""
from __future__ import annotations

from ..errors import ModelError
from ..graph.dbn import DBN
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
    fed_back = program.first.fed_back + program.step.fed_back
    if fed_back:
        raise ModelError(f"kernels='numba': node {fed_back[0]!r} is observed and read by another node, which only the "
                         f"torch kernels plan (compiler/fused_observed.py); compile with kernels='torch'")
    if program.gradient:
        raise ModelError("kernels='numba' does not differentiate the evidence (Params being fitted): compile with "
                         "kernels='torch', whose bootstrap, optimal and Rao-Blackwellised filters replay a run with "
                         "gradients")
    # The Rao-Blackwellised kernel reads the planned program itself (its block, flat CDFs and strides).
    jit = program if method == "rao_blackwell" else build_jit_program(net, program, particles, spread)
    engine = engine_type(jit, particles, resolve_ess_threshold(options["ess_threshold"], False), seed,
                         on_collapse=options["on_collapse"])
    return engine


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


__all__ = ["compile_jit", "jit_option_refusal"]
