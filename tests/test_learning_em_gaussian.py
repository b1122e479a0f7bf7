"""msp.fit(engine="em") on linear-Gaussian networks: RTS moments, Fisher's identity, closed-form M-steps, monotone
evidence (and a broken M-step caught), agreement with the gradient fit, recovery, refusals."""
import numpy as np
import pytest
import torch
from test_learning import TARGETS, learnable_reaching, reaching_clips

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler.exact_bank import KalmanBank
from motorsim_ppl.learning import Objective, demonstrations, em_update
from motorsim_ppl.learning.em_gaussian import check_gaussian_em, expectations, network_at
from motorsim_ppl.learning.em_moments import filtered_joints, smoothed_joints
from motorsim_ppl.models import reaching

A = np.array([[0.9, 0.1], [-0.2, 0.8]])
H = np.array([[1.0, 0.0], [0.5, 1.0]])
B = np.array([0.1, -0.05])
Q = np.array([0.2, 0.1])
R = np.array([[0.09, 0.03], [0.03, 0.04]])


def lds(transition, bias, process, observation, wrap=lambda v, **k: v, noise="cov"):
    """A 2-d linear dynamical system ``x_t = A x_{t-1} + b + N(0, diag q^2)``, ``z_t = H x_t + N(0, R)``."""
    net = msp.DBN("lds")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.5),
             cpd=cpd.LinearGaussian([wrap(transition)], bias=wrap(bias), scale=wrap(process, positive=True),
                                    given=["x[t-1]"]))
    form = {noise: wrap(observation, positive=True) if noise == "scale" else wrap(observation)}
    net.node("z", msp.Real(2), cpd=cpd.LinearGaussian([H], bias=0.0, given=["x"], **form), observed=True)
    return net


def lds_data(streams=20, frames=30, seed=0):
    return msp.simulate(lds(A, B, Q, R), frames, streams=streams, seed=seed)["z"].double()


def lds_start(noise="cov"):
    observation = {"cov": 0.2 * np.eye(2), "scale_tril": 0.45 * np.eye(2), "scale": 0.5}[noise]
    return lds(0.5 * np.eye(2), np.zeros(2), np.array([0.5, 0.5]), observation, wrap=msp.Param, noise=noise)


