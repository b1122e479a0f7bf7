"""The Rao-Blackwellised particle filter on compiled kernels: ``msp.compile(net, rao_blackwellize=True,
kernels="numba")``.

``CompiledRaoBlackwell`` is the planned engine (``inference/fused.py``) with its frames ``t >= 1``
run by one compiled pass per stream (``rao_blackwell_frame.py``) instead of the torch kernels'
~25 passes over the ``(B, P)`` arrays. What stays in torch and NumPy: the draws (the engine's
generator fills the uniform buffers), the block's per-stream covariance algebra
(``GaussianBlock.matrices``, memoised), frame 0 (``FusedEngine.advance``, once per run) and the
bookkeeping around ``advance`` (``run``, ``init``/``step``, pickled states), so both entry points
give the same bits on this engine. The kernel reads the plan as data (``plan_frame``): the
discrete draws' flat CDFs (``DiscreteDraw``), the Persist copies, the block configuration's
strides.

What it does not take is refused at compile time with the fix (``kernels="torch"``): novelty
detectors, resampling schemes other than systematic, ``preserve``, ``qmc``, input nodes, observed
nodes outside the block (discrete observations), CPD families without a flat table (``Fn``), a
block whose weights or noise differ across its discrete configurations (one covariance each), a
device other than the CPU.

Shapes: as ``FusedEngine``: values ``(E + 1, B, P)``, discrete ``(N, B, P)``, log-weights ``(B, P)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ...errors import ModelError
from ..fused import Collapsed, FusedEngine
from ..fused_block import observed_block_values
from .rao_blackwell_frame import rao_blackwell_frame

FIX = "compile with kernels='torch' (the default)"


@dataclass
class FramePlan:
    """A step slice as arrays: ``persist`` ``(Q, 3)`` (slot, parent slot, lagged), ``draws`` ``(K, 6)`` (slot,
    uniform row, flat offset, cardinality, first parent row, parent count), ``refs`` ``(R, 3)`` the parent rows
    (lagged, slot, stride; ``common.joint_index``), ``config`` ``(2,)`` the block configuration's rows of
    ``refs`` (first, count), ``flat`` the CDFs end to end, ``latent_rows`` the block's value rows, ``marginals``
    ``(name, start, stop)`` columns of the summarised discrete nodes, ``marginal_slots`` ``(M, 3)`` (slot, first
    column, cardinality)."""

    persist: np.ndarray
    draws: np.ndarray
    refs: np.ndarray
    flat: np.ndarray
    config: np.ndarray
    latent_rows: np.ndarray
    marginals: list
    marginal_slots: np.ndarray
    columns: int


def plan_frame(program) -> FramePlan:
    """The arrays ``rao_blackwell_frame`` reads for ``program``'s step slice, or ``ModelError`` naming what it
    lacks and the fix."""
    step, slots = program.step, program.discrete_slots
    if program.method != "rao_blackwell" or step.block is None:
        raise ModelError(f"kernels='numba' runs the Rao-Blackwellised filter here, not method {program.method!r}; "
                         f"{FIX}")
    if program.inputs or program.block_inputs:
        raise ModelError(f"kernels='numba' has no input nodes ({sorted(program.inputs)}); {FIX}")
    if step.observations:
        names = [name for name, _, _ in step.observations]
        raise ModelError(f"kernels='numba' weighs only the Gaussian block; observed node(s) {names} lie outside "
                         f"it; {FIX}")
    if program.device != "cpu":
        raise ModelError(f"kernels='numba' runs on the CPU, not device={program.device!r}; {FIX}")
    block = step.block
    if any(getattr(part.block, "varies", False) for part in (program.first, step)):
        raise ModelError("kernels='numba' runs a Gaussian block whose weights and noise are shared by every "
                         "configuration of its discrete parents (only its offset depends on them); mode-indexed "
                         f"weights or per-value noise: {FIX}")
    parts = getattr(block.config, "parts", ()) if block.config is not None else ()
    if block.config is not None and not parts:
        raise ModelError(f"kernels='numba' needs the block's discrete parents as strides; {FIX}")
    persist, draws, refs, flat = discrete_arrays(step, slots)
    config = np.array([len(refs), len(parts)], dtype=np.int64)
    refs = np.array(refs + [(int(bool(lag)), slots[n], stride) for n, lag, stride in parts],
                    dtype=np.int64).reshape(-1, 3)
    marginals, marginal_slots, columns = marginal_columns(program)
    return FramePlan(persist, draws, refs, flat, config, np.asarray(block.latent_rows, dtype=np.int64), marginals,
                     marginal_slots, columns)


def discrete_arrays(step, slots) -> tuple:
    """``(persist, draws, refs, flat)`` of the step slice's kernels (``FramePlan``; ``refs`` a list of rows), read
    from what the compile stage attached to them (``kernel.persist``; ``kernel.draw``, a ``DiscreteDraw``)."""
    persist, draws, refs, flats, offset = [], [], [], [], 0
    for kernel in step.kernels:
        if getattr(kernel, "persist", None) is not None:
            name, parent, lag = kernel.persist
            persist.append((slots[name], slots[parent], int(bool(lag))))
            continue
        draw = getattr(kernel, "draw", None)
        if draw is None:
            raise ModelError(f"kernels='numba' samples discrete nodes from flat tables (Table, Sticky, Persist); "
                             f"a step kernel of this model has none (an Fn CPD?); {FIX}")
        draws.append((slots[draw.node], step.uniform_rows[draw.node], offset, draw.card, len(refs),
                      len(draw.parents)))
        refs += [(int(bool(lag)), slots[n], stride) for n, lag, stride in draw.parents]
        flats.append(np.asarray(draw.flat, dtype=np.float64))
        offset += len(draw.flat)
    return (np.array(persist, dtype=np.int64).reshape(-1, 3), np.array(draws, dtype=np.int64).reshape(-1, 6), refs,
            np.concatenate(flats) if flats else np.zeros(1))


def marginal_columns(program) -> tuple:
    """``(marginals, marginal_slots, columns)`` of ``FramePlan``: each summarised discrete node's columns in the
    kernel's ``(B, sum K)`` marginal buffer."""
    marginals, slots, start = [], [], 0
    for name, card in program.discrete_cards.items():
        if name in program.constants:
            continue
        marginals.append((name, start, start + card))
        slots.append((program.discrete_slots[name], start, card))
        start += card
    return marginals, np.array(slots, dtype=np.int64).reshape(-1, 3), start


