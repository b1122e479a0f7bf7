"""A user proposal or Pyro guide on the planned kernels (``proposal=`` a callable or a guide, ``method="proposal"``).

The proposal is the one users write for the per-node engine (``inference/proposals.py``)::

    proposal(t, previous, frame, generator) -> {name: (value (B, P, *E), log_q (B, P))}

Here it is called once per frame on what the buffers hold: ``previous`` the previous slice's latent (and
input) values as ``(B, P, *E)`` views of the buffers, after resampling; ``frame`` the checked observations
``{name: (value (B, *E), present)}`` as the per-node engine gives them. What it returns is checked
(``proposals.checked_proposal``); each proposed node's value is written where its kernel would have drawn
it (so the kernels after it read the proposed value), and the log-weight gains

    log w += log p(x | parents) - log q(x)

per proposed node, ``log p`` from the node's planned density (the flat log-table of a discrete node, the
Gaussian of a real one with its constant, or the CPD's own ``log_prob`` for ``Persist``, ``Fn`` and
deterministic nodes; ``compiler/fused_proposal.py`` plans them). The nodes it leaves out are drawn by their
kernels, as the per-node engine draws them from their CPDs. The proposal draws from the engine's generator
after the frame's noise, so a run and ``init``/``step`` (pickled and resumed or not) give the same bits.

Shapes: buffer values real ``(D, B, P)``, discrete ``(B, P)``; what the proposal sees and returns
``(B, P, *E)``; log-weights ``(B, P)`` float64.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from .proposals import checked_proposal


@dataclass
class ProposalSlice:
    """What a proposal may write in one slice.

    ``targets``: node -> ``ProposalTarget`` (the latents it may propose); ``densities``: node ->
    ``(fn(current, previous, value) -> (density, scale), constant)``, ``log p = scale * density + constant``
    (``None`` for a one-valued node: ``log p = 0``); ``nodes``: ``(name, real)`` of the slice's latent and
    input nodes, the ``previous`` the proposal sees at the next frame.
    """

    targets: dict
    densities: dict
    nodes: tuple


@dataclass
class ProposalPlan:
    """A user proposal with its planned densities for slice 0 (``first``) and slices ``t >= 1`` (``step``).

    ``latent``: every latent node (one a slice lacks is ignored, as on the per-node engine); ``fixed``: the
    nodes the stratified allocation spreads at frame 0 (proposing one there is an error).
    """

    proposal: Callable
    first: ProposalSlice
    step: ProposalSlice
    latent: frozenset
    fixed: frozenset = field(default_factory=frozenset)

    def previous_values(self, t: int, views: dict) -> dict:
        """``{name: (B, P, *E)}`` of the slice before frame ``t`` (empty at ``t = 0``), as views of the buffers."""
        if t == 0:
            return {}
        nodes = (self.first if t == 1 else self.step).nodes
        return {name: views[name].permute(1, 2, 0) if real else views[name] for name, real in nodes}

    def propose(self, t: int, previous: dict, frame: dict, generator, shape: tuple) -> dict:
        """Call the proposal on frame ``t`` and check what it returns: ``{name: (value, log_q)}``."""
        part = self.first if t == 0 else self.step
        proposed = self.proposal(t, self.previous_values(t, previous), frame, generator)
        return checked_proposal(self.proposal, proposed, t, part.targets, self.latent,
                                self.fixed if t == 0 else frozenset(), shape)

    @staticmethod
    def run_kernels(part, proposed: dict, current: dict, previous: dict, noise: dict) -> None:
        """The slice's kernels in topological order, each proposed node written in its kernel's stead."""
        for name, kernel in zip(part.kernel_nodes, part.kernels):
            entry = proposed.get(name)
            if entry is None:
                kernel(current, previous, noise)
            elif entry[0].dim() == 3:   # real (B, P, D) into its (D, B, P) rows
                current[name].copy_(entry[0].permute(2, 0, 1))
            else:
                current[name].copy_(entry[0])

    def weigh(self, t: int, proposed: dict, current: dict, previous: dict, log_weights: torch.Tensor) -> None:
        """``log_w += log p(x | parents) - log q(x)`` for every proposed node, in place."""
        densities = (self.first if t == 0 else self.step).densities
        for name, (_, log_q) in proposed.items():
            log_weights.sub_(log_q.to(log_weights.device))
            planned = densities[name]
            if planned is None:
                continue
            fn, constant = planned
            density, scale = fn(current, previous, current[name])
            log_weights.add_(density, alpha=scale)
            if constant:
                log_weights.add_(constant)
