"""Resampling schemes other than systematic on the planned kernels (``resampling=`` of ``msp.compile``).

The planned engine calls the same scheme functions as the per-node engine (``inference/resampling.py``);
held to the per-node engine on 5-target reaches, statistic by statistic, within Monte Carlo error across
streams, and to the exact bank; the same comparison fails for a scheme that ignores the weights.
"""
from __future__ import annotations

import math

import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import demonstrators, reaching


def _per_stream(result, exact):
    """``(B,)`` log-evidence and mean TV of ``p(i_t)`` to the exact bank over the frames."""
    tv = 0.5 * (result.marginal("i") - exact.marginal("i")).abs().sum(-1).mean(-1)
    return {"log_evidence": result.log_evidence.double(), "tv": tv.double()}


def _engines_agree(scheme, planned_scheme=None, count=32, particles=300, sigmas=4.0):
    targets, clips = demonstrators.clip_set(5, count, False, seed=41, frames=30)
    z = torch.stack([c.z for c in clips])
    net = reaching.build(targets)
    exact = msp.exact(net).run({"z": z})
    planned = msp.compile(net, particles=particles, seed=0, proposal="bootstrap", rao_blackwellize=False,
                          resampling=planned_scheme or scheme)
    reference = msp.compile_reference(net, particles=particles, seed=1, proposal="bootstrap", rao_blackwellize=False,
                            resampling=scheme)
    assert isinstance(planned.engine, FusedEngine) and isinstance(reference.engine, SMCEngine)
    ours, theirs = _per_stream(planned.run({"z": z}), exact), _per_stream(reference.run({"z": z}), exact)
    report = {}
    for name in ours:
        difference = ours[name] - theirs[name]
        error = float(difference.std()) / math.sqrt(count)
        report[name] = (float(difference.mean()), error)
        assert abs(report[name][0]) <= sigmas * error, (scheme, name, report)
    return report


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("scheme", ["multinomial", "stratified", "residual"])
def test_planned_schemes_match_the_per_node_engine(scheme):
    _engines_agree(scheme)


def _forgetful(log_weights, generator):
    """A broken scheme: uniform ancestors, whatever the weights."""
    return torch.randint(0, log_weights.shape[1], log_weights.shape, generator=generator)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_scheme_comparison_catches_a_scheme_that_ignores_the_weights():
    with pytest.raises(AssertionError, match="multinomial"):
        _engines_agree("multinomial", planned_scheme=_forgetful)
