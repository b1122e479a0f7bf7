"""Experiments on top of the library: the demo, exact-vs-SMC comparisons, the paper reproduction, sweeps."""
from __future__ import annotations

import sys
from pathlib import Path


def output_folder(path, command: str) -> Path | None:
    """Create ``path`` for ``motorsim <command>``; ``None`` (after printing why) when it cannot be made."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        print(f"motorsim {command}: error: cannot create output folder {out}: {error}", file=sys.stderr)
        return None
    return out
