"""msp.Param and msp.fit: transforms, specs, exact gradients, recovery of known parameters, bad input."""
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.learning import FitDivergedError, Objective, demonstrations
from motorsim_ppl.models import demonstrators, reaching

TARGETS = demonstrators.layout(2)
A = np.array([[0.8, 0.15, 0.05], [0.1, 0.8, 0.1], [0.2, 0.1, 0.7]])
E = np.array([[0.7, 0.2, 0.1], [0.1, 0.7, 0.2], [0.2, 0.1, 0.7]])
P0 = np.array([0.5, 0.3, 0.2])


def hmm(p0, transition, emission, wrap=lambda v: v):
    net = msp.DBN("hmm")
    net.node("h", msp.Discrete(3), init=cpd.Table(wrap(p0)), cpd=cpd.Table(wrap(transition), given=["h[t-1]"]))
    net.node("o", msp.Discrete(3), cpd=cpd.Table(wrap(emission), given=["h"]), observed=True)
    return net


def learnable_reaching(gain=1.0, sigma_i=0.3):
    return reaching.build(TARGETS, gain=msp.Param(gain), sigma_i=msp.Param(sigma_i, positive=True))


def reaching_clips(count, frames=20, gain=1.6, sigma_i=0.2):
    true = reaching.build(TARGETS, gain=gain, sigma_i=sigma_i)
    clips = [demonstrators.model_reach(true, k % 2, frames=frames, seed=k) for k in range(count)]
    return torch.stack([c.z for c in clips]).double(), torch.tensor([c.final_goal for c in clips])


def test_param_transforms_keep_values_inside_bounds():
    for param, inside in ((msp.Param(0.3, positive=True), lambda v: v > 0),
                          (msp.Param(0.9, lower=0.0, upper=1.0), lambda v: (v > 0) & (v < 1)),
                          (msp.Param(-2.0, upper=-1.0), lambda v: v < -1),
                          (msp.Param([1.0, -3.0]), lambda v: torch.ones_like(v, dtype=torch.bool))):
        assert torch.allclose(param.transform(param.unconstrained), param.value)
        far = param.unconstrained + torch.linspace(-30, 30, 7).reshape(-1, *[1] * param.unconstrained.dim())
        assert bool(inside(param.transform(far)).all())
    assert float(msp.Param(0.9, lower=0.0, upper=1.0).value) == pytest.approx(0.9, abs=1e-12)
    table = msp.Param([[0.5, 0.5, 0.0], [0.2, 0.3, 0.5]]).as_simplex()
    moved = table.transform(table.unconstrained + torch.randn(2, 3))
    assert torch.allclose(moved.sum(-1), torch.ones(2, dtype=torch.float64)) and float(moved[0, 2]) == 0.0


@pytest.mark.parametrize("make, words", [
    (lambda: msp.Param(-0.1, positive=True), "outside its bounds"),
    (lambda: msp.Param(0.0, positive=True), "outside its bounds"),
    (lambda: msp.Param(1.5, lower=0.0, upper=1.0), "outside its bounds"),
    (lambda: msp.Param(float("nan")), "finite"),
    (lambda: msp.Param(0.5, lower=1.0, upper=0.0), "lower must be < upper"),
    (lambda: cpd.Table(msp.Param([0.5, 0.6])), "summing to 1"),
    (lambda: cpd.Table(msp.Param([0.5, 0.5], positive=True)), "simplex"),
])
def test_param_outside_its_bounds_is_a_model_error(make, words):
    with pytest.raises(msp.ModelError, match=words):
        make()


