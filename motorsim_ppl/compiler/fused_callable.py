"""Planned kernels for CPDs without a closed form: ``Fn`` (a user's function of the parents) and other families.

``fused_plan`` precomputes tables and matrices for the built-in families; a CPD it has no form for is
called as the per-node engine calls it, once per frame on the whole batch: its parents are read from the
component-major buffers as ``(B, P, *E)`` views (real ``(D, B, P)`` permuted, discrete ``(B, P)`` as they
are), ``cpd.sample(parents, generator, (B, P))`` draws the node and ``cpd.log_prob(value, parents)`` weighs an
observation (``observations.masked_log_prob`` on the present coordinates where some are missing).

Its randomness comes from the frame's uniform draws, like a discrete node's: the node has one row of the
uniform buffer, and the first uniform of it seeds the ``torch.Generator`` the CPD draws from, so a run and a
frame-by-frame filter (pickled and resumed or not) draw the same values.

Shapes: a real node's buffer ``(D, B, P)``, its observed value ``(D, B, 1)`` (mask ``(D, B, 1)``);
a discrete node's ``(B, P)`` and ``(B, 1)``; the CPD sees ``(B, P, *E)``.
"""
from __future__ import annotations

import torch

from ..errors import ModelError
from ..graph.spaces import Real
from .observations import masked_log_prob

SEED_SCALE = float(2**53)   # a float64 uniform carries 53 bits: all of them seed the node's generator


def _parent_views(cpd, spaces) -> list:
    """``fn(current, previous) -> (B, P, *E)`` per parent, in the CPD's order."""
    def view(ref):
        real = isinstance(spaces[ref.name], Real)

        def read(current, previous):
            value = (previous if ref.lag else current)[ref.name]
            return value.permute(1, 2, 0) if real else value

        return read

    return [view(ref) for ref in cpd.parents]


def callable_kernels(node: str, cpd, spaces) -> tuple:
    """``(sample_fn, log_prob_fn)`` of ``cpd`` at ``node``, called on the batched parents."""
    if not (hasattr(cpd, "sample") and hasattr(cpd, "log_prob")):
        raise ModelError(f"node {node!r}: its {cpd.family} CPD has neither a planned form nor sample/log_prob")
    parents = _parent_views(cpd, spaces)
    real = isinstance(spaces[node], Real)

    def gathered(current, previous):
        return [read(current, previous) for read in parents]

    def sample(current, previous, noise):
        out = current[node]
        uniforms = noise[node]
        generator = torch.Generator(device=uniforms.device)
        generator.manual_seed(int(float(uniforms.reshape(-1)[0]) * SEED_SCALE))
        value = cpd.sample(gathered(current, previous), generator, tuple(uniforms.shape))
        out.copy_(value.permute(2, 0, 1) if real else value)

    def log_prob(current, previous, value, mask=None):
        values = gathered(current, previous)
        shape = values[0].shape[:2] if values else next(iter(current.values())).shape[-2:]   # (B, P)
        observed = value.permute(1, 2, 0).expand(*shape, value.shape[0]) if real else value.expand(*shape)
        if mask is None:
            return cpd.log_prob(observed, values).double(), 1.0
        if not hasattr(cpd, "distribution"):
            raise ModelError(f"node {node!r}: a frame has some coordinates missing and its {cpd.family} CPD cannot "
                             f"be marginalised; mark the whole frame NaN instead")
        present = mask.permute(1, 2, 0).to(torch.bool)
        return masked_log_prob(cpd.distribution(values), observed, present, node).double(), 1.0

    return sample, log_prob
