"""``novelty=`` that is not a ``NoveltyDetector``, on the planned kernels (``novelty_plan.duck_plan``).

The per-node engine asks such an object for ``binding(program)`` (at compile time) and calls its ``apply(program,
particles, log_weights, frame, generator, state, log_increment=)`` every frame, taking the particles and weights
it returns and carrying its ``info`` into the next frame's ``state.info``. The planned engine does the same on its
buffers viewed as particles (``fused_hooks.duck_step``). Rao-Blackwellised in float64 at one seed both engines
then give the same filter (1e-9); with the bootstrap they draw other numbers, so the paired difference over 48
feints must lie within 4 standard errors.
"""
from __future__ import annotations

import pickle

import pytest
import torch
from test_fused_novelty import FORCED, _engines_agree
from test_novelty_hooks_optimal import HEAVY, hooked_engines_agree
from test_novelty_varying import assert_same_filter, feints, per_goal_reaching

import motorsim_ppl as msp
from motorsim_ppl.inference import fused_hooks, novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import reaching


class Delegating:
    """Not a ``NoveltyDetector``: ``KLNovelty``'s binding and apply by composition."""

    def __init__(self, **options):
        self.inner = novelty.KLNovelty(**options)

    def binding(self, program):
        return self.inner.binding(program)

    def apply(self, *args, **kwargs):
        return self.inner.apply(*args, **kwargs)


class Tempering:
    """Not a ``NoveltyDetector`` and none of its info keys: every third frame (counted in its own key, read back
    from ``state.info``) it flattens the weights to ``w^(1/2)``, renormalised."""

    def binding(self, program):
        return None

    def apply(self, program, particles, log_weights, frame, generator, state, log_increment=None):
        program.checked_frame(frame, log_weights.shape[0])   # the frame it is handed is one the program takes
        count = state.info.get("tempering_count", 0) + 1
        if count % 3 == 0:
            log_weights = torch.log_softmax(0.5 * log_weights, -1)
        return particles, log_weights, {"tempering_count": count}


OBJECTS = {"delegating-forced": lambda: Delegating(**FORCED), "delegating": lambda: Delegating(threshold=0.43),
           "tempering": Tempering}


def assert_planned(smc) -> None:
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
    assert smc.engine.novelty_plan.duck and smc.engine.novelty_plan.hooks


def test_objects_that_are_not_detectors_choose_the_planned_kernels():
    net = reaching.build(feints(1)[0])
    for options in (dict(proposal="bootstrap", rao_blackwellize=False), dict(rao_blackwellize=True),
                    dict(proposal="optimal", rao_blackwellize=False)):
        for make in OBJECTS.values():
            assert_planned(msp.compile(net, particles=50, novelty=make(), **options))
    # (Was: the optimal proposal per-node.) Its blocks stacked per configuration, as under a hooked detector.
    optimal = msp.compile(net, particles=50, proposal="optimal", rao_blackwellize=False, novelty=Tempering())
    assert optimal.engine.novelty_plan.optimal and optimal.engine.novelty_plan.blocks[1].varies


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("name", sorted(OBJECTS))
@pytest.mark.parametrize("build", [reaching.build, per_goal_reaching], ids=["shared", "per-goal"])
def test_rao_blackwellised_objects_give_the_per_node_engines_filter(build, name):
    targets, z = feints(4)
    options = dict(particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    planned = msp.compile(build(targets), novelty=OBJECTS[name](), **options)
    reference = msp.compile_reference(build(targets), novelty=OBJECTS[name](), **options)
    assert_planned(planned)
    assert planned.engine.novelty_plan.per_particle and isinstance(reference.engine, SMCEngine)
    result, expected = planned.run({"z": z}), reference.run({"z": z})
    assert (int(result.diagnostics.injected.sum()) > 0) == name.startswith("delegating")
    if name == "tempering":   # no score given on any frame: neither result has the traces
        assert not {"novelty_score", "novelty_fired"} & (set(result.extras) | set(expected.extras))
        empty = torch.zeros(0)
        result.extras["novelty_score"] = expected.extras["novelty_score"] = empty   # (the rest compared below)
    assert_same_filter(result, expected)
    assert len(result.injections) == len(expected.injections)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")   # (bootstrap, tempered weights)
def test_online_steps_carry_the_info_and_give_the_bits_of_a_run():
    targets, z = feints(2)
    smc = msp.compile(reaching.build(targets), particles=100, seed=3, proposal="bootstrap", rao_blackwellize=False,
                      novelty=Tempering())
    state = smc.init()
    for t in range(z.shape[1]):
        state = smc.step(state, {"z": z[:, t]})
        if t == 9:
            state = pickle.loads(pickle.dumps(state))
        assert state.info.novelty_memory == {"tempering_count": t + 1}
    result = smc.run({"z": z})
    assert torch.equal(state.log_evidence, result.log_evidence)
    assert torch.equal(state.marginal("i"), result.marginal("i")[:, -1])
    assert result.injections == [] and "novelty_fired" not in result.extras   # (as the per-node results)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_bootstrap_objects_match_the_per_node_engine():
    """48 three-target feints, bootstrap, ``Delegating`` forced to inject every 5th frame with mass 0.05 (measured:
    log-evidence -0.0001 +- 14.7 apart, p(final goal) 0.022 +- 0.026, the same 9 injections per clip)."""
    report = _engines_agree("bootstrap", Delegating(**FORCED))
    assert report["injections"][:2] == (0.0, 0.0) and report["injections"][2] == 9


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_comparison_catches_an_engine_that_forgets_the_info(monkeypatch):
    """Power: not carrying the returned info to the next frame (the detector's memory, its refractory counter
    among it, lost) makes the forced detector fire every frame: measured 44 injections per clip against 9 (the
    schedule is deterministic: no spread), the log-evidence 2.3 standard errors off."""
    original = fused_hooks.duck_step

    def forgetful(plan, buffers, log_weights, particles, new_log_weights, info, track, generator=None):
        fired = original(plan, buffers, log_weights, particles, new_log_weights, info, track, generator)
        track.memory = None
        return fired

    monkeypatch.setattr(fused_hooks, "duck_step", forgetful)
    with pytest.raises(AssertionError, match="log_evidence|final_goal|injections"):
        _engines_agree("bootstrap", Delegating(**FORCED))


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_optimal_objects_match_the_per_node_engine():
    """The optimal proposal (SQMC, shared block): ``Delegating`` forced to replace half the particles every other frame
    with mass 0.5, and ``Tempering`` (its weights flattened every third frame, nothing drawn), on 48 feints within
    4 standard errors (``test_novelty_hooks_optimal.hooked_engines_agree``)."""
    heavy = hooked_engines_agree(reaching.build, lambda: Delegating(**HEAVY), True)
    assert heavy["injections"][2] == 20
    hooked_engines_agree(reaching.build, Tempering, True)
