"""Shape arithmetic in plain Python, for code on the compile path.

``torch.broadcast_shapes`` imports ``torch.fx``'s symbolic shapes (and with them sympy) on
first use: about a second of a cold start. The rule is three lines, so it lives here.
"""
from __future__ import annotations

import itertools


def broadcast_shapes(*shapes) -> tuple[int, ...]:
    """The broadcast of ``shapes`` (NumPy rules), as ``torch.broadcast_shapes`` gives it; ``RuntimeError`` if none."""
    out = []
    for sizes in itertools.zip_longest(*(reversed(tuple(s)) for s in shapes), fillvalue=1):
        size = 1
        for value in sizes:
            if value != 1:
                if size != 1 and value != size:
                    raise RuntimeError(f"shapes {[tuple(s) for s in shapes]} do not broadcast")
                size = value
        out.append(size)
    return tuple(reversed(out))
