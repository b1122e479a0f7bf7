"""Novelty detection and rejuvenation (issue 5; §2.3, eqs. 4-6 of the paper).

Tiers: the formulas against independent computations (eq. 4's normaliser, eq. 6
against torch's KL, the observation mapping against H m + b); rejuvenation as a
proper importance-sampling estimate of its defensive mixture, with a broken
injector shown to fail the same check; the engine hook (no-op when silent,
records, resume, any DBN); a quick recovery check; the acceptance figures @slow.
"""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import Particles
from motorsim_ppl.models import demonstrators, reaching

METHODS = ["bootstrap", "optimal", "rao_blackwell"]


def _compile(net, method, reference=False, **options):
    choice = {"rao_blackwellize": True} if method == "rao_blackwell" else {"proposal": method}
    return (msp.compile_reference if reference else msp.compile)(net, **choice, **options)


def _toy(context_rules=True):
    """A DBN with other names: context ``ctx`` restricts goal ``g``; 1-D state ``pos``; observation ``obs``."""
    net = msp.DBN("toy-novelty")
    net.node("ctx", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    table = [[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]] if context_rules else [[1 / 3] * 3] * 2
    net.node("g", msp.Discrete(3), init=cpd.Table(table, given=["ctx"]), cpd=cpd.Persist())
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.1),
             cpd=cpd.LinearGaussian([0.9], bias=[[-0.2], [0.0], [0.2]], scale=0.05, given=["pos[t-1]", "g"]))
    net.node("obs", msp.Real(1), cpd=cpd.Gaussian(0.05, given=["pos"]), observed=True)
    return net


# -- formulas ---------------------------------------------------------------------------------
def test_eq4_with_equal_weights_is_the_unbiased_sample_covariance():
    generator = torch.Generator().manual_seed(0)
    points = torch.randn(3, 7, 2, dtype=torch.float64, generator=generator)
    log_weights = torch.full((3, 7), -math.log(7), dtype=torch.float64)
    mean, cov = novelty.weighted_gaussian(log_weights, points, torch.zeros(3, 7, 2, 2, dtype=torch.float64))
    for b in range(3):
        assert torch.allclose(mean[b], points[b].mean(0), atol=1e-12)
        assert torch.allclose(cov[b], torch.cov(points[b].T), atol=1e-12)   # the 1/(N-1) factor


def test_eq4_adds_the_carried_covariances_of_rao_blackwellised_particles():
    means = torch.tensor([[[0.0], [2.0]]], dtype=torch.float64)
    covs = torch.tensor([[[[1.0]], [[3.0]]]], dtype=torch.float64)
    log_weights = torch.log(torch.tensor([[0.25, 0.75]], dtype=torch.float64))
    mean, cov = novelty.weighted_gaussian(log_weights, means, covs)
    spread = (0.25 * 1.5**2 + 0.75 * 0.5**2) / (1 - 0.25**2 - 0.75**2)
    assert mean.item() == pytest.approx(1.5)
    assert cov.item() == pytest.approx(spread + 0.25 * 1.0 + 0.75 * 3.0)


def test_eq6_matches_torch_kl_divergence():
    generator = torch.Generator().manual_seed(1)
    a = torch.randn(5, 3, 3, dtype=torch.float64, generator=generator)
    b = torch.randn(5, 3, 3, dtype=torch.float64, generator=generator)
    cov_p, cov_q = a @ a.mT + 0.1 * torch.eye(3), b @ b.mT + 0.1 * torch.eye(3)
    mean_p, mean_q = torch.randn(5, 3, dtype=torch.float64, generator=generator), torch.randn(5, 3, dtype=torch.float64)
    expected = torch.distributions.kl_divergence(torch.distributions.MultivariateNormal(mean_p, cov_p),
                                                 torch.distributions.MultivariateNormal(mean_q, cov_q))
    assert torch.allclose(novelty.gaussian_kl(mean_p, cov_p, mean_q, cov_q), expected, atol=1e-10)
    assert torch.allclose(novelty.gaussian_kl(mean_p, cov_p, mean_p, cov_p), torch.zeros(5, dtype=torch.float64),
                          atol=1e-10)


