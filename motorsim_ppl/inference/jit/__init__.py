"""Opt-in compiled kernels (``msp.compile(..., kernels="numba")``): the planned engine's frames as numba passes.

Importing numba costs about a second, and the default path (``kernels="torch"``) must start in less, so
nothing here imports it at module level: ``engine_class(method)`` imports the method's module
(``bootstrap.py``; ``rao_blackwell.py``) the first time a compile asks for it, and turns a missing numba
into a ``ModelError`` naming the extra to install. ``common.py`` holds what every method's kernels share
(normalisation, systematic resampling, discrete CDF sampling, summaries); ``plan.py`` the numeric plan the
compile stage hands over (graph-free, NumPy arrays only).
"""
from __future__ import annotations

import importlib

from ...errors import ModelError

KERNELS = ("torch", "numba")
# method -> module of this package whose ``ENGINE`` runs it
MODULES = {"bootstrap": "bootstrap", "rao_blackwell": "rao_blackwell"}


def check_kernels(kernels) -> str:
    """``kernels`` if it is an option, else ``ModelError`` listing them."""
    if kernels not in KERNELS:
        raise ModelError(f"kernels={kernels!r} is not an option; choose 'torch' (the default) or 'numba' "
                         f"(compiled kernels, pip install motorsim-ppl[jit])")
    return kernels


def method_refusal(method: str) -> str | None:
    """Why ``kernels="numba"`` cannot run ``method`` (``None`` when it can)."""
    if method in MODULES:
        return None
    covered = ", ".join(repr(m) for m in MODULES)
    return (f"kernels='numba' runs the {covered} method(s), not {method!r}: pass proposal='bootstrap' "
            f"for the compiled bootstrap filter, or kernels='torch' for {method!r}")


def require_numba():
    """The ``numba`` module, or ``ModelError`` saying how to install it (imported here, on first use only)."""
    try:
        import numba
    except ImportError as error:
        raise ModelError("kernels='numba' needs numba, which is not installed: pip install motorsim-ppl[jit] "
                         "(or compile with kernels='torch')") from error
    return numba


def engine_class(method: str):
    """The engine class running ``method`` on numba kernels (imports numba and the method's module)."""
    refusal = method_refusal(method)
    if refusal is not None:
        raise ModelError(refusal)
    require_numba()
    return importlib.import_module(f".{MODULES[method]}", __name__).ENGINE


__all__ = ["KERNELS", "MODULES", "check_kernels", "engine_class", "method_refusal", "require_numba"]
