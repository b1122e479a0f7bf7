"""Novelty detection and rejuvenation on the planned kernels (``inference/fused_novelty.py``).

Tiers: the planned KL score against the detector's own formulas (eqs. 4-6) at 1e-9; the planned
engine against the per-node engine on feints, statistic by statistic, with a bound from the
Monte Carlo spread across streams (and the same comparison failing on a broken injection); the
detector protocol (custom ``score``/``reset``, memory, refusals); run against step, bit for bit.
"""
from __future__ import annotations

import math
import pickle
from dataclasses import dataclass

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import fused_novelty, novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import demonstrators, reaching


def _toy():
    """Other names than reaching's: context ``ctx`` restricts goal ``g`` (``p(g | ctx)``); 1-D ``pos``; ``obs``."""
    net = msp.DBN("toy-novelty")
    net.node("ctx", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("g", msp.Discrete(3), init=cpd.Table([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]], given=["ctx"]),
             cpd=cpd.Persist())
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.1),
             cpd=cpd.LinearGaussian([0.9], bias=[[-0.2], [0.0], [0.2]], scale=0.05, given=["pos[t-1]", "g"]))
    net.node("obs", msp.Real(1), cpd=cpd.Gaussian(0.05, given=["pos"]), observed=True)
    return net


def _options(method):
    return {"rao_blackwellize": True} if method == "rao_blackwell" else {"proposal": method,
                                                                         "rao_blackwellize": False}


# -- the planned score is the detector's formula -----------------------------------------------------
def _captured_frames(smc, observations, frames):
    """``(real, block cov, data, log_weights, weights, moments, square_sum)`` at ``frames``, copied."""
    captured = {}
    original = fused_novelty.novelty_step

    def spy(plan, buffers, t, data, log_weights, previous, weights, increment, generator, track, moments=None,
            square_sum=None):
        if t in frames:
            real = buffers.real[buffers.index[0]].clone()
            cov = None if buffers.cov is None else buffers.cov.copy()
            if buffers.posterior is not None and plan.optimal:   # the optimal proposal's posterior, to draw
                cov = buffers.posterior.posterior.copy()
            captured[t] = (real, cov, data, log_weights.clone(), weights.clone(),
                           None if moments is None else moments.clone(), square_sum)
        return original(plan, buffers, t, data, log_weights, previous, weights, increment, generator, track,
                        moments, square_sum)

    import motorsim_ppl.inference.fused as fused

    fused.novelty_step = spy
    try:
        smc.run(observations)
    finally:
        fused.novelty_step = original
    return captured


@pytest.mark.parametrize("method", ["bootstrap", "optimal", "rao_blackwell"])
@pytest.mark.parametrize("streams", [1, 3])
def test_planned_kl_score_is_the_detectors_formula(method, streams):
    """``kl_score`` (Python floats for one 2-D stream, arrays otherwise; from the engine's summary moments or its
    own) against ``KLNovelty.score`` on the ``Belief`` of the same buffers (``weighted_gaussian``,
    ``observation_gaussian``, ``gaussian_kl``)."""
    targets = demonstrators.layout(3)
    z = torch.stack([demonstrators.human_reach(targets, k % 3, switch_to=(k + 1) % 3, seed=k, frames=20).z
                     for k in range(streams)])
    z[0, 7, 1] = math.nan                          # a frame with a missing coordinate: no verdict there
    smc = msp.compile(reaching.build(targets), particles=128, seed=0, novelty=novelty.KLNovelty(),
                      **_options(method))
    plan = smc.engine.novelty_plan
    assert plan.fast and isinstance(smc.engine, FusedEngine)
    captured = _captured_frames(smc, {"z": z if streams > 1 else z[0]}, frames={1, 5, 7, 15})
    for real, cov, data, log_weights, weights, moments, square_sum in captured.values():
        observation, present = fused_novelty.observed(plan, data)

        class Held:   # the buffers' field the belief reads
            pass

        held = Held()
        held.cov = cov
        held.posterior = type("Frame", (), {"posterior": cov})() if plan.optimal else None
        V = fused_novelty.shared_cov(plan, held)
        own = fused_novelty.kl_score(plan, real.numpy(), weights.numpy(), observation, present, V)
        engines = fused_novelty.kl_score(plan, real.numpy(), weights.numpy(), observation, present, V, moments,
                                         square_sum)
        means = fused_novelty.state_means(plan, real).double()
        belief = fused_novelty.frame_belief(plan, means, log_weights, log_weights, observation, present,
                                            torch.zeros(streams, dtype=torch.float64), V)
        reference, _ = novelty.KLNovelty().score(belief, None)
        for planned in (np.atleast_1d(own), np.atleast_1d(engines)):
            np.testing.assert_allclose(planned[present], reference.numpy()[present], rtol=1e-9, atol=1e-12)


