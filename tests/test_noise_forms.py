"""Noise forms of the real CPD families (issue 18): full covariances, zero noise, specs, bad declarations.

The exact engines are held against an independent numpy Kalman bank (``tests/linear_oracle.py``)
at 1e-10; SMC against the exact evidence within its own Monte Carlo spread.
"""
import numpy as np
import pytest
import torch
from linear_oracle import increments

import motorsim_ppl as msp
from motorsim_ppl import cpd

TARGETS = np.array([[0.3, 0.3], [-0.3, 0.3], [0.0, 0.4]])
GAIN, DT = 1.5, 0.04
INVERSE_COV = np.array([[0.09, 0.05], [0.05, 0.16]])      # correlated inverse-model noise (m/s)^2
FORWARD_COV = np.array([[4e-5, -1e-5], [-1e-5, 2e-5]])
OBSERVATION_SD = 0.01


def reaching_with_covariances(forward=None):
    """The paper's reaching model with full-covariance inverse and forward noise, declared directly."""
    net = msp.DBN("reaching-cov")
    net.node("i", msp.Discrete(3), init=cpd.Table(np.full(3, 1 / 3)), cpd=cpd.Persist())
    net.node("u", msp.Real(2), cpd=cpd.Attractor(TARGETS, gain=GAIN, cov=INVERSE_COV, given=["x[t-1]", "i"]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), scale_tril=np.diag([0.02, 0.03])),
             cpd=forward or cpd.Kinematic(DT, cov=FORWARD_COV, given=["x[t-1]", "u"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(OBSERVATION_SD, given=["x"]), observed=True)
    return net


def oracle(z, forward_cov=FORWARD_COV):
    """x_t = (1 - dt g) x_{t-1} + dt g target_i + N(0, dt^2 Q_u + Q_x); z = x + N(0, R)."""
    frames = len(z)
    F = np.broadcast_to((1 - DT * GAIN) * np.eye(2), (3, frames, 2, 2))
    b = np.broadcast_to((DT * GAIN * TARGETS)[:, None, :], (3, frames, 2))
    Q = np.broadcast_to(DT**2 * INVERSE_COV + forward_cov, (3, 2, 2))
    P0 = np.broadcast_to(np.diag([0.02**2, 0.03**2]), (3, 2, 2))
    out = increments(z[None], F, b, Q, np.zeros((3, 2)), P0, np.eye(2), OBSERVATION_SD**2 * np.eye(2))[0]
    cumulative = out.cumsum(0) + np.log(1 / 3)
    log_evidence = np.logaddexp.reduce(cumulative[-1])
    return np.exp(cumulative - np.logaddexp.reduce(cumulative, axis=1, keepdims=True)), log_evidence


def clip(frames=15):
    from motorsim_ppl.models import demonstrators

    return demonstrators.human_reach(TARGETS, goal=1, frames=frames, seed=0).z.double()


def test_full_covariance_reaching_model_matches_a_numpy_kalman_bank():
    z = clip()
    posterior, log_evidence = oracle(z.numpy())
    result = msp.exact(reaching_with_covariances()).run({"z": z})
    np.testing.assert_allclose(result.marginal("i").numpy(), posterior, rtol=0, atol=1e-10)
    assert abs(float(result.log_evidence) - log_evidence) < 1e-10 * abs(log_evidence)


@pytest.mark.parametrize("proposal", ["bootstrap", "optimal"])
def test_samplers_with_full_covariances_agree_with_the_exact_evidence(proposal):
    z = clip(10)
    exact = float(msp.exact(reaching_with_covariances()).run({"z": z}).log_evidence)
    estimates = [float(msp.compile(reaching_with_covariances(), particles=2000, seed=seed, proposal=proposal,
                                   dtype=torch.float64).run({"z": z}).log_evidence) for seed in range(4)]
    spread = np.std(estimates, ddof=1) / 2
    assert abs(np.mean(estimates) - exact) < 4 * spread + 0.05, (estimates, exact)


def test_a_deterministic_forward_model_is_propagated_not_sampled():
    """scale=0 on Kinematic: x_t = x_{t-1} + dt u_t exactly, in the exact bank and in the samplers."""
    net = reaching_with_covariances(cpd.Kinematic(DT, 0.0, given=["x[t-1]", "u"]))
    sample = msp.simulate(net, frames=6, seed=1, dtype=torch.float64)
    torch.testing.assert_close(sample["x"][1:], sample["x"][:-1] + DT * sample["u"][1:], rtol=0, atol=1e-15)
    z = clip(8)
    posterior, log_evidence = oracle(z.numpy(), forward_cov=np.zeros((2, 2)))
    result = msp.exact(net).run({"z": z})
    np.testing.assert_allclose(result.marginal("i").numpy(), posterior, rtol=0, atol=1e-10)
    assert abs(float(result.log_evidence) - log_evidence) < 1e-10 * abs(log_evidence)


def test_noise_forms_round_trip_through_specs(tmp_path):
    net = reaching_with_covariances()
    net.node("d", msp.Real(2), cpd=cpd.LinearGaussian([np.eye(2)], np.zeros(2), 0.0, given=["x"]))
    loaded = msp.DBN.load(net.save(tmp_path / "net.json"))
    assert loaded.to_spec() == net.to_spec()
    spec = {n["name"]: n for n in net.to_spec()["nodes"]}
    assert "cov" in spec["u"]["cpd"] and "scale_tril" in spec["x"]["init"] and spec["d"]["cpd"]["scale"] == 0.0
    z = clip(6)
    original, reloaded = msp.exact(net).run({"z": z}), msp.exact(loaded).run({"z": z})
    torch.testing.assert_close(reloaded.marginal("i"), original.marginal("i"), rtol=0, atol=0)


@pytest.mark.parametrize("make, fragment", [
    (lambda: cpd.Gaussian(0.1, cov=np.eye(2), given=["x"]), "takes one noise form"),
    (lambda: cpd.Gaussian(cov=np.array([[1.0, 0.5], [0.0, 1.0]]), given=["x"]), "not symmetric"),
    (lambda: cpd.Gaussian(cov=np.array([[1.0, 2.0], [2.0, 1.0]]), given=["x"]), "not positive semi-definite"),
    (lambda: cpd.Gaussian(scale_tril=np.array([[1.0, 0.3], [0.0, 1.0]]), given=["x"]), "lower-triangular"),
    (lambda: cpd.Gaussian(cov=np.eye(3), given=["x"]), "expected (2, 2)"),
    (lambda: cpd.Gaussian(-0.1, given=["x"]), ">= 0"),
    (lambda: cpd.Gaussian(given=["x"]), "needs its noise"),
])
def test_bad_noise_declarations_name_the_node_and_the_fix(make, fragment):
    net = msp.DBN("bad-noise")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0))
    with pytest.raises(msp.ModelError) as info:
        net.node("z", msp.Real(2), cpd=make(), observed=True)
        net.validate()
    assert "'z'" in str(info.value) and fragment in str(info.value)