class FrameViews:
    """NumPy views of one ``Buffers``' tensors and the kernel's own outputs, made once per set of buffers."""

    def __init__(self, buffers, plan: FramePlan):
        streams, num = buffers.ancestors.shape
        self.real, self.discrete = buffers.real.numpy(), buffers.discrete.numpy()
        uniform = buffers.uniform["step"]
        self.uniforms = uniform.numpy() if uniform is not None else np.zeros((0, streams, num))
        self.offsets = buffers.offsets.numpy()[:, 0]
        self.ancestors = buffers.ancestors.numpy()
        self.marginals = np.empty((streams, plan.columns))
        self.log_normaliser, self.square_sum = np.empty(streams), np.empty(streams)
        self.flags = np.empty(streams, dtype=np.bool_)


class CompiledRaoBlackwell(FusedEngine):
    """``FusedEngine`` whose frames ``t >= 1`` run as one compiled pass per stream (module docstring)."""

    kernels = "numba"

    def __init__(self, program, num_particles: int, *args, **options):
        super().__init__(program, num_particles, *args, **options)
        refused = [name for name, asked in (("novelty", self.novelty_plan is not None),
                                            ("resampling", self.resample_fn is not None),
                                            ("preserve", self.preserve is not None), ("qmc", self.qmc)) if asked]
        if refused:
            raise ModelError(f"kernels='numba' runs the Rao-Blackwellised filter with systematic resampling and no "
                             f"{' / '.join(refused)}; drop {refused} or {FIX}")
        self.frame_plan = plan_frame(program)

    def advance(self, buffers, t: int, data, log_weights, generator, slabs, row: int, track=None):
        """``FusedEngine.advance`` (the same returns), compiled from frame 1 on."""
        if t == 0:
            return super().advance(buffers, t, data, log_weights, generator, slabs, row, track)
        plan, block, program = self.frame_plan, self.program.step.block, self.program
        views = getattr(buffers, "jit_views", None)
        if views is None:
            views = buffers.jit_views = FrameViews(buffers, plan)
        streams = log_weights.shape[0]
        previous = list(buffers.index)
        buffers.swap(program.step.swap_real, program.step.swap_discrete)
        buffers.begin_frame()
        current = buffers.index
        if buffers.uniform["step"] is not None:
            buffers.uniform["step"].uniform_(generator=generator)
        buffers.offsets.uniform_(generator=generator)
        carried_before = buffers.cov
        frame, matrices, z = self.block_frame(buffers, block, data, slabs, row)
        moments = getattr(slabs, "jit_moments", None)
        if moments is None:
            moments = slabs.jit_moments = slabs.moments.numpy()
        real, discrete = views.real, views.discrete
        carried_real, carried_disc = program.carried_rows
        resampled = rao_blackwell_frame(
            real[previous[0]], real[current[0]], real[1 - current[0]], discrete, previous[1], current[1],
            1 - current[1], views.uniforms, plan.persist, plan.draws, plan.refs, plan.flat, plan.config,
            plan.latent_rows, *matrices, z, log_weights.numpy(), data.observed.numpy(), views.offsets,
            self.limit, self.on_collapse == "continue", moments[row], plan.marginal_slots, views.marginals,
            carried_real, carried_disc, views.ancestors, views.log_normaliser, views.square_sum, views.flags,
            *self.missing_matrices(block), np.zeros_like(z))
        if resampled < 0:
            raise Collapsed(torch.from_numpy(views.log_normaliser.copy()).unsqueeze(-1))
        collapsed = ~np.isfinite(views.log_normaliser)
        if collapsed.any():   # (on_collapse="continue") the frame counts as missing: the carried covariance too
            self.restore_covariance(buffers, block, data, carried_before, collapsed, slabs, row)
        for name, start, stop in plan.marginals:
            slabs.marginal[name][row].copy_(torch.from_numpy(views.marginals[:, start:stop]))
        ancestors = None
        if resampled:
            buffers.index = [1 - current[0] if carried_real else current[0],
                             1 - current[1] if carried_disc else current[1]]
            buffers.resampled, buffers.flipped, buffers.sorted_ancestors = True, bool(carried_real), True
            ancestors = buffers.ancestors
        return self.returns(views, frame, streams, ancestors)

    def block_frame(self, buffers, block, data, slabs, row) -> tuple:
        """``(BlockFrame, (G, H, gains) NumPy, z (B, n_o))`` of this frame: the block's per-stream matrices
        (``GaussianBlock.matrices``, memoised), its covariance carried in ``buffers`` and summarised in ``slabs``."""
        present, z = observed_block_values(block, data)
        frame = block.matrices(buffers.cov, present, self.program.device)
        matrices = getattr(frame, "jit", None)
        if matrices is None:   # (a BlockFrame is memoised across frames and runs: its arrays too)
            matrices = frame.jit = (np.ascontiguousarray(frame.G.numpy()[..., :block.carried]),
                                    np.ascontiguousarray(frame.H.numpy()), np.ascontiguousarray(frame.gains.numpy()))
        buffers.posterior, buffers.cov = frame, frame.posterior
        slabs.shared_cov[row].copy_(frame.posterior_tensor)
        return frame, matrices, np.ascontiguousarray(z.numpy()[..., 0])

    def missing_matrices(self, block) -> tuple:
        """``(G, H, gains)`` NumPy ``(1, rows, .)`` of the block with nothing observed (independent of the carried
        covariance: no gain), for a stream that collapses (``rao_blackwell_frame``)."""
        frame = block.matrices(None, np.zeros((1, len(block.observed)), dtype=bool), self.program.device)
        matrices = getattr(frame, "jit", None)
        if matrices is None:
            matrices = frame.jit = (np.ascontiguousarray(frame.G.numpy()[..., :block.carried]),
                                    np.ascontiguousarray(frame.H.numpy()), np.ascontiguousarray(frame.gains.numpy()))
        return matrices

    def restore_covariance(self, buffers, block, data, carried_before, collapsed: np.ndarray, slabs, row) -> None:
        """The collapsed streams' carried covariance (and summarised spread) that of the frame without their
        observations; the other streams' keep their bits."""
        present, _ = observed_block_values(block, data)
        missing = block.matrices(carried_before, present & ~collapsed[:, None], self.program.device)
        rows = collapsed.reshape(-1, *([1] * (buffers.cov.ndim - 1)))
        buffers.cov = np.where(rows, missing.posterior, buffers.cov)
        slabs.shared_cov[row].copy_(torch.from_numpy(buffers.cov))

    @staticmethod
    def returns(views: FrameViews, frame, streams: int, ancestors) -> tuple:
        """``advance``'s returns: Python scalars for one stream, fresh ``(B, 1)`` / ``(B,)`` tensors otherwise (the
        kernel's outputs are reused next frame), the block's per-stream constant in the normaliser."""
        if streams == 1:
            return (float(views.log_normaliser[0]) + float(frame.constant[0, 0]), float(views.square_sum[0]),
                    bool(views.flags[0]), ancestors)
        log_normaliser = torch.from_numpy(views.log_normaliser).unsqueeze(-1) + frame.constant
        return (log_normaliser, torch.from_numpy(views.square_sum.copy()), torch.from_numpy(views.flags.copy()),
                ancestors)

ENGINE = CompiledRaoBlackwell