# -- the planned engine against the per-node engine -----------------------------------------------------
def _per_stream(result, clips):
    """Per-stream statistics ``(B,)``: log-evidence, mean p(final goal) over the last 10 frames, injections."""
    final = torch.tensor([c.final_goal for c in clips])
    marginal = result.marginal("i")                                            # (B, T, K)
    last = marginal[:, -10:].gather(2, final.view(-1, 1, 1).expand(-1, 10, 1))[..., 0].mean(1)
    fired = result.diagnostics.injected.double().sum(-1)
    return {"log_evidence": result.log_evidence.double(), "final_goal": last.double(), "injections": fired}


def _engines_agree(method, detector, count=48, frames=45, particles=200, sigmas=4.0):
    """Both engines on the same feints; per statistic, the paired difference across streams must lie within
    ``sigmas`` standard errors (its own spread over the streams: Monte Carlo plus clip variability)."""
    targets, clips = demonstrators.clip_set(3, count, True, seed=31, frames=frames)
    z = torch.stack([c.z for c in clips])
    net = reaching.build(targets)
    planned = msp.compile(net, particles=particles, seed=0, novelty=detector, **_options(method))
    reference = msp.compile_reference(net, particles=particles, seed=1, novelty=detector, **_options(method))
    assert isinstance(planned.engine, FusedEngine) and isinstance(reference.engine, SMCEngine)
    with_planned = _per_stream(planned.run({"z": z}), clips)
    with_reference = _per_stream(reference.run({"z": z}), clips)
    report = {}
    for name in with_planned:
        difference = with_planned[name] - with_reference[name]
        error = float(difference.std()) / math.sqrt(count)
        report[name] = (float(difference.mean()), error, float(with_planned[name].mean()))
        assert abs(float(difference.mean())) <= sigmas * max(error, 1e-12), (name, report)
    return report


FORCED = dict(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.05)   # injects at frames 1, 6, 11, ...


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_planned_rao_blackwellised_injections_match_the_per_node_engine():
    """48 three-target feints with a detector forced to inject every 5th frame, the injected component given
    mass 0.05 (so survivors and injected particles weigh differently): the injection law weighs in every
    statistic, and both engines fire on the same deterministic schedule."""
    forced = _engines_agree("rao_blackwell", novelty.KLNovelty(**FORCED))
    assert forced["injections"][:2] == (0.0, 0.0) and forced["injections"][2] == 9


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_planned_novelty_with_the_optimal_proposal_fires_as_the_per_node_engine():
    """KLNovelty at its calibrated threshold with the optimal proposal (SQMC, the default) on 48 feints: the
    planned engine is chosen and fires as often as the per-node engine, with the same evidence and final goal
    (at 4 standard errors; measured 0.15 +- 0.08 injections per clip apart, 2.8 per clip)."""
    net = reaching.build(demonstrators.layout(3))
    smc = msp.compile(net, particles=50, novelty=novelty.KLNovelty(), **_options("optimal"))
    assert isinstance(smc.engine, FusedEngine) and smc.engine.novelty_plan.optimal
    assert not repr(smc).endswith("per-node engine)") and "qmc=True" in repr(smc)
    report = _engines_agree("optimal", novelty.KLNovelty())
    assert report["injections"][2] > 0.5


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_comparison_catches_an_optimal_score_without_the_posterior_covariance(monkeypatch):
    """Power: scoring the optimal proposal's belief with ``V = R`` (forgetting the posterior covariance ``P'``
    the particles are drawn from) fires twice as often: measured 5 standard errors off in log-evidence,
    14 in the injections per clip."""
    monkeypatch.setattr(fused_novelty, "shared_cov", lambda plan, buffers: plan.noise_np[None])
    with pytest.raises(AssertionError, match="log_evidence|injections"):
        _engines_agree("optimal", novelty.KLNovelty())