def test_observation_space_goes_through_the_observation_model():
    """z = H x + b + noise with a 2-D state seen through a 1-D sensor: N_x maps to H m + b, H V H^T + R."""
    net = msp.DBN("sensor")
    net.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.3),
             cpd=cpd.LinearGaussian([1.0], bias=[[0.1, 0.0], [-0.1, 0.0]], scale=0.1, given=["x[t-1]", "i"]))
    H, b = torch.tensor([[2.0, -1.0]]), torch.tensor([0.5])
    net.node("z", msp.Real(1), cpd=cpd.LinearGaussian([H], bias=b, scale=0.2, given=["x"]), observed=True)
    for method in ("bootstrap", "rao_blackwell"):
        smc = _compile(net, method, particles=50, seed=0, reference=True)   # the binding reads its program
        state = smc.step(smc.step(smc.init(), {"z": torch.tensor([0.3])}), {"z": torch.tensor([0.1])})
        binding = novelty.bind(smc.program)
        mean, cov = novelty.state_moments(state.particles, binding.states)
        got_mean, got_cov = novelty.predicted_observations(binding, state.particles, mean, cov)
        H64 = H.double()
        assert torch.allclose(got_mean, (mean @ H64.T) + 0.5, atol=1e-6)
        assert torch.allclose(got_cov, H64 @ cov @ H64.T + 0.04, atol=1e-6)
        assert (cov.abs().sum() > 0) == (method == "rao_blackwell")


# -- rejuvenation is a proper estimate of its defensive mixture ---------------------------------
def _mixture_check(inject):
    """Weighted estimates of ``p(i = k)`` and ``E[x]`` after injection vs the mixture's exact values.

    The pre-injection system is 40,000 particles with known weights; the targets are
    ``(1 - a) pi(k) + a p(k | c)`` and ``(1 - a) E_pi[x] + a mu_x``. Tolerance: 5 sigma of
    a multinomial estimate with the system's own effective sample size (systematic
    thinning has lower variance, so the bound is conservative).
    """
    generator = torch.Generator().manual_seed(3)
    num, card, mass, fraction = 40_000, 3, 0.1, 0.5
    action = torch.randint(0, 2, (1, num), generator=generator)           # pi puts no mass on action 2
    x = torch.randn(1, num, 1, generator=generator) + action.unsqueeze(-1).float()
    log_weights = torch.log_softmax(torch.randn(1, num, dtype=torch.float64, generator=generator), -1)
    particles = Particles({"i": action, "x": x})
    prior = cpd.Table([0.2, 0.3, 0.5])
    prior.bind("i", msp.Discrete(card))
    binding = novelty.Binding(("i",), {"i": prior}, {"i": card}, ("x",), ())
    state_mean, state_cov = novelty.weighted_gaussian(log_weights, x.double(), torch.zeros(1, num, 1, 1).double())
    new, new_log = inject(binding, particles, log_weights, torch.tensor([True]), int(fraction * num), mass,
                          state_mean, state_cov, generator)
    weights, old = torch.exp(new_log[0]), torch.exp(log_weights[0])
    ess = 1.0 / float((weights * weights).sum())
    for k in range(card):
        exact = (1 - mass) * float(old[action[0] == k].sum()) + mass * float(prior.table[k])
        estimate = float(weights[new.values["i"][0] == k].sum())
        assert abs(estimate - exact) < 5 * math.sqrt(exact * (1 - exact) / ess), (k, estimate, exact)
    exact_mean = float(state_mean[0, 0])           # (1 - a) E_pi[x] + a mu_x with mu_x = E_pi[x]
    estimate = float((weights * new.values["x"][0, :, 0].double()).sum())
    spread = float(state_cov[0, 0, 0]) ** 0.5
    assert abs(estimate - exact_mean) < 5 * spread / math.sqrt(ess)


def test_rejuvenation_is_a_proper_estimate_of_the_defensive_mixture():
    _mixture_check(novelty.rejuvenate)


def test_mixture_check_catches_injected_particles_given_the_survivors_weight():
    """Power: an injector that forgets the mass (every particle 1/P) overweights the injected draws."""
    def broken(*args):
        particles, log_weights = novelty.rejuvenate(*args)
        return particles, torch.full_like(log_weights, -math.log(log_weights.shape[1]))

    with pytest.raises(AssertionError):
        _mixture_check(broken)


def test_constant_injection_keeps_the_exact_log_evidence_when_the_belief_is_exact():
    """One goal, Rao-Blackwellised: every particle carries the exact Kalman posterior, so N_x is it and an
    injection at every frame changes nothing; the log-evidence stays the Kalman filter's (float32 round-off)."""
    targets = demonstrators.layout(1)
    net = reaching.build(targets)
    clip = demonstrators.human_reach(targets, 0, seed=4, frames=20)
    always = novelty.KLNovelty(threshold=-math.inf, fraction=0.3)
    result = _compile(net, "rao_blackwell", particles=20, novelty=always).run({"z": clip.z})
    exact = msp.exact(net).run({"z": clip.z})
    assert len(result.injections) == 19                       # every frame but frame 0
    assert float(result.log_evidence) == pytest.approx(float(exact.log_evidence), abs=1e-3)

    class Inflated(novelty.KLNovelty):                            # power: a wrong state law for the injected
        def belief(self, *args):
            belief, mean, cov = super().belief(*args)
            return belief, mean + 0.05, cov * 100

    wrong = _compile(net, "rao_blackwell", particles=20, novelty=Inflated(threshold=-math.inf, fraction=0.3))
    assert abs(float(wrong.run({"z": clip.z}).log_evidence) - float(exact.log_evidence)) > 1.0


