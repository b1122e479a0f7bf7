"""Parameters that require gradients with ``on_collapse="continue"``, on the planned kernels.

A stream collapses at a frame when no particle explains its evidence (here an observation of ``1e200``, whose
density underflows to zero): the run keeps the stream's weights from before the frame (the frame counts as missing
for it) and gives it ``-inf`` log-evidence (``inference/collapse.py``). The replay
(``collapse.replayed_normalisation``, ``replayed_total``) takes the frame as the run did: the stream's weights from
before it and a ``-inf`` increment with a zero gradient; the stream's log-evidence is ``-inf`` with a zero gradient
(a constant near these parameters); its later increments keep theirs. The per-node engine's gradient there is NaN
(``-inf - -inf`` in its normalised weights). Checked, bootstrap, optimal and Rao-Blackwellised, on the reaching
model (gain and control noise fitted) and a random walk whose observation noise is fitted: the replay is the run,
``-inf`` included; no gradient is NaN; the collapsed stream's gradient is zero; the other streams' evidence and
gradients, and the collapsed stream's increments at the other frames, are those of the run in which that
observation is missing instead (1e-12: the same draws; the optimal and Rao-Blackwellised blocks take the frame as
missing too, in the run and in the replay), whose gradients ``test_fused_gradient*.py`` hold to the per-node
engine's and to the exact gradient. A replay that normalises the
collapsed frame as any other (no swap before the log-sum-exp) gives every stream NaN gradients (all 6 cases fail);
one whose total is the plain sum of the increments gives the collapsed stream a gradient (all 6 fail).
"""
from __future__ import annotations

import math

import pytest
import torch
from test_fused_gradient import clip, per_stream_gradients, switching
from test_fused_gradient_callable import linear_walk_net

import motorsim_ppl as msp
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.learning import Objective, demonstrations

METHODS = {"bootstrap": {"proposal": "bootstrap"}, "optimal": {"proposal": "optimal"},
           "rao_blackwell": {"rao_blackwellize": True}}
MODELS = {"reaching": (switching, "z"), "walk": (linear_walk_net, "y")}
OUTLIER = (1, 3)   # stream, frame


def data(model: str, value: float) -> torch.Tensor:
    """Three streams of one clip, stream 1's frame 3 set to ``value``."""
    build, name = MODELS[model]
    y = clip() if model == "reaching" else msp.simulate(build(), frames=12, seed=3, dtype=torch.float64)[name]
    batch = y.expand(3, *y.shape).clone()
    batch[OUTLIER] = value
    return batch


def differentiated(model: str, observed: torch.Tensor, method: dict, on_collapse: str = "continue",
                   build_engine=msp.compile):
    """``(result, per-stream gradients (B, parameters))`` of a run with the Params attached (``build_engine``:
    ``msp.compile``, the planned kernels, or ``msp.compile_reference``, the per-node engine)."""
    build, name = MODELS[model]
    objective = Objective(build(), demonstrations(build(), {name: observed[:1]}), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    smc = build_engine(objective.network(theta), particles=64, seed=0, dtype=torch.float64, on_collapse=on_collapse,
                       **method)
    expected = FusedEngine if build_engine is msp.compile else SMCEngine
    assert isinstance(smc.engine, expected) and ("per-node" in repr(smc)) == (expected is SMCEngine), method
    result = smc.run({name: observed})
    return result, per_stream_gradients(result.log_evidence, list(theta.values()))


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("method", METHODS)
def test_a_collapsed_stream_has_minus_infinite_evidence_with_zero_gradient_and_the_others_are_untouched(method, model):
    build, name = MODELS[model]
    result, gradients = differentiated(model, data(model, 1e200), METHODS[method])
    detached = msp.compile(build(), particles=64, seed=0, dtype=torch.float64, on_collapse="continue",
                           **METHODS[method]).run({name: data(model, 1e200)})
    evidence, increments = result.log_evidence.detach(), result.log_evidence_increments.detach()
    torch.testing.assert_close(increments, detached.log_evidence_increments, rtol=0, atol=1e-9)
    stream, frame = OUTLIER
    assert float(evidence[stream]) == -math.inf and float(increments[stream, frame]) == -math.inf
    assert not bool(torch.isnan(gradients).any()), gradients
    assert bool((gradients[stream] == 0).all())
    missing, missing_gradients = differentiated(model, data(model, math.nan), METHODS[method])
    expected = missing.log_evidence_increments.detach()
    others = [0, 2]
    torch.testing.assert_close(evidence[others], missing.log_evidence.detach()[others], rtol=0, atol=1e-12)
    torch.testing.assert_close(gradients[others], missing_gradients[others], rtol=0, atol=1e-12)
    kept = [t for t in range(increments.shape[1]) if t != frame]   # (the block's state too: the frame is missing)
    torch.testing.assert_close(increments[stream, kept], expected[stream, kept], rtol=0, atol=1e-12)
    assert bool((missing_gradients.abs() > 0).all())


@pytest.mark.parametrize("method", METHODS)
def test_without_a_collapse_continue_gives_the_gradients_of_raise(method):
    observed = data("reaching", float(clip()[OUTLIER[1], 0]))[..., :]
    continued, gradients = differentiated("reaching", observed, METHODS[method])
    raised, raised_gradients = differentiated("reaching", observed, METHODS[method], on_collapse="raise")
    assert torch.equal(continued.log_evidence.detach(), raised.log_evidence.detach())
    assert torch.equal(gradients, raised_gradients)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("engine", ["planned", "per-node"])
def test_both_engines_give_a_collapsed_stream_zero_gradient_and_the_others_those_of_the_frame_missing(engine, method,
                                                                                                      model):
    """The per-node engine (``SMC._continued``) as the planned kernels' replay: the collapsed densities out of the
    graph, so no NaN reaches the shared parameters (it raised inside autograd, ``where(..., out=)``, before; with
    that alone fixed and the densities that collapsed left in the graph, every gradient is NaN, 6 of 6 entries in
    each of the 6 per-node cases). Each engine against its own run with the observation missing instead (the same
    draws)."""
    build_engine = msp.compile if engine == "planned" else msp.compile_reference
    result, gradients = differentiated(model, data(model, 1e200), METHODS[method], build_engine=build_engine)
    missing, missing_gradients = differentiated(model, data(model, math.nan), METHODS[method],
                                                build_engine=build_engine)
    stream, others = OUTLIER[0], [0, 2]
    assert float(result.log_evidence.detach()[stream]) == -math.inf
    assert not bool(torch.isnan(gradients).any()), gradients
    assert bool((gradients[stream] == 0).all())
    torch.testing.assert_close(result.log_evidence.detach()[others], missing.log_evidence.detach()[others], rtol=0,
                               atol=1e-12)
    torch.testing.assert_close(gradients[others], missing_gradients[others], rtol=0, atol=1e-12)
    assert bool((missing_gradients.abs() > 0).all())