@pytest.mark.slow
@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("method", ["bootstrap", "optimal", "rao_blackwell"])
def test_planned_novelty_matches_the_per_node_engine(method):
    """KLNovelty at its calibrated threshold, and the forced detector, on both methods."""
    report = _engines_agree(method, novelty.KLNovelty())
    assert report["injections"][2] > 0.5        # the calibrated detector fires on feints (on both engines)
    forced = _engines_agree(method, novelty.KLNovelty(**FORCED))
    assert forced["injections"][:2] == (0.0, 0.0)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_comparison_catches_a_broken_planned_injection(monkeypatch):
    """Power: an injection that forgets the mass (every particle 1/P after it) overweights the injected
    component; measured 14 standard errors off in log-evidence, 19 in the final goal's probability."""
    original = fused_novelty.inject

    def forgetful(plan, buffers, means, log_weights, weights, fire, count, mass, generator):
        return original(plan, buffers, means, log_weights, weights, fire, count, count / log_weights.shape[1],
                        generator)

    monkeypatch.setattr(fused_novelty, "inject", forgetful)
    with pytest.raises(AssertionError, match="log_evidence"):
        _engines_agree("rao_blackwell", novelty.KLNovelty(**FORCED))


# -- the detector protocol ------------------------------------------------------------------------------
@dataclass
class StreakNovelty(novelty.NoveltyDetector):
    """A custom detector with a running memory and a reset (as in docs/guides/novelty.md)."""

    name = "streak"
    calibrated = {"bootstrap": 2.5, "rao_blackwell": 2.5}
    resets: int = 0

    def score(self, belief, memory):
        memory = dict(memory or {})
        mean, cov = novelty.weighted_gaussian(belief.log_weights, belief.predicted_mean, belief.predicted_cov)
        gap = belief.observation - mean
        distance = torch.sqrt((gap.unsqueeze(-2) @ torch.linalg.solve(cov, gap.unsqueeze(-1))).reshape(-1))
        streak = memory.get("streak", torch.zeros_like(distance))
        memory["streak"] = torch.where((distance > 1.0) & belief.present, streak + 1, torch.zeros_like(streak))
        return memory["streak"], memory

    def reset(self, memory, fired):
        self.resets += 1
        memory["streak"] = torch.where(fired, torch.zeros_like(memory["streak"]), memory["streak"])
        return memory


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")   # bootstrap, before it fires
@pytest.mark.parametrize("method", ["bootstrap", "optimal", "rao_blackwell"])
def test_custom_detectors_run_on_the_planned_kernels_with_their_memory(method):
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, switch_to=1, frames=45, seed=8)
    detector = StreakNovelty(refractory=5)
    smc = msp.compile(reaching.build(targets), particles=200, seed=0, novelty=detector, **_options(method))
    assert isinstance(smc.engine, FusedEngine) and not smc.engine.novelty_plan.fast
    result = smc.run({"z": clip.z})
    fired = result.extras["novelty_fired"][0]
    scores = result.extras["novelty_score"][0]
    assert bool(fired.any()) and detector.resets == int(fired.sum())
    frames = fired.nonzero().flatten().tolist()
    assert scores[frames[0]] == 3                  # first on the streak's 3rd frame (threshold 2.5) ...
    for t in frames:                               # ... later ones once the refractory period is over; the
        assert scores[t] >= 3 and (t + 1 >= len(scores) or scores[t + 1] <= 1)   # reset restarts the streak
    assert all(b - a > 5 for a, b in zip(frames, frames[1:]))
    assert [r["frame"] for r in result.injections] == fired.nonzero().flatten().tolist()
    assert int(result.marginal("i")[-1].argmax()) == clip.final_goal


