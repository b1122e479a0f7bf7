"""The checks every compile makes of its options and of the network, shared by ``compile`` and ``compile_jit``.

``resolve_device`` and ``check_dtype`` read the options; ``gradient_device_refusal`` and ``refuse_for_fused`` what
the network's Params being fitted allow; ``resolve_ess_threshold`` and ``elapsed_ms`` the two numbers every engine
is built with. (``compiler/compile.py`` imports them, so each stays importable there.)
"""
from __future__ import annotations

import time

import torch

from ..errors import ModelError
from ..graph.dbn import DBN
from .fused_replay import needs_gradients


def resolve_device(device) -> str:
    """``"cpu"``, or a CUDA device torch can see; ``ModelError`` naming what is available otherwise."""
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ModelError(f"device={device!r} is not a torch device name; use 'cpu' or 'cuda'") from error
    if resolved.type == "cpu":
        return "cpu"
    if resolved.type != "cuda":
        raise ModelError(f"device={device!r}: only 'cpu' and 'cuda' are supported")
    if not torch.cuda.is_available():
        raise ModelError(f"device={device!r}: torch sees no CUDA device on this machine (torch "
                         f"{torch.__version__}, CUDA build: {torch.version.cuda}); use device='cpu'")
    index = 0 if resolved.index is None else resolved.index
    if index >= torch.cuda.device_count():
        raise ModelError(f"device={device!r}: torch sees {torch.cuda.device_count()} CUDA device(s)")
    return f"cuda:{index}"


def gradient_device_refusal(net: DBN, device: str) -> str | None:
    """Why ``net`` cannot be compiled on ``device`` (a resolved name) with Params being fitted, or ``None``.

    A run whose parameters require gradients is replayed with them (``compiler/fused_replay.py``,
    ``inference/fused_gradient.py``), and the replay builds its tensors on the CPU: on a GPU it would fail inside
    torch (tensors on two devices), so the compile stage refuses it by name.
    """
    if device == "cpu":
        return None
    fitted = [name for name, node in net.nodes.items() if needs_gradients(node)]
    if not fitted:
        return None
    return (f"device={device!r}: node {fitted[0]!r} has parameters that require gradients (msp.fit(engine='smc')), "
            f"and the replay that differentiates a run builds its tensors on the CPU; compile with device='cpu'")


def check_dtype(dtype) -> None:
    """``ModelError`` unless ``dtype`` is float32 or float64, on every engine.

    Half precision (float16, bfloat16) rounds a state's small increments away: a random walk at 100 with steps
    of 0.01 moves in float16 by 0 or 0.0625 (its spacing there), so the filter tracks another model and its
    evidence is off by nats, not Monte Carlo error. No kernel is written for it, and none should be.
    """
    if dtype not in (torch.float32, torch.float64):
        raise ModelError(f"dtype={dtype}: particles are float32 (the default) or float64; half precision "
                         f"(float16, bfloat16) rounds a state's small increments away (x + dt u), so the filter "
                         f"would be silently wrong; use dtype=torch.float32 (the evidence is float64 either way)")


def elapsed_ms(started: float) -> float:
    """Milliseconds of wall time since ``started`` (``time.perf_counter()``): a compile's ``planning_ms``."""
    return 1e3 * (time.perf_counter() - started)


def refuse_for_fused(net: DBN, method: str = "bootstrap") -> None:
    """What the planned kernels lack, named: gradients but with the bootstrap, optimal or Rao-Blackwellised
    kernels (``inference/fused_gradient.py`` replays those runs). (Full-covariance and zero noise, mode-indexed
    weights, inputs read at ``[t-1]`` and static real nodes: the kernels take them; with the optimal proposal,
    ``block_plan.plan_block`` refuses a singular observation on both engines.)
    """
    for name, node in net.nodes.items():
        if needs_gradients(node) and method not in ("bootstrap", "optimal", "rao_blackwell"):
            raise ModelError(f"node {name!r} has parameters that require gradients (msp.fit(engine='smc')): the "
                             f"planned kernels differentiate the bootstrap, optimal and Rao-Blackwellised filters (a "
                             f"replay of the run); the per-node engine differentiates {method!r}")


def resolve_ess_threshold(ess_threshold, qmc: bool) -> float:
    """``compile(ess_threshold=...)``: ``None`` is 0.5, or 1.0 (every step, as SQMC does) with ``qmc``."""
    if ess_threshold is None:
        return 1.0 if qmc else 0.5
    if not 0.0 <= float(ess_threshold) <= 1.0:
        raise ModelError(f"ess_threshold must lie in [0, 1], got {ess_threshold!r}")
    return float(ess_threshold)


__all__ = ["check_dtype", "elapsed_ms", "gradient_device_refusal", "refuse_for_fused", "resolve_device",
           "resolve_ess_threshold"]
