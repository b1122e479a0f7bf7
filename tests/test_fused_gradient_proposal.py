"""Parameters that require gradients with a user proposal on the planned kernels (``compiler/fused_replay.py``).

A proposal's values carry no gradient on the per-node engine; a proposed node weighs ``log p(value | parents) -
log q`` with ``log p`` on the CPD's attached tensors and its parents' attached values, and the nodes it leaves out
are drawn by their CPDs pathwise. The replay records what the proposal returned each frame and does the same.
Checked: the replay is the run (1e-9), and the per-stream gradients agree in law with the per-node engine's
(two-sample t, independent seeds). A replay whose proposed nodes' ``log p`` is detached has no gradient at all here
(the Params act through the proposed ``u`` alone): both tests fail.
"""
from __future__ import annotations

import math

import torch
from test_fused_gradient import (
    assert_same_law,
    attached,
    clip,
    gradients_on_both_engines,
    switching,
)

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine

STREAMS = 64
SCALE = 0.6


def control_proposal(t, previous, frame, generator):
    """``u_t ~ N(0, 0.6^2 I)``, whatever came before: a proposal that reads nothing (broad, so the weights vary)."""
    if t == 0:
        return {}
    batch, num = previous["x"].shape[:2]
    value = SCALE * torch.randn(batch, num, 2, generator=generator, dtype=torch.float64)
    log_q = (-0.5 * (value / SCALE) ** 2 - math.log(SCALE) - 0.5 * math.log(2 * math.pi)).sum(-1)
    return {"u": (value, log_q)}


def test_the_replay_is_the_run():
    z = clip()
    net, leaves = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal=control_proposal)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc) and smc.method == "proposal"
    result = smc.run({"z": z.expand(4, *z.shape)})
    detached = msp.compile(switching(), particles=64, seed=0, dtype=torch.float64, proposal=control_proposal).run(
        {"z": z.expand(4, *z.shape)})
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    gradient = torch.autograd.grad(result.log_evidence.sum(), leaves)
    assert all(bool(torch.isfinite(g).all()) and float(g.abs()) > 0 for g in gradient)


def test_gradients_agree_in_law_with_the_per_node_engine():
    z = clip()
    planned, reference = gradients_on_both_engines(
        lambda: attached(switching(), z.unsqueeze(0)), {"z": z.expand(STREAMS, *z.shape)}, proposal=control_proposal)
    assert_same_law(planned, reference)
