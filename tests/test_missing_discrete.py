"""A missing discrete observation is skipped, never weighed, on both engines (``observations.seen_log_prob``).

A missing discrete frame reads as 0 (``-1`` zero-filled). Where that value has probability 0 under a particle's
parents (here: a cue table whose row for goal 0 is ``[0, 1]``), ``log p`` at it is ``-inf``; masking it with
``torch.where`` is right in value, but its gradient is ``0 * inf = NaN``, and ``msp.fit(engine="smc")``'s gradient
was NaN on the planned replay and the per-node engine alike, for every method. The density is now taken at the
present streams only. Checked: every method's gradient on both engines is finite, the evidence unchanged; the
Rao-Blackwellised filter over the static goal (stratified, never resampled: every particle's Kalman filter is exact)
has the exact evidence and its gradient is central finite differences of ``msp.exact``'s evidence, on both engines.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from test_fused_gradient import finite_difference_gradient
from test_fused_gradient_discrete_observed import attached, flat_gradient, observations
from test_learning import TARGETS

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler import fused_replay, programs
from motorsim_ppl.models import reaching

BUILDS = {"planned": msp.compile, "per-node": msp.compile_reference}
METHODS = [dict(proposal="bootstrap"), dict(proposal="optimal"), dict(rao_blackwellize=True)]


def cued(stay=None) -> msp.DBN:
    """Reaching over two goals with a cue ``p(c | i)``: goal 0 never shows cue 0 (the missing frames' zero-fill)."""
    net = reaching.build(TARGETS, gain=msp.Param(1.0), sigma_i=msp.Param(0.3, positive=True),
                         **({} if stay is None else {"stay": stay}))
    table = msp.Param(np.array([[0.0, 1.0], [0.3, 0.7]]))
    net.node("cue", msp.Discrete(2), cpd=cpd.Table(table, given=["i"]), observed=True)
    return net


def data(frames=8) -> dict:
    clip = observations(frames)
    cue = torch.ones(frames, dtype=torch.long)
    cue[3] = cue[5] = -1
    return {"z": clip["z"], "cue": cue}


@pytest.mark.parametrize("build", sorted(BUILDS))
@pytest.mark.parametrize("stay", [None, 0.95])
def test_every_method_has_a_finite_gradient_with_a_missing_cue(build, stay):
    clip = data()
    for options in METHODS:
        net, leaves, _ = attached(cued(stay), clip)
        result = BUILDS[build](net, particles=32, seed=0, dtype=torch.float64, **options).run(clip)
        plain = BUILDS[build](cued(stay), particles=32, seed=0, dtype=torch.float64, **options).run(clip)
        assert abs(float(result.log_evidence.detach()) - float(plain.log_evidence)) < 1e-9, options
        gradient = flat_gradient(result.log_evidence, leaves)
        assert bool(torch.isfinite(gradient).all()), (options, gradient)


def rao_blackwellised_gradients(clip) -> dict:
    gradients = {}
    for name, build in BUILDS.items():
        net, leaves, objective = attached(cued(), clip)
        result = build(net, particles=32, seed=0, dtype=torch.float64, rao_blackwellize=True, ess_threshold=0.0)
        run = result.run(clip)
        exact = float(msp.exact(cued()).run(clip).log_evidence)
        assert abs(float(run.log_evidence.detach()) - exact) < 1e-9, name
        gradients[name] = flat_gradient(run.log_evidence, leaves)
    return gradients, finite_difference_gradient(objective, clip)


def test_the_rao_blackwellised_gradient_is_the_exact_one_on_both_engines():
    """Measured: max |gradient - finite differences| 1.5e-10 (planned and per-node) over the six parameters (gain
    4.0, noise -1.98, the cue table's log-probabilities: goal 0's row, whose cue 0 is -inf, 0 on both sides)."""
    gradients, exact = rao_blackwellised_gradients(data())
    for name, gradient in gradients.items():
        assert bool(torch.isfinite(gradient).all()), (name, gradient)
        assert float((gradient - exact).abs().max()) < 1e-5, (name, gradient, exact)


def test_the_comparison_catches_a_weighed_missing_value(monkeypatch):
    """Power: the old masking (``torch.where`` over ``log p`` at the zero-fill) gives NaN on both engines."""
    def weighed(cpd_, value, parents, seen, shape):
        log_p = cpd_.log_prob(value, parents).double().expand(shape)
        return torch.where(seen.unsqueeze(-1), log_p, torch.zeros((), dtype=torch.float64))

    monkeypatch.setattr(programs, "seen_log_prob", weighed)
    monkeypatch.setattr(fused_replay, "seen_log_prob", weighed)
    gradients, _ = rao_blackwellised_gradients(data())
    assert all(not bool(torch.isfinite(g).all()) for g in gradients.values())
