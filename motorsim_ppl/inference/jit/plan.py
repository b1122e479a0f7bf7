"""The numeric plan the compiled kernels run: each slice's nodes as rows of integer codes over one float pool.

``compiler/jit_plan.py`` writes it from the declaration (graph-aware); the kernels (``bootstrap.py``) read it
(graph-free): a frame is a loop over ``ops`` rows, each a node in topological order.

``ops`` ``(n, OP_WIDTH)`` int64, one row per latent, input or observed node, columns:

* ``KIND``: ``SAMPLE_DISCRETE`` (flat CDF, ``common.discrete_value``), ``COPY_DISCRETE`` (``Persist``),
  ``ALLOCATED`` (slice-0 stratified values), ``SAMPLE_REAL`` (``mean + scale * noise``), ``COPY_REAL``
  (``Persist``), ``INPUT_REAL`` / ``INPUT_DISCRETE`` (the frame's given value), ``OBSERVE_REAL`` (diagonal
  Gaussian density, NaN coordinates missing) / ``OBSERVE_DISCRETE`` (log-table, ``-1`` missing);
* ``TARGET``: the first real row / the discrete row written; ``SIZE``: dimension / cardinality;
* ``SOURCE``: noise row / uniform row / allocated row / copied row / offset in the packed frame values;
* ``LAG``: whether a copy reads ``[t-1]``;
* ``REFS`` / ``REF_COUNT``: the discrete parents (rows of ``refs``: lag, row, stride) whose joint index
  ``k = sum stride * value`` selects the node's row of every table;
* ``TABLE``: offset in ``floats`` of the flat CDF (discrete) or the bias ``(C, D)`` (real);
  ``LOG_TABLE``: the flat log-table (discrete) or the density's constant per coordinate (real);
* ``PARENTS`` / ``PARENT_COUNT``: real parents (rows of ``parents``: lag, first row, dim, weight offset,
  indexed) with weights ``(C or 1, D, D_p)`` in ``floats``;
* ``SCALE`` / ``SCALE_INDEXED`` / ``BIAS_INDEXED``: the noise scales ``(C or 1, D)``, then their logs, then
  their inverses, and whether they and the bias are indexed by ``k``; ``CONFIGS``: ``C``.

Shapes: ``allocated`` ``(A, P)`` int64; ``floats`` float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

(KIND, TARGET, SIZE, SOURCE, LAG, REFS, REF_COUNT, TABLE, LOG_TABLE, PARENTS, PARENT_COUNT, SCALE, SCALE_INDEXED,
 BIAS_INDEXED, CONFIGS) = range(15)
OP_WIDTH = 15
(SAMPLE_DISCRETE, COPY_DISCRETE, ALLOCATED, SAMPLE_REAL, COPY_REAL, INPUT_REAL, INPUT_DISCRETE, OBSERVE_REAL,
 OBSERVE_DISCRETE) = range(9)


@dataclass
class JitSlice:
    """One slice's plan (slice 0 or the step): ``ops`` in topological order, then the observations."""

    ops: np.ndarray
    refs: np.ndarray
    parents: np.ndarray
    floats: np.ndarray
    allocated: np.ndarray


@dataclass
class JitProgram:
    """The compiled kernels' plan beside the planned engine's ``FusedProgram`` (``fused``, whose buffers, slots,
    noise rows and observation checks the kernels share).

    ``packed``: ``(name, offset, size, real)`` of the observed and input nodes in a frame's packed values
    ``(V, B)`` float64 (NaN / ``-1`` where missing); ``marginals``: ``(name, offset, card, row)`` of each
    summarised discrete latent in the packed marginal slab ``(T, B, K)``.
    """

    fused: object
    first: JitSlice
    step: JitSlice
    packed: tuple
    marginals: tuple

    @property
    def packed_size(self) -> int:
        return max((offset + size for _, offset, size, _ in self.packed), default=0)

    @property
    def marginal_size(self) -> int:
        return max((offset + card for _, offset, card, _ in self.marginals), default=0)


__all__ = ["JitProgram", "JitSlice", "OP_WIDTH"]