def test_detectors_that_override_the_engine_hooks_run_planned_rao_blackwellised_and_optimal():
    # (Was: ..._stay_on_the_per_node_engine, then ..._and_per_node_optimal: tests/test_novelty_hooks_planned.py plans
    # the Rao-Blackwellised filter, tests/test_novelty_hooks_optimal.py the optimal proposal.)
    class Shifted(novelty.KLNovelty):
        def belief(self, *args):
            belief, mean, cov = super().belief(*args)
            return belief, mean + 0.01, cov

    net = reaching.build(demonstrators.layout(2))
    smc = msp.compile(net, particles=50, rao_blackwellize=True, novelty=Shifted())
    assert isinstance(smc.engine, FusedEngine) and smc.engine.novelty_plan.hooks
    assert isinstance(msp.compile(net, particles=50, proposal="optimal", novelty=Shifted()).engine, FusedEngine)
    uncalibrated = type("Plain", (novelty.NoveltyDetector,), {"score": lambda self, belief, memory: (None, {})})
    with pytest.raises(msp.ModelError, match="no threshold given"):
        msp.compile(net, particles=50, rao_blackwellize=True, novelty=uncalibrated())
    broken = type("Broken", (novelty.NoveltyDetector,), {"score": lambda self, belief, memory: (belief, None)})
    smc = msp.compile(net, particles=50, rao_blackwellize=True, novelty=broken(threshold=1.0))
    with pytest.raises(msp.ModelError, match="return a dict"):
        smc.run({"z": torch.zeros(4, 2)})


@dataclass
class Wary(novelty.KLNovelty):
    """Overrides the per-node hook ``belief()``: scores with twice the predicted covariance (fires less)."""

    def belief(self, *args):
        belief, mean, cov = super().belief(*args)
        return belief._replace(predicted_cov=belief.predicted_cov * 2.0), mean, cov