def attractor_net(noise: dict, gain=1.0, prior=None):
    """The reaching model's nodes by hand, with the Attractor's noise form ``noise`` (a Param)."""
    net = msp.DBN("attractor")
    net.node("i", msp.Discrete(2), init=cpd.Table(prior if prior is not None else [0.5, 0.5]))
    net.node("u", msp.Real(2), cpd=cpd.Attractor(TARGETS, gain=msp.Param(gain), given=["x[t-1]", "i"], **noise))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.02),
             cpd=cpd.Kinematic(0.04, 0.005, given=["x[t-1]", "u"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(msp.Param(0.02, positive=True), given=["x"]), observed=True)
    return net


def dense_posterior(net, z):
    """``E[x]``, ``Cov[x]`` of the stacked states ``(T*2,)`` given the present entries of ``z`` ``(T, 2)``, by
    conditioning the dense joint Gaussian of all states and observations (the oracle of the RTS pass)."""
    frames = z.shape[0]
    x_cpd = net.nodes["x"].cpd
    transition, bias = x_cpd.weights[0].numpy(), x_cpd.bias.numpy()
    process = np.diag(x_cpd.scale.numpy() ** 2)
    observation_cov = net.nodes["z"].cpd.noise_factor.numpy()
    observation_cov = observation_cov @ observation_cov.T
    mean = [np.zeros(2)]
    joint = np.zeros((2 * frames, 2 * frames))      # Cov of (x_0, ..., x_T-1), filled frame by frame
    joint[:2, :2] = 0.25 * np.eye(2)
    for t in range(1, frames):
        mean.append(transition @ mean[-1] + bias)
        joint[2 * t:2 * t + 2, :2 * t] = transition @ joint[2 * t - 2:2 * t, :2 * t]
        joint[:2 * t, 2 * t:2 * t + 2] = joint[2 * t:2 * t + 2, :2 * t].T
        joint[2 * t:2 * t + 2, 2 * t:2 * t + 2] = (transition @ joint[2 * t - 2:2 * t, 2 * t - 2:2 * t]
                                                   @ transition.T + process)
    observe = np.kron(np.eye(frames), H)
    z_mean, z_cov = observe @ np.concatenate(mean), observe @ joint @ observe.T + np.kron(np.eye(frames),
                                                                                         observation_cov)
    present = ~np.isnan(z.reshape(-1))
    cross = (joint @ observe.T)[:, present]
    gain = cross @ np.linalg.inv(z_cov[np.ix_(present, present)])
    posterior_mean = np.concatenate(mean) + gain @ (z.reshape(-1)[present] - z_mean[present])
    return posterior_mean, joint - gain @ cross.T


def test_smoothed_two_slice_moments_equal_dense_gaussian_conditioning():
    net = lds(A, B, Q, R)
    z = lds_data(streams=2, frames=7, seed=3)
    z[0, 3] = float("nan")          # a missing frame inside the sequence
    z[1, 2, 1] = float("nan")       # one missing component
    z[1, 5:] = float("nan")         # a shorter demonstration (padding)
    bank = KalmanBank(net, backend="torch")
    _, _, _, model, _ = bank.filter({"z": z})
    values, mask, *_ = bank.observation_arrays({"z": z})
    smoothed = smoothed_joints(filtered_joints(model, values, torch.as_tensor(mask)), 2, 2)
    for stream in range(2):
        mean, cov = dense_posterior(net, z[stream].numpy())
        for t in range(1, 7):
            pair = slice(2 * t - 2, 2 * t + 2)
            got_mean = torch.cat([smoothed[t][0][stream, 0, :2], smoothed[t][0][stream, 0, 4:]]).numpy()
            index = [0, 1, 4, 5]
            got_cov = smoothed[t][1][stream, 0][np.ix_(index, index)].numpy()
            assert np.allclose(got_mean, mean[pair], atol=1e-10), (stream, t)
            assert np.allclose(got_cov, cov[pair, pair], atol=1e-10), (stream, t)


def _fisher_gap(net, data, labels=None):
    """Max relative gap between dQ/dvalue (E-step at the start) and dL/dvalue of the exact evidence."""
    objective = Objective(net, demonstrations(net, data, labels))
    kinds = check_gaussian_em(net, objective.params)
    values = {n: p.value.detach() for n, p in objective.params.items()}
    stats = [expectations(network_at(objective, values, kinds, c), objective.demos.subset(i))
             for c, i in objective.groups]
    surrogate = em_update.Surrogate(objective, kinds, stats)
    names = [n for n in values if kinds[n] != "table"]
    leaves = {n: values[n].clone().requires_grad_() for n in names}
    grad_q = torch.autograd.grad(surrogate({**values, **leaves}), list(leaves.values()))
    leaves_l = {n: values[n].clone().requires_grad_() for n in names}
    evidence = sum(KalmanBank(network_at(objective, {**values, **leaves_l}, kinds, c), backend="torch").run(
        objective.demos.subset(i)).log_evidence.sum() for c, i in objective.groups)
    grad_l = torch.autograd.grad(evidence, list(leaves_l.values()))
    return max(float((q - g).abs().max() / g.abs().max()) for q, g in zip(grad_q, grad_l))


@pytest.mark.parametrize("case", ["lds_cov", "lds_scale_tril", "attractor_per_goal_scale", "attractor_cov",
                                  "unlabelled_mixture"])
def test_expected_complete_log_likelihood_has_the_evidence_gradient(case):
    # Fisher's identity, dQ(theta | theta_old)/dtheta = dL/dtheta at theta_old: the E-step's moments and the
    # residual maps are right for every family and noise form (away from the data-generating values).
    z, labels = reaching_clips(6, frames=12)
    make = {
        "lds_cov": lambda: (lds_start("cov"), {"z": lds_data(4, 10)}, None),
        "lds_scale_tril": lambda: (lds_start("scale_tril"), {"z": lds_data(4, 10)}, None),
        "attractor_per_goal_scale": lambda: (attractor_net({"scale": msp.Param([0.3, 0.25], positive=True)}),
                                             {"z": z}, {"i": labels}),
        "attractor_cov": lambda: (attractor_net({"cov": msp.Param([[0.09, 0.01], [0.01, 0.05]])}), {"z": z},
                                  {"i": labels}),
        "unlabelled_mixture": lambda: (attractor_net({"scale": msp.Param(0.3, positive=True)}), {"z": z}, None),
    }[case]
    net, data, label_set = make()
    assert _fisher_gap(net, data, label_set) < 1e-7


def _em_fit(net, data, steps, **kw):
    return msp.fit(net, data, engine="em", steps=steps, tolerance=kw.pop("tolerance", 1e-12), **kw)


def never_decreases(history: torch.Tensor, relative: float = 1e-9) -> bool:
    return float(torch.diff(history).min()) >= -relative * float(history.abs().max())


def test_em_evidence_never_decreases_on_a_linear_dynamical_system():
    fit = _em_fit(lds_start("cov"), {"z": lds_data(10, 20)}, steps=40)
    assert fit.history.dtype == torch.float64 and len(fit.history) == 40
    assert never_decreases(fit.history), float(torch.diff(fit.history).min())
    assert float(fit.history[-1] - fit.history[0]) > 50


def test_a_broken_m_step_is_caught_by_the_monotone_check(monkeypatch):
    # Power: the noise update overshooting its closed form by 1.5x makes the evidence fall at some iteration.
    exact_update = em_update._scale_update
    monkeypatch.setattr(em_update, "_scale_update", lambda *a: 1.5 * exact_update(*a))
    fit = _em_fit(lds_start("scale"), {"z": lds_data(10, 20)}, steps=15)
    assert not never_decreases(fit.history)


def test_m_step_maximises_the_expected_log_likelihood():
    # Each conditional maximisation lands on a stationary point of Q: the means with the old noise, then the
    # noise (scale, full covariance) at the new means.
    net = lds_start("cov")
    objective = Objective(net, demonstrations(net, {"z": lds_data(6, 15)}))
    kinds = check_gaussian_em(net, objective.params)
    values = {n: p.value.detach() for n, p in objective.params.items()}
    stats = [expectations(network_at(objective, values, kinds, {}), objective.demos.subset(objective.groups[0][1]))]
    surrogate = em_update.Surrogate(objective, kinds, stats)
    means = em_update.mean_step(surrogate, values, ["x.weights.0", "x.bias"])
    both = em_update.noise_step(surrogate, means, ["x.scale", "z.cov"])
    for point, names in ((means, ["x.weights.0", "x.bias"]), (both, ["x.scale", "z.cov"])):
        leaves = {n: point[n].clone().requires_grad_() for n in names}
        grads = torch.autograd.grad(surrogate({**point, **leaves}), list(leaves.values()))
        assert max(float(g.abs().max()) for g in grads) < 1e-8, names
    assert float(surrogate(both)) > float(surrogate(means)) > float(surrogate(values))


def test_em_recovers_the_reaching_gain_and_noise_from_40_clips():
    z, labels = reaching_clips(40, frames=38)
    fit = _em_fit(learnable_reaching(), {"z": z}, labels={"i": labels}, steps=200, tolerance=1e-8)
    assert fit.engine == "em" and fit.stopped == "plateau"
    assert float(fit.params["u.gain"]) == pytest.approx(1.6, rel=0.10)
    assert float(fit.params["u.scale"]) == pytest.approx(0.2, rel=0.10)
    assert never_decreases(fit.history)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["reaching", "lds"])
