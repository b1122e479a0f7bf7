"""Strict JSON (RFC 8259) for every file the experiments write: ``NaN`` and infinities become ``null``.

Python's ``json`` writes ``NaN``/``Infinity`` by default, which jq, browsers and
``json.loads(..., parse_constant=...)`` reject. ``dumps`` turns every non-finite
float (also inside numpy arrays and torch tensors) into ``None`` and then writes
with ``allow_nan=False``, so a stray value fails loudly here instead of in a reader.

>>> dumps({"a": float("nan"), "b": [1.0, float("inf")]})
'{"a": null, "b": [1.0, null]}'
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def finite(value):
    """``value`` with every non-finite float replaced by ``None`` (dicts, lists, tuples, numpy, torch)."""
    if isinstance(value, dict):
        return {str(k) if not isinstance(k, str) else k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if hasattr(value, "detach") and hasattr(value, "tolist"):   # a torch tensor, without importing torch here
        return finite(value.detach().cpu().tolist())
    if isinstance(value, np.ndarray):
        return finite(value.tolist())
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        value = value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def dumps(value, **kwargs) -> str:
    """``json.dumps`` of ``finite(value)`` with ``allow_nan=False``."""
    return json.dumps(finite(value), allow_nan=False, **kwargs)


def write(path, value, indent: int | None = 1) -> Path:
    """Write ``value`` as strict JSON to ``path``; returns the path."""
    path = Path(path)
    path.write_text(dumps(value, indent=indent))
    return path


def strict_loads(text: str):
    """``json.loads`` that refuses ``NaN``/``Infinity`` (the check the tests run on every file)."""
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant!r}")

    return json.loads(text, parse_constant=refuse)


__all__ = ["dumps", "finite", "strict_loads", "write"]