def test_params_survive_save_and_load(tmp_path):
    net = msp.DBN("mixed")
    net.node("h", msp.Discrete(2), init=cpd.Table(msp.Param([0.4, 0.6])),
             cpd=cpd.Sticky(msp.Param(0.9, lower=0, upper=1)))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=msp.Param([0.1, 0.2]), scale=0.3),
             cpd=cpd.LinearGaussian([msp.Param(0.9)], bias=msp.Param(np.zeros((2, 2))),
                                    scale=msp.Param(0.2, positive=True), given=["x[t-1]", "h"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(msp.Param(0.05, positive=True), given=["x"]), observed=True)
    loaded = msp.DBN.load(net.save(tmp_path / "net.json"))
    before, after = msp.learning.learnable(net), msp.learning.learnable(loaded)
    assert list(before) == list(after) == ["h.init.probs", "h.stay", "x.init.bias", "x.weights.0", "x.bias",
                                           "x.scale", "z.scale"]
    for name in before:
        assert torch.allclose(before[name].value, after[name].value)
        assert (before[name].lower, before[name].upper, before[name].simplex) == \
               (after[name].lower, after[name].upper, after[name].simplex)
    obs = {"z": torch.randn(6, 2, dtype=torch.float64)}
    assert torch.allclose(msp.compile(net, particles=64, seed=0).run(obs).log_evidence,
                          msp.compile(loaded, particles=64, seed=0).run(obs).log_evidence)


def _finite_difference_check(objective, theta, step=1e-6):
    leaves = {n: t.clone().requires_grad_() for n, t in theta.items()}
    objective(leaves).backward()
    for name, value in theta.items():
        flat = value.reshape(-1)
        for index in range(flat.numel()):
            if not math.isfinite(float(flat[index])):
                continue
            bumped = []
            for sign in (1, -1):
                moved = flat.clone()
                moved[index] += sign * step
                bumped.append(float(objective({**theta, name: moved.reshape(value.shape)})))
            numeric = (bumped[0] - bumped[1]) / (2 * step)
            analytic = float(leaves[name].grad.reshape(-1)[index])
            assert abs(analytic - numeric) <= 1e-4 * max(abs(numeric), 1e-2), (name, index, analytic, numeric)


def test_fit_gradient_equals_finite_differences_of_the_exact_evidence():
    z, labels = reaching_clips(4, frames=12)
    for label_set in (None, {"i": labels}):
        objective = Objective(learnable_reaching(), demonstrations(learnable_reaching(), {"z": z}, label_set))
        assert objective.engine == "exact"
        _finite_difference_check(objective, {n: t + 0.1 for n, t in objective.initial().items()})
    observed = msp.simulate(hmm(P0, A, E), 15, streams=5, seed=0)
    start = hmm(np.full(3, 1 / 3), 0.5 * A + 0.5 / 3, 0.5 * E + 0.5 / 3, wrap=msp.Param)
    objective = Objective(start, demonstrations(start, {"o": observed["o"]}))
    _finite_difference_check(objective, objective.initial())


def test_labels_clamp_the_action_like_a_point_mass_prior():
    z, labels = reaching_clips(4, frames=12)
    net = learnable_reaching(1.3, 0.25)
    per_demo = Objective(net, demonstrations(net, {"z": z}, {"i": labels})).per_demonstration(
        Objective(net, demonstrations(net, {"z": z})).initial())
    for b in range(4):
        prior = np.eye(2)[int(labels[b])]
        clamped = reaching.build(TARGETS, gain=1.3, sigma_i=0.25, action_prior=prior)
        assert float(per_demo[b]) == pytest.approx(float(msp.exact(clamped).run({"z": z[b]}).log_evidence), abs=1e-8)


def test_discrete_tables_recovered_from_200_sequences():
    observed = msp.simulate(hmm(P0, A, E), 40, streams=200, seed=0)
    rng = np.random.default_rng(1)
    start = hmm(np.full(3, 1 / 3), 0.5 * A + 0.5 * rng.dirichlet(np.full(3, 5.0), 3),
                0.5 * E + 0.5 * rng.dirichlet(np.full(3, 5.0), 3), wrap=msp.Param)
    fit = msp.fit(start, {"o": observed["o"]}, steps=300)
    errors = [float((fit.params[n] - torch.as_tensor(t)).abs().mean()) for n, t in (("h.probs", A), ("o.probs", E))]
    assert max(errors) <= 0.05, errors
    # The history rises to a plateau: early stopping, the best step late, the last steps flat.
    assert fit.stopped == "plateau" and fit.history.dtype == torch.float64
    assert fit.history[-1] > fit.history[0] + 100 and fit.best_step > len(fit.history) - 25
    assert float(fit.history[-20:].max() - fit.history[-20:].min()) < 1.0
    truth = float(msp.exact(hmm(P0, A, E)).run({"o": observed["o"]}).log_evidence.sum())
    assert fit.log_evidence >= truth   # a maximum-likelihood fit explains its data at least as well as the truth


def test_reaching_gain_and_noise_recovered_from_40_clips():
    z, labels = reaching_clips(40, frames=38)
    fit = msp.fit(learnable_reaching(), {"z": z}, labels={"i": labels}, steps=200)
    assert float(fit.params["u.gain"]) == pytest.approx(1.6, rel=0.10)
    assert float(fit.params["u.scale"]) == pytest.approx(0.2, rel=0.10)
    assert fit.history[-1] > fit.history[0]


def test_fitted_network_holds_the_learned_values(tmp_path):
    z, labels = reaching_clips(6, frames=15)
    fit = msp.fit(learnable_reaching(), [{"z": z[b, : 10 + b]} for b in range(6)], labels={"i": labels}, steps=8)
    assert len(fit.history) == 8 and fit.stopped == "steps"
    loaded = msp.DBN.load(fit.net.save(tmp_path / "fit.json"))
    learned = msp.learning.learnable(loaded)
    assert float(learned["u.gain"].value) == pytest.approx(float(fit.params["u.gain"]), rel=1e-12)
    assert float(fit.params["u.gain"]) > 1.0   # the data's gain is 1.6: the first steps move towards it


def test_fit_that_diverges_stops_and_keeps_the_best_parameters(monkeypatch):
    z, _ = reaching_clips(4, frames=10)
    original, calls = Objective.per_demonstration, []

    def nan_at_step_5(self, theta):   # an engine returning NaN mid-fit, as a numerically broken model would
        calls.append(1)
        value = original(self, theta)
        return value * float("nan") if len(calls) == 6 else value

    monkeypatch.setattr(Objective, "per_demonstration", nan_at_step_5)
    with pytest.raises(FitDivergedError, match="log-evidence at step 5 is nan.*best parameters seen") as caught:
        msp.fit(learnable_reaching(), {"z": z}, steps=50)
    best = caught.value.fit
    assert best.stopped == "diverged" and len(best.history) == 5 and best.best_step == 4
    assert best.log_evidence == float(best.history.max()) and float(best.params["u.gain"]) != 1.0


@pytest.mark.parametrize("data, labels, words", [
    ([{"z": np.zeros((5, 2))}, {"z": np.zeros((6, 3))}], None, "demonstration 1 .* expected \\(T_k, 2\\)"),
    ({"z": np.zeros((3, 5, 2))}, {"i": [0, 2, 1]}, "labels\\['i'\\]\\[1\\] is 2, outside 0..1"),
    ({"z": np.zeros((3, 5, 2))}, {"i": [0, 1]}, "one label per demonstration, shape \\(3,\\)"),
    ([{"z": np.zeros((5, 2))}, {"z": np.full((4, 2), np.nan)}], None, "demonstration 1 has no observed frame"),
    ({"zz": np.zeros((3, 5, 2))}, None, "did you mean 'z'"),
    ({"z": np.zeros((3, 5, 2))}, {"u": [0, 1, 1]}, "labels can clamp a latent discrete node"),
])
def test_bad_demonstrations_are_model_errors(data, labels, words):
    with pytest.raises(msp.ModelError, match=words):
        msp.fit(learnable_reaching(), data, labels=labels, steps=1)


def test_fit_on_a_model_with_nothing_learnable_names_the_fix():
    with pytest.raises(msp.ModelError, match="nothing learnable; wrap the numbers to learn in msp.Param"):
        msp.fit(reaching.build(TARGETS), {"z": np.zeros((2, 5, 2))}, steps=1)


def test_fit_to_human_like_reaches_beats_the_unfitted_model_on_held_out_reaches():
    layout = demonstrators.layout(3)
    rng = np.random.default_rng(0)
    clips = [demonstrators.human_reach(layout, k % 3, frames=30, seed=rng) for k in range(24)]
    train, test = clips[:12], clips[12:]
    z_train, z_test = (torch.stack([c.z for c in part]).double() for part in (train, test))
    learnable = reaching.build(layout, gain=msp.Param(1.0, positive=True), sigma_i=msp.Param(0.3, positive=True),
                               sigma_o=msp.Param(0.01, positive=True))
    fit = msp.fit(learnable, {"z": z_train}, labels={"i": [c.final_goal for c in train]}, steps=25)
    held_out = [float(msp.exact(net).run({"z": z_test}).log_evidence.sum()) / z_test.shape[:2].numel()
                for net in (reaching.build(layout), fit.net)]
    assert held_out[1] > held_out[0] + 0.02, held_out


def test_smc_engine_fits_a_model_without_an_exact_engine():
    z, labels = reaching_clips(4, frames=12)
    switching = reaching.build(TARGETS, gain=msp.Param(1.0), sigma_i=msp.Param(0.3, positive=True), stay=0.95)
    with pytest.raises(msp.ModelError):
        msp.exact(switching)
    fit = msp.fit(switching, {"z": z}, steps=4, particles=64)
    assert fit.engine == "smc" and bool(torch.isfinite(fit.history).all())
    assert float(fit.params["u.gain"]) != 1.0
    again = msp.fit(switching, {"z": z}, steps=4, particles=64)   # common random numbers: the same path
    assert torch.equal(fit.history, again.history)