def test_em_and_the_gradient_fit_reach_the_same_optimum(case):
    if case == "reaching":
        z, labels = reaching_clips(40, frames=38)
        net, data, label_set, steps, lr = learnable_reaching(), {"z": z}, {"i": labels}, 3000, 0.02
    else:
        net, data, label_set, steps, lr = lds_start("scale"), {"z": lds_data(20, 30)}, None, 4000, 0.02
    em = _em_fit(net, data, steps=2000, labels=label_set, tolerance=1e-12)
    gradient = msp.fit(net, data, labels=label_set, steps=steps, lr=lr, tolerance=1e-12, patience=300)
    gap = 1e-6 * abs(em.log_evidence)
    assert abs(em.log_evidence - gradient.log_evidence) <= gap
    # Within a log-evidence gap delta of the maximum, a parameter can sit at most sqrt(2 delta [(-H)^-1]_ii)
    # from it (the quadratic model of L there): the tolerance on each parameter.
    hessian = em_update.evidence_hessian(Objective(em.net, demonstrations(em.net, data, label_set)))
    reach = torch.sqrt(2 * gap * torch.linalg.inv(-hessian).diagonal())
    difference = torch.cat([(em.params[n] - gradient.params[n]).reshape(-1) for n in em.params])
    assert bool((difference.abs() <= reach).all()), (difference, reach)