@dataclass
class Counted(novelty.KLNovelty):
    """Overrides the per-node hook ``apply()`` (here: counts its calls, then does the default)."""

    calls: int = 0

    def apply(self, *args, **kwargs):
        self.calls += 1
        return super().apply(*args, **kwargs)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_detectors_overriding_the_hooks_run_on_the_planned_bootstrap_kernels():
    """``apply`` / ``belief`` overrides run on the buffers viewed as particles (``fused_hooks.py``) for the bootstrap
    filter, every frame, run and pickled steps alike (the Rao-Blackwellised filter and the optimal proposal, whose
    hooks carry a Gaussian per particle, are planned too: tests/test_novelty_hooks_planned.py,
    tests/test_novelty_hooks_optimal.py)."""
    targets = demonstrators.layout(3)
    net = reaching.build(targets)
    z = torch.stack([demonstrators.human_reach(targets, k, switch_to=(k + 1) % 3, frames=30, seed=k).z
                     for k in range(2)])
    for detector in (Wary(), Counted(threshold=0.3, refractory=3)):
        smc = msp.compile(net, particles=100, seed=2, novelty=detector, **_options("bootstrap"))
        assert isinstance(smc.engine, FusedEngine) and smc.engine.novelty_plan.hooks
        assert not repr(smc).endswith("per-node engine)")
        result = smc.run({"z": z})
        state = smc.init()
        for t in range(z.shape[1]):
            state = smc.step(state, {"z": z[:, t]})
            if t == 9:
                state = pickle.loads(pickle.dumps(state))
            assert torch.equal(state.marginal("i"), result.marginal("i")[:, t])
        assert torch.equal(state.info["novelty_fired"], result.extras["novelty_fired"][:, -1])
        # (Was: both stay per-node.) Rao-Blackwellised, the hooks run on per-particle covariances
        # (tests/test_novelty_hooks_planned.py); the optimal proposal on its posteriors by configuration
        # (tests/test_novelty_hooks_optimal.py).
        assert isinstance(msp.compile(net, particles=50, novelty=detector, **_options("optimal")).engine, FusedEngine)
        assert isinstance(msp.compile(net, particles=50, novelty=detector, **_options("rao_blackwell")).engine,
                          FusedEngine)
    assert len(result.injections) >= 2 and detector.calls == 2 * z.shape[1]   # every frame of the run and the steps


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_a_detector_with_its_own_belief_fires_on_the_planned_kernels_as_on_the_per_node_engine():
    """48 feints, bootstrap: ``Wary``'s own belief honoured on both engines (measured 0.04 +- 0.24 injections per
    clip apart, 3.1 per clip)."""
    report = _engines_agree("bootstrap", Wary())
    assert report["injections"][2] > 0.5


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_comparison_catches_a_planned_engine_that_ignores_the_hooks(monkeypatch):
    """Power: the planned kernels scoring with their own belief instead of ``Wary``'s fire 1.7 +- 0.28 more times
    per clip than the per-node engine (6 standard errors)."""
    from motorsim_ppl.compiler import novelty_plan

    monkeypatch.setattr(novelty_plan, "overridden_hooks", lambda detector: [])
    with pytest.raises(AssertionError, match="log_evidence|injections"):
        _engines_agree("bootstrap", Wary())


def test_redraws_on_the_planned_kernels_follow_the_context():
    """Injected goals from p(g | ctx) of the host: ctx 0 never gets goal 2, ctx 1 never goal 0 (toy DBN)."""
    for method in ("bootstrap", "optimal", "rao_blackwell"):
        always = novelty.KLNovelty(threshold=-math.inf, fraction=0.5, actions=["g"], states=["pos"])
        smc = msp.compile(_toy(), particles=400, seed=0, novelty=always, **_options(method))
        assert isinstance(smc.engine, FusedEngine)
        result = smc.run({"obs": torch.tensor([[0.0], [0.1], [0.25], [0.3]])})
        assert [r["frame"] for r in result.injections] == [1, 2, 3]
        state = smc.init()
        for value in (0.0, 0.1):
            state = smc.step(state, {"obs": torch.tensor([value])})
        context, goal = state.values["ctx"][0], state.values["g"][0]
        assert not bool(((context == 0) & (goal == 2)).any()) and not bool(((context == 1) & (goal == 0)).any())
        assert set(goal.tolist()) == {0, 1, 2}


@pytest.mark.parametrize("method", ["bootstrap", "optimal", "rao_blackwell"])
def test_run_and_step_agree_bit_for_bit_with_injections(method):
    targets = demonstrators.layout(3)
    z = torch.stack([demonstrators.human_reach(targets, k, switch_to=(k + 2) % 3, frames=24, seed=k).z
                     for k in range(2)])
    detector = novelty.KLNovelty(threshold=0.1, refractory=3)
    smc = msp.compile(reaching.build(targets), particles=100, seed=3, novelty=detector, **_options(method))
    result = smc.run({"z": z})
    assert len(result.injections) >= 2
    state = smc.init()
    for t in range(24):
        state = smc.step(state, {"z": z[:, t]})
        if t == 11:
            state = pickle.loads(pickle.dumps(state))
        assert torch.equal(state.marginal("i"), result.marginal("i")[:, t])
        assert torch.equal(state.info["novelty_fired"], result.extras["novelty_fired"][:, t])
    assert torch.equal(state.log_evidence, result.log_evidence)