def test_a_singular_observation_covariance_cannot_weight_a_bootstrap_particle():
    net = msp.DBN("singular-observation")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(cov=np.array([[1.0, 1.0], [1.0, 1.0]]), given=["x"]), observed=True)
    z = torch.zeros(3, 2, dtype=torch.float64)
    assert bool(torch.isfinite(torch.as_tensor(msp.exact(net).run({"z": z}).log_evidence)))
    with pytest.raises(msp.ModelError, match="'z': its noise covariance is singular"):
        msp.compile(net, particles=10, proposal="bootstrap").run({"z": z})


CORRELATED = np.array([[1.0, 0.95], [0.95, 1.0]])


def correlated_net():
    net = msp.DBN("correlated")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), cov=CORRELATED),
             cpd=cpd.LinearGaussian([0.9], np.zeros(2), cov=CORRELATED, given=["x[t-1]"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def test_bootstrap_draws_full_covariance_noise_jointly():
    """A strongly correlated state noise: drawing it per coordinate misses the evidence by ~16 nats."""
    z = msp.simulate(correlated_net(), frames=10, seed=0, dtype=torch.float64)["z"]
    exact = float(msp.exact(correlated_net()).run({"z": z}).log_evidence)
    estimates = [float(msp.compile(correlated_net(), particles=1000, seed=seed, proposal="bootstrap",
                                   dtype=torch.float64).run({"z": z}).log_evidence) for seed in range(6)]
    standard_error = np.std(estimates, ddof=1) / np.sqrt(len(estimates))
    assert abs(np.mean(estimates) - exact) < 4 * standard_error + 0.05, (estimates, exact)