@pytest.mark.parametrize("make, words", [
    (lambda: _sticky_free_table(), "'h.probs' .*Table CPD\\) has no closed-form EM update.*engine='exact'"),
    (lambda: _noiseless_mean(), "node 'v' has learnable parameters but no noise.*engine='exact'"),
    (lambda: _tied_gain_and_scale(), "tied between a mean and a noise argument.*engine='exact'"),
])
def test_em_refuses_parameters_without_a_closed_form_update(make, words):
    net, data = make()
    with pytest.raises(msp.ModelError, match=words):
        msp.fit(net, data, engine="em", steps=2)


def _sticky_free_table():
    # A deterministic clock with a learnable (one-hot) step table: exact, but no closed-form update here.
    net = msp.DBN("clock")
    net.node("h", msp.Discrete(2), init=cpd.Table([1.0, 0.0]),
             cpd=cpd.Table(msp.Param([[0.0, 1.0], [1.0, 0.0]]), given=["h[t-1]"]))
    net.node("z", msp.Real(1), cpd=cpd.LinearGaussian([], bias=[[0.0], [1.0]], scale=0.5, given=["h"]),
             observed=True)
    return net, {"z": torch.zeros(2, 4, 1, dtype=torch.float64)}


def _noiseless_mean():
    net = msp.DBN("noiseless")
    net.node("v", msp.Real(1), init=cpd.LinearGaussian([], bias=msp.Param([0.5]), scale=0.0))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(0.1, given=["v"]), observed=True)
    return net, {"z": torch.zeros(3, 2, 1, dtype=torch.float64)}


def _tied_gain_and_scale():
    shared = msp.Param(0.5, positive=True)
    net = reaching.build(TARGETS, gain=shared, sigma_i=shared)
    return net, {"z": reaching_clips(2, frames=5)[0]}


def _phase_regression(scale=0.5):
    """A left-to-right phase (deterministic) and ``z_t = bias[phase_t] + N(0, scale^2)``: nothing latent is real."""
    net = msp.DBN("phases")
    net.node("h", msp.Discrete(3), init=cpd.Table([1.0, 0.0, 0.0]),
             cpd=cpd.Table([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], given=["h[t-1]"]))
    net.node("z", msp.Real(1), cpd=cpd.LinearGaussian([], bias=msp.Param([[0.0], [0.0], [0.0]]),
                                                      scale=msp.Param(scale, positive=True), given=["h"]),
             observed=True)
    return net


def test_em_on_a_fully_observed_regression_is_least_squares_in_one_step():
    # With no real latent the E-step is exact data, so one M-step is the per-phase mean and the pooled residual
    # variance -- through the deterministic phase's modes (the clock visits 0, 1, 2, 2, ...).
    rng = np.random.default_rng(0)
    z = torch.tensor(rng.normal(size=(5, 6, 1)) + np.array([1.0, -2.0, 3.0, 3.0, 3.0, 3.0])[None, :, None])
    z[4, 4:] = float("nan")                                   # a shorter demonstration
    fit = _em_fit(_phase_regression(), {"z": z}, steps=3)
    phase = torch.tensor([0, 1, 2, 2, 2, 2])
    means = torch.stack([torch.nanmean(z[:, phase == p, 0]) for p in range(3)]).unsqueeze(-1)
    assert torch.allclose(fit.params["z.bias"], means, atol=1e-12)
    residual = z[..., 0] - means[phase, 0]
    variance = torch.nanmean(residual ** 2)
    assert float(fit.params["z.scale"]) == pytest.approx(float(variance.sqrt()), rel=1e-10)


def test_em_learns_mixture_weights_without_labels():
    # Unsupervised: the goal is marginalised and the prior table is the mean posterior over configurations; the
    # goals are far apart, so the posterior is nearly one-hot and the weights land on the clips' goal shares.
    z, labels = reaching_clips(16, frames=15)
    keep = torch.cat([torch.nonzero(labels == 0).squeeze(-1), torch.nonzero(labels == 1).squeeze(-1)[:3]])
    net = attractor_net({"scale": msp.Param(0.3, positive=True)}, prior=msp.Param([0.5, 0.5]))
    fit = _em_fit(net, {"z": z[keep]}, steps=30, tolerance=1e-9)
    share = float((labels[keep] == 0).double().mean())
    assert float(fit.params["i.init.probs"][0]) == pytest.approx(share, abs=1e-3)
    assert never_decreases(fit.history)