# -- the engine hook ----------------------------------------------------------------------------
@pytest.mark.parametrize("method", METHODS)
def test_a_silent_detector_changes_nothing(method):
    targets = demonstrators.layout(3)
    net = reaching.build(targets)
    clip = demonstrators.human_reach(targets, 1, switch_to=2, seed=5, frames=25)
    # Compared with the plain filter on the same engine (the planned kernels draw other bits than the per-node
    # engine; every method with a detector runs on the planned one).
    engines = {}
    for name, detector in novelty.DETECTORS.items():
        smc = _compile(net, method, particles=64, seed=2, novelty=detector(threshold=math.inf))
        backend = "fused" if isinstance(smc.engine, FusedEngine) else "generic"
        engines[backend] = True
        plain = _compile(net, method, particles=64, seed=2, reference=backend == "generic").run({"z": clip.z})
        silent = smc.run({"z": clip.z})
        assert torch.equal(silent.marginal("i"), plain.marginal("i")), name
        assert float(silent.log_evidence) == float(plain.log_evidence)
        assert silent.injections == []
        assert silent.extras["novelty_score"].shape == (1, 25)
        assert bool(torch.isfinite(silent.extras["novelty_score"][0, 1:]).all()), name
    assert list(engines) == ["fused"]


@pytest.mark.parametrize("method", METHODS)
def test_injections_are_recorded_and_reallocate_particles(method):
    targets = demonstrators.layout(3)
    net = reaching.build(targets)
    clip = demonstrators.human_reach(targets, 0, seed=6, frames=30)
    forced = novelty.KLNovelty(threshold=-math.inf, fraction=0.25, refractory=10)
    result = _compile(net, method, particles=80, seed=1, novelty=forced).run({"z": clip.z})
    frames = [record["frame"] for record in result.injections]
    assert frames == [1, 12, 23]                      # refractory: silent for 10 frames after each injection
    for record in result.injections:
        assert record["particles"] == 20 and record["stream"] == 0 and record["detector"] == "kl"
        assert math.isfinite(record["score"])
    fired = result.extras["novelty_fired"][0]
    assert fired.nonzero().flatten().tolist() == frames
    active = result.active_models("i")
    assert all(int(active[f]) == 3 for f in frames)      # p(i | c) is uniform: every goal gets particles back
    if method != "rao_blackwell":                        # sampled states lose goals between injections
        assert int(active[22]) < 3
    assert bool(torch.isfinite(result.log_evidence))


def test_redraws_follow_the_context_and_any_node_names():
    """Injected goals come from p(g | ctx) of the host particle: ctx 0 never gets goal 2, ctx 1 never goal 0."""
    net = _toy()
    for method in ("bootstrap", "rao_blackwell"):
        always = novelty.KLNovelty(threshold=-math.inf, fraction=0.5, actions=["g"], states=["pos"])
        smc = _compile(net, method, particles=400, seed=0, novelty=always)
        state = smc.init()
        for value in (0.0, 0.1, 0.25):
            state = smc.step(state, {"obs": torch.tensor([value])})
        context, goal = state.values["ctx"][0], state.values["g"][0]
        assert len(state.info["injections"]) == 1
        assert not bool(((context == 0) & (goal == 2)).any()) and not bool(((context == 1) & (goal == 0)).any())
        assert set(goal.tolist()) == {0, 1, 2}


def test_bad_names_and_settings_raise_model_errors():
    net = reaching.build(demonstrators.layout(2))
    z = torch.zeros(3, 2)
    with pytest.raises(msp.ModelError, match="'goal'.*actions"):
        msp.compile(net, particles=10, novelty=novelty.KLNovelty(actions=["goal"])).run({"z": z})
    with pytest.raises(msp.ModelError, match="'u2'.*states"):
        msp.compile(net, particles=10, novelty=novelty.KLNovelty(states="u2")).run({"z": z})
    with pytest.raises(msp.ModelError, match="no observed node depends"):
        msp.compile(net, particles=10, novelty=novelty.KLNovelty(states=["u"])).run({"z": z})
    with pytest.raises(msp.ModelError, match="fraction"):
        novelty.KLNovelty(fraction=1.0)
    with pytest.raises(msp.ModelError, match="mass"):
        novelty.SurpriseNovelty(mass=0.0)
    with pytest.raises(msp.ModelError, match="threshold"):
        novelty.ESSNovelty(threshold=float("nan"))


