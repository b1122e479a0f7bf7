"""What the compile stage hands the planned engine: ``FusedSlice`` (one slice's kernels) and ``FusedProgram``.

``compiler/fused_plan.build_program`` fills these from a declaration; ``fused.FusedEngine`` runs them. No graph:
slots, kernels, tensors and the checks of observations. A slice also weighs its observations
(``FusedSlice.reweight``), and ``observed_value`` gives the kernels of an observed node that others read its
frame's value (``compiler/fused_observed.py``).

Shapes: log-weights ``(B, P)`` float64; an observed real value ``(D, B, 1)``, a discrete one ``(B, 1)``.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch

from .fused_block import GaussianBlock
from .fused_state import FrameData


@dataclass
class FusedSlice:
    """The kernels of one slice, in topological order.

    ``kernels``: ``fn(current, previous, noise) -> None``, each writing one latent's
    values into ``current[name]`` (views into the buffers; ``previous`` holds the
    ``[t-1]`` values, ``noise`` the frame's normals / uniforms by node name).
    ``observations``: ``(name, fn, constant)`` with ``fn(current, previous, value[, mask]) ->
    (log_density, scale)``: the particles' log-density of the observed ``value`` is
    ``scale * log_density + constant``; ``constant``, shared by every particle, cancels
    in the weights and only enters the evidence.
    ``noise_rows``: real node -> ``(start, stop)`` rows of the normal buffer;
    ``uniform_rows``: discrete node -> its row of the uniform buffer.
    ``swap_real`` / ``swap_discrete``: whether the slice writes new values of that kind.
    """

    kernels: list
    observations: list
    noise_rows: dict = field(default_factory=dict)
    uniform_rows: dict = field(default_factory=dict)
    swap_real: bool = True
    swap_discrete: bool = True
    block: GaussianBlock | None = None   # the slice's real nodes, proposed optimally or integrated out
    inputs: tuple = ()   # input nodes (``net.node(..., input=True)``): each frame's given value, copied in first
    fed_back: tuple = ()   # observed nodes other nodes read: their kernels fill their slots from the frame's value
    kernel_nodes: tuple = ()   # the node each kernel writes (a user proposal writes some in their stead)

    def reweight(self, current, previous, log_weights, data: FrameData) -> None:
        """``log_w += log p(obs_t | particles)`` for the streams that observed the node; missing ones predict."""
        for name, fn, _ in self.observations:
            seen = data.seen[name]
            if not seen:
                continue
            mask = data.masks.get(name)
            # A density that reads the frame in NumPy (``fn.of_array``; None where it does not apply) skips the
            # frame's tensor views (``FrameData.values``) altogether.
            of_array, array = getattr(fn, "of_array", None), data.arrays.get(name)
            found = of_array(current, previous, array) if of_array is not None and array is not None \
                and mask is None else None
            if found is not None:
                density, scale = found
            else:
                value = data.values[name]
                density, scale = fn(current, previous, value) if mask is None else \
                    fn(current, previous, value, mask)
            if seen == log_weights.shape[0]:
                log_weights.add_(density, alpha=scale)
            else:
                density = (density * scale).expand_as(log_weights).clone()
                log_weights.add_(density.masked_fill_(data.absent[name], 0.0))


@dataclass
class FusedProgram:
    """What ``fused_plan.build_program`` hands to the engine: no graph, only slots, kernels and tensors.

    ``real_slots``: latent real node -> ``(start, stop)`` rows; ``discrete_slots``: latent
    discrete node -> row; ``constants``: discrete latents of cardinality 1 (always 0).
    ``discrete_cards`` / ``real_dims``: the nodes summarised per frame; ``slice0_nodes``:
    latents that exist at frame 0 (others read NaN there). ``observed_real``: observed
    node -> True for real, False for discrete. ``sequence_fn`` / ``frame_fn``:
    ``ObservationChecker.sequence`` / ``.frame``. ``initial_log_weights``: ``(P,)`` float64.
    """

    real_slots: dict
    discrete_slots: dict
    constants: tuple
    discrete_cards: dict
    real_dims: dict
    slice0_nodes: frozenset
    observed_real: dict
    first: FusedSlice
    step: FusedSlice
    sequence_fn: Callable
    initial_log_weights: torch.Tensor
    carried_rows: tuple = (0, 0)   # leading real / discrete rows read as [t-1]: the ones resampling gathers
    dtype: torch.dtype = torch.float32
    frame_fn: Callable | None = None
    device: str = "cpu"
    method: str = "bootstrap"     # "bootstrap", "optimal" (block drawn after resampling) or "rao_blackwell"
    inputs: frozenset = frozenset()   # input nodes: slots in the buffers, values from the frame, no likelihood
    block_inputs: tuple = ()   # (name, start, stop): real inputs a Gaussian block reads at [t] (``with_inputs``)
    proposal: Any = None   # a ``fused_proposal.ProposalPlan``: a user proposal or Pyro guide in the kernels' stead
    gradient: bool = False     # planned tensors require gradients: ``run`` replays (``fused_gradient.py``)
    # The bootstrap slices as differentiable torch functions (``compiler/fused_replay.BootstrapReplay``), where the
    # bootstrap kernels' Params require gradients: ``fused_gradient.replay_slices`` calls them on a run's records.
    replay: Any = None

    @property
    def real_size(self) -> int:
        return max((stop for _, stop in self.real_slots.values()), default=0)

    def split_frames(self, observations: dict):
        """``(frame(t) -> {name: (B, *E)} with NaN / -1 where missing, streams, squeeze, frames)``."""
        values, present, streams, squeeze, frames = self.sequence_fn(observations)

        def frame(t):
            out = {}
            for name, value in values.items():
                missing = ~present[name][:, t]
                out[name] = value[:, t].masked_fill(missing, math.nan if self.observed_real[name] else -1)
            return out

        return frame, streams, squeeze, frames


def observed_value(data: FrameData, name: str):
    """The frame's value of an observed node that others read, NaN (real ``(D, B, 1)``) or -1 (discrete
    ``(B, 1)``) where a stream or a coordinate is missing; ``None`` when the frame has none."""
    value = data.values.get(name)
    absent, mask = data.absent.get(name), data.masks.get(name)
    if value is None or (absent is None and mask is None):
        return value
    missing = torch.zeros(value.shape, dtype=torch.bool, device=value.device)
    if absent is not None:   # (B, 1): the whole frame of a stream
        missing |= absent
    if mask is not None:     # (D, B, 1): 0 where a coordinate is missing
        missing |= mask == 0
    return value.masked_fill(missing, math.nan if value.is_floating_point() else -1)