def test_em_learns_an_input_weight():
    # x_t = a x_{t-1} + w u_t + noise with a known input u: Fisher's identity through the input columns of a_t.
    net = msp.DBN("driven")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.3),
             cpd=cpd.LinearGaussian([msp.Param([[0.5]]), msp.Param([[0.2]])], bias=0.0,
                                    scale=msp.Param(0.4, positive=True), given=["x[t-1]", "u"]))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(0.2, given=["x"]), observed=True)
    rng = np.random.default_rng(1)
    u = torch.tensor(rng.normal(size=(4, 12, 1)))
    z = torch.tensor(rng.normal(size=(4, 12, 1))).cumsum(1) * 0.3
    assert _fisher_gap(net, {"z": z, "u": u}) < 1e-7
    fit = _em_fit(net, {"z": z, "u": u}, steps=10)
    assert never_decreases(fit.history) and float(fit.history[-1]) > float(fit.history[0])
    # The gradient fit takes inputs too (redeclare used to hand an input's marker CPDs back to DBN.node).
    assert len(msp.fit(net, {"z": z, "u": u}, steps=2).history) == 2


def test_an_em_fit_that_breaks_down_stops_with_the_best_parameters(monkeypatch):
    monkeypatch.setattr(em_update, "noise_step", lambda surrogate, values, names: {
        **values, **{n: values[n] * float("nan") for n in names}})
    with pytest.raises(msp.learning.FitDivergedError, match="E-step at iteration 1 failed") as caught:
        _em_fit(learnable_reaching(), {"z": reaching_clips(2, frames=6)[0]}, steps=5)
    assert caught.value.fit.best_step == 0 and float(caught.value.fit.params["u.scale"]) == pytest.approx(0.3)


def _evidence_slope(net, data, labels=None) -> float:
    """Largest |dL/dvalue| of the exact evidence over ``net``'s Params (0 at a stationary point)."""
    objective = Objective(net, demonstrations(net, data, labels))
    kinds = check_gaussian_em(net, objective.params)
    leaves = {n: p.value.detach().clone().requires_grad_() for n, p in objective.params.items()}
    grads = torch.autograd.grad(em_update.evidence_at(objective, leaves, kinds), list(leaves.values()))
    return max(float(g.abs().max()) for g in grads)


def _bilinear_attractor():
    # Gain and targets both learnable: they multiply (bias = gain * target), so Q is not jointly quadratic.
    net = msp.DBN("bilinear")
    net.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))
    net.node("u", msp.Real(2), cpd=cpd.Attractor(msp.Param(np.asarray(TARGETS) * 0.8), gain=msp.Param(1.0),
                                                 scale=msp.Param(0.3, positive=True), given=["x[t-1]", "i"]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.02),
             cpd=cpd.Kinematic(0.04, 0.005, given=["x[t-1]", "u"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.01, given=["x"]), observed=True)
    return net


def _tied_noise():
    # One scale Param shared by the process and the observation noise: EM pools both nodes' residuals.
    shared = msp.Param(0.5, positive=True)
    net = msp.DBN("tied")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=0.5),
             cpd=cpd.LinearGaussian([msp.Param(0.5 * np.eye(2))], bias=0.0, scale=shared, given=["x[t-1]"]))
    net.node("z", msp.Real(2), cpd=cpd.LinearGaussian([H], bias=0.0, scale=shared, given=["x"]), observed=True)
    return net


@pytest.mark.parametrize("case", ["bilinear_attractor", "tied_noise"])
def test_em_converges_to_a_stationary_point_of_the_exact_evidence(case):
    z, labels = reaching_clips(6, frames=12)
    net, data, label_set = {"bilinear_attractor": (_bilinear_attractor(), {"z": z}, {"i": labels}),
                            "tied_noise": (_tied_noise(), {"z": lds_data(6, 12)}, None)}[case]
    fit = _em_fit(net, data, steps=400, labels=label_set, tolerance=1e-11)
    assert fit.stopped == "plateau" and never_decreases(fit.history)
    start, end = _evidence_slope(net, data, label_set), _evidence_slope(fit.net, data, label_set)
    assert end < 1e-3 * start, (start, end)