def test_missing_frames_never_fire():
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, switch_to=1, seed=7, frames=20)
    z = clip.z.clone()
    z[5:12] = float("nan")
    result = msp.compile(reaching.build(targets), particles=50,
                         novelty=novelty.KLNovelty(threshold=-math.inf)).run({"z": z})
    fired = result.extras["novelty_fired"][0]
    assert not bool(fired[5:12].any()) and bool(fired[1:5].all())
    assert bool(torch.isnan(result.extras["novelty_score"][0, 5:12]).all())


def test_online_state_with_novelty_pickles_and_resumes_bit_identically():
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, switch_to=1, seed=8, frames=24)
    smc = msp.compile(reaching.build(targets), particles=60, novelty=novelty.SurpriseNovelty(threshold=0.5))
    state = smc.init()
    for t in range(12):
        state = smc.step(state, {"z": clip.z[t]})
    resumed = pickle.loads(pickle.dumps(state))
    for t in range(12, 24):
        state = smc.step(state, {"z": clip.z[t]})
        resumed = smc.step(resumed, {"z": clip.z[t]})
    assert torch.equal(state.marginal("i"), resumed.marginal("i"))
    assert torch.equal(state.log_evidence, resumed.log_evidence)


def test_inference_package_does_not_import_graph():
    import inspect

    source = inspect.getsource(novelty)
    assert "graph" not in "".join(line for line in source.splitlines() if line.startswith(("import", "from")))


# -- recovery -------------------------------------------------------------------------------------
def _feints(num_targets, count, seed, frames=55, switch=True):
    return demonstrators.clip_set(num_targets, count, switch, seed, frames)


def _last_correct(result, clips):
    return [r.last is not None and r.last.action == c.final_goal
            for r, c in zip(msp.recognize(result.marginal("i")), clips)]


@pytest.mark.stat
def test_default_kl_novelty_recovers_two_target_feints_that_a_plain_filter_misses():
    """8 bootstrap feints between 2 targets: the plain filter (power) ends on the old goal in most."""
    targets, clips = _feints(2, 8, seed=11, frames=45)
    z = torch.stack([c.z for c in clips])
    with pytest.warns(msp.DegeneracyWarning, match="stream 0"):   # the plain filter loses the switched goal
        plain = msp.compile(reaching.build(targets), particles=200, proposal="bootstrap", seed=0).run({"z": z})
    rescued = msp.compile(reaching.build(targets), particles=200, proposal="bootstrap", seed=0,
                          novelty=novelty.KLNovelty()).run({"z": z})
    assert sum(_last_correct(rescued, clips)) >= 7
    assert sum(_last_correct(plain, clips)) <= 3
    assert len(rescued.injections) >= 8


def _acceptance(num_targets, method, frames, count=60):
    targets, feints = _feints(num_targets, count, seed=21, frames=frames)
    _, statics = _feints(num_targets, count, seed=22, frames=frames, switch=False)
    make = lambda seed: _compile(reaching.build(targets), method, particles=500, seed=seed,   # noqa: E731
                                 novelty=novelty.KLNovelty())
    feint = make(0).run({"z": torch.stack([c.z for c in feints])})
    static = make(1).run({"z": torch.stack([c.z for c in statics])})
    false_alarms = float(static.extras["novelty_fired"][:, 1:].double().mean())
    return np.mean(_last_correct(feint, feints)), np.mean(_last_correct(static, statics)), false_alarms


@pytest.mark.slow
# Feints at 60 clips: some bootstrap streams lose the track for a few frames before an injection rescues them
# (DegeneracyWarning, rightly); the figures are measured with those streams included.
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("num_targets", [2, 5])
def test_acceptance_figures(method, num_targets):
    """Issue 5 with KLNovelty() on 60 + 60 clips of 55 frames (seeds apart from the benchmark's).

    Two targets must meet the issue's 0.90 recovery; five targets are held to the
    benchmark's figure (100 clips: 0.77 RB, 0.71 optimal, 0.54 bootstrap) less ~2
    binomial standard errors at 60 clips -- the static-goal recognizer's own limit
    there (docs/novelty.md). Every setting: static accuracy >= 0.85, < 5% false alarms.
    """
    recovery, accuracy, false_alarms = _acceptance(num_targets, method, frames=55)
    floor = 0.9 if num_targets == 2 else {"bootstrap": 0.4, "optimal": 0.58, "rao_blackwell": 0.64}[method]
    assert recovery >= floor and accuracy >= 0.85 and false_alarms < 0.05, (recovery, accuracy, false_alarms)


@pytest.mark.slow
def test_five_target_feints_are_recovered_once_the_rest_at_the_new_goal_is_seen():
    """75 frames (about 1 s of rest after the correction): the benchmark's 0.92 less ~2 standard errors."""
    recovery, accuracy, false_alarms = _acceptance(5, "rao_blackwell", frames=75)
    assert recovery >= 0.85 and accuracy >= 0.85 and false_alarms < 0.05, (recovery, accuracy, false_alarms)
