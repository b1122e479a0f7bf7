"""Detectors whose observation model or redraw has no planned form, on the planned kernels.

``novelty_plan.plan_novelty`` writes a detector as matrices ``z = H x + b + N(0, R)`` and flat-CDF redraws. An
observation of the state that reads another parent, a lagged parent or has no ``linear_form`` (``Fn``), or an
action whose slice-0 CPD is not ``Table``/``Sticky``, has no such form: the detector then runs its own ``apply``
on the buffers viewed as particles (``inference/fused_hooks.py``), the per-node engine's code on the planned
state. Rao-Blackwellised in float64 at one seed that is the per-node engine's filter (1e-9); with the bootstrap
both engines draw other numbers, so the paired difference over 48 clips must lie within 4 standard errors.
"""
from __future__ import annotations

import math

import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import fused_hooks, novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine

FORCED = dict(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.05)   # injects at frames 1, 6, 11, ...
TABLE = [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]]   # p(g | ctx): ctx 0 never has goal 2, ctx 1 never goal 0


def toy(observation: str = "other", redraw: str = "table", switching: bool = False, noise: float = 0.15):
    """Context ``ctx``, goal ``g`` (``p(g | ctx)``: a ``Table``, or the same as an ``Fn``), 1-D ``pos`` drifting to
    the goal's side, observed as ``obs``: ``"other"`` reads ``g`` too (a bias per goal), ``"lag"`` reads ``pos`` and
    ``pos[t-1]``, ``"fn"`` is an ``Fn`` (no ``linear_form``), ``"plain"`` is ``Gaussian(given=[pos])``.
    ``switching``: the goal ``Sticky`` (to simulate feints), else ``Persist``."""
    net = msp.DBN("toy-unplanned")
    net.node("ctx", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    if redraw == "fn":
        probs = torch.tensor(TABLE)
        first = cpd.Fn(lambda ctx: torch.distributions.Categorical(probs=probs[ctx]), given=["ctx"])
    else:
        first = cpd.Table(TABLE, given=["ctx"])
    net.node("g", msp.Discrete(3), init=first, cpd=cpd.Sticky(0.93) if switching else cpd.Persist())
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.1),
             cpd=cpd.LinearGaussian([0.9], bias=[[-0.2], [0.0], [0.2]], scale=0.05, given=["pos[t-1]", "g"]))
    if observation == "other":
        model = cpd.LinearGaussian([1.0], bias=[[0.0], [0.1], [-0.1]], scale=noise, given=["pos", "g"])
    elif observation == "lag":
        model = cpd.LinearGaussian([1.0, 0.5], bias=[0.0], scale=noise, given=["pos", "pos[t-1]"])
    elif observation == "fn":
        model = cpd.Fn(lambda x: torch.distributions.Independent(torch.distributions.Normal(x, noise), 1),
                       given=["pos"])
    else:
        model = cpd.Gaussian(noise, given=["pos"])
    net.node("obs", msp.Real(1), cpd=model, observed=True)
    return net


def detector(**options):
    return novelty.KLNovelty(actions="g", states="pos", **options)


def feints(observation: str, count: int, dtype=torch.float32) -> torch.Tensor:
    """``(count, 40, 1)`` observations simulated with the goal switching."""
    return msp.simulate(toy(observation, switching=True), 40, streams=count, seed=5)["obs"].to(dtype)


def assert_planned_hooks(smc) -> None:
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
    assert smc.engine.novelty_plan.hooks


@pytest.mark.parametrize("observation", ["other", "lag", "fn"])
@pytest.mark.parametrize("redraw", ["table", "fn"])
def test_unplanned_observations_and_redraws_choose_the_planned_kernels(observation, redraw):
    net = toy(observation, redraw)
    smc = msp.compile(net, particles=50, proposal="bootstrap", rao_blackwellize=False, novelty=detector())
    assert_planned_hooks(smc)
    # The planned detector itself where both have a planned form (the default rule, no hooks).
    assert not msp.compile(toy("plain"), particles=50, proposal="bootstrap", rao_blackwellize=False,
                           novelty=detector()).engine.novelty_plan.hooks
    # Optimal and Rao-Blackwellised (a ``Fn`` observation has no block at all): planned, an observed node of the
    # block reading pos[t-1] too (``test_block_lagged_observation.py`` checks it against the per-node engine).
    if observation != "fn":
        for options in (dict(proposal="optimal", rao_blackwellize=False), dict(rao_blackwellize=True)):
            smc = msp.compile(net, particles=50, novelty=detector(), **options)
            assert isinstance(smc.engine, FusedEngine)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("redraw", ["table", "fn"])
@pytest.mark.parametrize("options", [FORCED, dict(threshold=0.43)], ids=["forced", "threshold"])
def test_rao_blackwellised_observation_reading_another_parent_gives_the_per_node_filter(redraw, options):
    """The observation reads the goal (a bias per goal), Rao-Blackwellised in float64 at one seed: the blocks are
    planned per particle (``carry_per_particle``) and the hooks run the per-node code on them, so both engines
    give the same filter, injections included."""
    z = feints("other", 6, torch.float64)
    settings = dict(particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64, novelty=detector(**options))
    planned = msp.compile(toy("other", redraw), **settings)
    reference = msp.compile_reference(toy("other", redraw), **settings)
    assert_planned_hooks(planned)
    assert planned.engine.novelty_plan.per_particle and isinstance(reference.engine, SMCEngine)
    result, expected = planned.run({"obs": z}), reference.run({"obs": z})
    assert int(result.diagnostics.injected.sum()) > 0
    torch.testing.assert_close(result.log_evidence, expected.log_evidence, rtol=0, atol=1e-9)
    torch.testing.assert_close(result.marginal("g"), expected.marginal("g"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("pos"), expected.mean("pos"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("pos"), expected.cov("pos"), rtol=0, atol=1e-9)
    assert torch.equal(result.diagnostics.injected, expected.diagnostics.injected)


def bootstrap_engines_agree(observation: str, redraw: str, options: dict, count=48, sigmas=4.0,
                            proposal="bootstrap") -> dict:
    """Both engines, bootstrap (or ``proposal``), on the same 48 feints; per statistic (log-evidence, p(goal 2) over
    the last 10 frames, injections) the paired difference across streams within ``sigmas`` standard errors of its
    spread."""
    z = feints(observation, count)
    settings = dict(particles=200, proposal=proposal, rao_blackwellize=False)
    planned = msp.compile(toy(observation, redraw), seed=0, novelty=detector(**options), **settings)
    reference = msp.compile_reference(toy(observation, redraw), seed=1, novelty=detector(**options), **settings)
    assert_planned_hooks(planned)
    assert isinstance(reference.engine, SMCEngine)
    report = {}
    results = planned.run({"obs": z}), reference.run({"obs": z})
    stats = [{"log_evidence": r.log_evidence.double(), "goal": r.marginal("g")[:, -10:, 2].double().mean(1),
              "injections": r.diagnostics.injected.double().sum(-1)} for r in results]
    for name in stats[0]:
        difference = stats[0][name] - stats[1][name]
        error = float(difference.std()) / math.sqrt(count)
        report[name] = (float(difference.mean()), error, float(stats[0][name].mean()))
        assert abs(float(difference.mean())) <= sigmas * max(error, 1e-12), (name, report)
    return report


CASES = [("other", "table"), ("lag", "table"), ("fn", "fn")]


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("redraw", ["table", "fn"])
def test_optimal_unplanned_detectors_match_the_per_node_engine(redraw):
    """The optimal proposal (SQMC), the observation reading the goal: the hooks path with the blocks stacked per
    configuration (``fused_hooks.write_back_optimal``), forced and at a threshold. Measured (Table, Fn redraw):
    log-evidence 0.64 +- 0.57, 0.28 +- 0.84 apart (forced), 0.20 +- 0.25, 0.38 +- 0.45 (threshold 0.44)."""
    forced = bootstrap_engines_agree("other", redraw, FORCED, proposal="optimal")
    assert forced["injections"][2] == 8
    assert bootstrap_engines_agree("other", redraw, dict(threshold=0.44), proposal="optimal")["injections"][2] > 1


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("observation,redraw", CASES, ids=["other-parent", "lagged", "fn-and-fn-redraw"])
def test_bootstrap_unplanned_detectors_match_the_per_node_engine(observation, redraw):
    """A detector forced to inject every 5th frame with mass 0.05 (the injection law in every statistic, the same
    schedule on both engines). Measured: log-evidence -0.47 +- 0.63, 1.7 +- 1.2, 0.04 +- 0.35 apart; p(goal 2)
    -0.0014 +- 0.0015, -0.0045 +- 0.0037, 0.0034 +- 0.0033."""
    report = bootstrap_engines_agree(observation, redraw, FORCED)
    assert report["injections"][:2] == (0.0, 0.0) and report["injections"][2] == 8


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_comparison_catches_a_hooks_path_that_drops_the_injected_particles(monkeypatch):
    """Power: a write-back that keeps the particles as they were (the injection's weights on the wrong
    particles): measured 5.6, 6.7 and 5.4 standard errors off in log-evidence (the three cases above)."""
    monkeypatch.setattr(fused_hooks, "write_back", lambda program, buffers, particles, *rest: None)
    with pytest.raises(AssertionError, match="log_evidence|goal"):
        bootstrap_engines_agree("other", "table", FORCED)
