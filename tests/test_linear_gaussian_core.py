"""The linear-Gaussian core (issue 18): mode-indexed weights, input nodes, noise forms.

Exact engines are held against independent numpy Kalman filters at 1e-10;
samplers against the exact answer with a bound from their own Monte Carlo spread.
"""
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler.exact import imm_approximate


def rotation(angle, shrink=0.97):
    c, s = np.cos(angle), np.sin(angle)
    return shrink * np.array([[c, -s], [s, c]])


MODE_WEIGHTS = np.stack([rotation(a) for a in (-0.3, 0.0, 0.3)])   # (3, 2, 2): one matrix per mode


def numpy_kalman(y, A, Q, H, R, m0, P0, B=None, u=None, bias=None):
    """Textbook covariance-form Kalman filter (independent of the library): means, log-evidence."""
    m, P, ll, means = m0.copy(), P0.copy(), 0.0, []
    for t in range(len(y)):
        if t:
            m = A @ m + (B @ u[t] if B is not None else 0) + (bias if bias is not None else 0)
            P = A @ P @ A.T + Q
        S = H @ P @ H.T + R
        r = y[t] - H @ m
        ll += -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(2 * np.pi * S)[1])
        K = P @ H.T @ np.linalg.inv(S)
        m, P = m + K @ r, P - K @ S @ K.T
        means.append(m)
    return np.array(means), ll


def switching_net(weights=MODE_WEIGHTS, transition=None):
    net = msp.DBN("mode-indexed")
    modes = len(MODE_WEIGHTS)
    net.node("m", msp.Discrete(modes), init=cpd.Table(np.full(modes, 1 / modes)),
             cpd=cpd.Persist() if transition is None else cpd.Sticky(transition))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=np.zeros(2), scale=1.0),
             cpd=cpd.LinearGaussian([weights], bias=np.zeros(2), scale=0.1, given=["x[t-1]", "m"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.2, given=["x"]), observed=True)
    return net


def mode_data(mode=2, frames=12, seed=0):
    sample = msp.simulate(switching_net(), frames=frames, seed=seed, clamp={"m": mode}, dtype=torch.float64)
    return sample["y"]


def mode_reference(y):
    lls = np.array([numpy_kalman(y.numpy(), W, 0.01 * np.eye(2), np.eye(2), 0.04 * np.eye(2), np.zeros(2),
                                 np.eye(2))[1] for W in MODE_WEIGHTS])
    log_evidence = np.logaddexp.reduce(lls - np.log(3))
    return np.exp(lls - np.log(3) - log_evidence), log_evidence


def test_mode_indexed_weights_exact_bank_matches_numpy():
    y = mode_data()
    posterior, log_evidence = mode_reference(y)
    result = msp.exact(switching_net()).run({"y": y})
    assert result.method == "kalman_bank"
    np.testing.assert_allclose(result.marginal("m")[-1].numpy(), posterior, rtol=0, atol=1e-10)
    assert abs(float(result.log_evidence) - log_evidence) < 1e-10 * abs(log_evidence)


def test_imm_with_mode_indexed_weights_and_no_switching_equals_the_bank():
    y = mode_data()
    bank = msp.exact(switching_net()).run({"y": y})
    # A transition of 1.0 is deterministic, so msp.exact runs its exact bank there; build the IMM explicitly.
    imm = imm_approximate(switching_net(transition=1.0)).run({"y": y})
    assert imm.method == "imm_approximate"
    torch.testing.assert_close(imm.marginal("m"), bank.marginal("m"), rtol=0, atol=1e-10)
    assert abs(float(imm.log_evidence) - float(bank.log_evidence)) < 1e-9


@pytest.mark.parametrize("proposal", ["bootstrap", "optimal", None])
def test_samplers_with_mode_indexed_weights_agree_with_exact(proposal):
    """Mean over seeds of the final p(m | y) within 4 standard errors of the exact value."""
    y = mode_data(frames=8)
    exact = msp.exact(switching_net()).run({"y": y}).marginal("m")[-1].numpy()
    finals = []
    for seed in range(6):
        smc = msp.compile(switching_net(), particles=300, seed=seed, proposal=proposal, dtype=torch.float64)
        finals.append(smc.run({"y": y}).marginal("m")[-1].numpy())
    finals = np.array(finals)
    spread = finals.std(0, ddof=1) / np.sqrt(len(finals))
    assert np.all(np.abs(finals.mean(0) - exact) <= 4 * spread + 1e-3), (finals.mean(0), exact, spread)


@pytest.mark.parametrize("shape, fragment", [
    ((4, 2, 2), "do not match the discrete parents' cards (3,)"),
    ((3, 2, 3), "last two dims must be (child dim 2, parent dim 2)"),
    ((2, 3), "expected (2, 2) or (3, 2, 2)"),
])
def test_mode_indexed_weight_shapes_are_checked(shape, fragment):
    with pytest.raises(msp.ModelError) as info:
        switching_net(np.zeros(shape)).validate()
    assert "'x'" in str(info.value) and "'x[t-1]'" in str(info.value) and fragment in str(info.value)


def test_a_mode_indexed_weight_without_a_discrete_parent_says_why():
    net = msp.DBN("no-mode")
    with pytest.raises(msp.ModelError, match="needs that mode among the parents"):
        net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
                 cpd=cpd.LinearGaussian([MODE_WEIGHTS], np.zeros(2), 0.1, given=["x[t-1]"]))
        net.validate()


# ---- input nodes ------------------------------------------------------------------------
A = np.array([[1.0, 0.1], [0.0, 0.95]])
B = np.array([[0.0], [0.1]])
Q = np.array([[0.02, 0.005], [0.005, 0.03]])


def control_net(observation_scale=0.05):
    net = msp.DBN("control")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), cov=np.eye(2)),
             cpd=cpd.LinearGaussian([A, B], np.zeros(2), cov=Q, given=["x[t-1]", "u"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(observation_scale, given=["x"]), observed=True)
    return net


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3, 1e6])
def test_control_input_equals_numpy_kalman_with_control(scale):
    rng = np.random.default_rng(1)
    u, y = rng.normal(size=(30, 1)) * scale, rng.normal(size=(30, 2)) * scale
    means, log_evidence = numpy_kalman(y, A, Q, np.eye(2), 0.05**2 * np.eye(2), np.zeros(2), np.eye(2), B, u)
    for engine in (msp.exact(control_net()), msp.compile(control_net(), particles=3, dtype=torch.float64)):
        result = engine.run({"y": torch.tensor(y), "u": torch.tensor(u)})
        error = np.abs(result.mean("x").numpy() - means).max() / np.abs(means).max()
        assert error < 1e-10, (type(engine).__name__, error)
        assert abs(float(result.log_evidence) - log_evidence) < 1e-10 * abs(log_evidence)


def test_bootstrap_with_an_input_tracks_the_exact_filter():
    rng = np.random.default_rng(2)
    u = torch.tensor(rng.normal(size=(15, 1)))
    y = msp.simulate(control_net(0.3), frames=15, seed=3, dtype=torch.float64, inputs={"u": u})["y"]
    exact = msp.exact(control_net(0.3)).run({"y": y, "u": u}).log_evidence
    estimates = [float(msp.compile(control_net(0.3), particles=2000, seed=s, proposal="bootstrap",
                                   dtype=torch.float64).run({"y": y, "u": u}).log_evidence) for s in range(4)]
    spread = np.std(estimates, ddof=1) / 2
    assert abs(np.mean(estimates) - float(exact)) < 4 * spread + 0.05, (estimates, float(exact))


def test_simulate_takes_inputs_as_given():
    u = torch.arange(6, dtype=torch.float64).reshape(6, 1)
    sample = msp.simulate(control_net(), frames=6, seed=0, dtype=torch.float64, inputs={"u": u})
    torch.testing.assert_close(sample["u"], u)
    with pytest.raises(msp.ModelError, match="input node"):
        msp.simulate(control_net(), frames=6)


def test_missing_or_absent_inputs_are_model_errors_naming_the_frame():
    y, u = torch.zeros(5, 2), torch.ones(5, 1)
    u[3] = float("nan")
    for engine in (msp.exact(control_net()), msp.compile(control_net(), particles=10)):
        with pytest.raises(msp.ModelError, match=r"input node 'u' is missing .* at frame 3"):
            engine.run({"y": y, "u": u})
        with pytest.raises(msp.ModelError, match=r"no values for input node\(s\) \['u'\]"):
            engine.run({"y": y})


def test_input_declarations_and_specs(tmp_path):
    net = control_net()
    net.node("k", msp.Discrete(4), input=True)
    structure = net.validate()
    assert structure.inputs == ("u", "k") and "u" not in structure.latent and "u" not in structure.observed
    loaded = msp.DBN.load(net.save(tmp_path / "net.json"))
    assert loaded.to_spec() == net.to_spec() and loaded.nodes["u"].input
    with pytest.raises(msp.ModelError, match="input node 'v' takes no cpd="):
        net.node("v", msp.Real(1), input=True, init=cpd.LinearGaussian([], np.zeros(1), 1.0))


def input_hmm():
    """An HMM whose emission table is chosen by an input k_t; ``(net, prior, move, emissions (k, h, o))``."""
    prior, move = np.array([0.6, 0.4]), np.array([[0.9, 0.1], [0.2, 0.8]])
    emissions = np.array([[[0.9, 0.1], [0.3, 0.7]], [[0.5, 0.5], [0.1, 0.9]]])   # (k, h, o)
    net = msp.DBN("hmm-input")
    net.node("k", msp.Discrete(2), input=True)
    net.node("h", msp.Discrete(2), init=cpd.Table(prior), cpd=cpd.Table(move, given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(emissions, given=["k", "h"]), observed=True)
    return net, prior, move, emissions


def test_discrete_input_indexes_a_table_in_the_exact_discrete_engine():
    """A time-varying emission chosen by an input k_t: the evidence is the HMM's with E[k_t]."""
    net, prior, move, emissions = input_hmm()
    k, o = np.array([0, 1, 1, 0, 1]), np.array([1, 1, 0, 1, 1])
    alpha, log_evidence = prior * emissions[k[0], :, o[0]], 0.0
    for t in range(len(o)):
        if t:
            alpha = (alpha @ move) * emissions[k[t], :, o[t]]
        log_evidence += np.log(alpha.sum())
        alpha = alpha / alpha.sum()
    result = msp.exact(net).run({"o": torch.tensor(o), "k": torch.tensor(k)})
    assert abs(float(result.log_evidence) - log_evidence) < 1e-12
    np.testing.assert_allclose(result.marginal("h")[-1].numpy(), alpha, atol=1e-12)


def test_to_pyro_reads_inputs_from_the_frame():
    from pyro.infer import SMCFilter

    model, guide = msp.to_pyro(control_net())
    smc = SMCFilter(model, guide, num_particles=20, max_plate_nesting=0)
    smc.init({"y": torch.zeros(2), "u": torch.ones(1)})
    smc.step({"y": torch.zeros(2), "u": torch.ones(1)})
    assert torch.equal(smc.state["u"], torch.ones(20, 1))


# ---- noise forms ----------------------------------------------------------------------
def test_deterministic_node_and_full_covariance_match_the_direct_model():
    """y = d + noise with d = x exactly (scale 0) is the same filter as y = x + noise."""
    def build(deterministic):
        net = control_net(observation_scale=0.1)
        if deterministic:
            net = msp.DBN("lg-core")
            net.node("u", msp.Real(1), input=True)
            net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), cov=np.eye(2)),
                     cpd=cpd.LinearGaussian([A, B], np.zeros(2), cov=Q, given=["x[t-1]", "u"]))
            net.node("d", msp.Real(2), cpd=cpd.LinearGaussian([np.eye(2)], np.zeros(2), 0.0, given=["x"]))
            net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.1, given=["d"]), observed=True)
        return net

    rng = np.random.default_rng(4)
    obs = {"y": torch.tensor(rng.normal(size=(10, 2))), "u": torch.tensor(rng.normal(size=(10, 1)))}
    direct, via = msp.exact(build(False)).run(obs), msp.exact(build(True)).run(obs)
    torch.testing.assert_close(via.mean("x"), direct.mean("x"), rtol=0, atol=1e-12)
    torch.testing.assert_close(via.mean("d"), direct.mean("x"), rtol=0, atol=1e-12)
    assert abs(float(via.log_evidence) - float(direct.log_evidence)) < 1e-10
    sample = msp.simulate(build(True), frames=5, seed=0, dtype=torch.float64, inputs={"u": obs["u"][:5]})
    torch.testing.assert_close(sample["d"][1:], sample["x"][1:], rtol=0, atol=0)


# ---- static real parameters and nets without observations -------------------------------------
def offset_net():
    """An unknown sensor offset b (static: init only) read through z_t = b + N(0, 0.5^2)."""
    net = msp.DBN("offset")
    net.node("b", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 2.0))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(0.5, given=["b"]), observed=True)
    return net


def test_a_static_real_parameter_is_carried_by_the_exact_bank():
    z = np.array([0.7, 1.1, 0.4, 0.9, 1.3, 0.8])
    result = msp.exact(offset_net()).run({"z": torch.tensor(z[:, None])})
    frames = np.arange(1, len(z) + 1)
    precision = 1 / 4 + frames / 0.25
    np.testing.assert_allclose(result.cov("b")[:, 0, 0].numpy(), 1 / precision, rtol=1e-12)
    np.testing.assert_allclose(result.mean("b")[:, 0].numpy(), np.cumsum(z) / 0.25 / precision, rtol=1e-12)
    cov = 4.0 * np.ones((6, 6)) + 0.25 * np.eye(6)
    log_evidence = -0.5 * (z @ np.linalg.solve(cov, z) + np.linalg.slogdet(2 * np.pi * cov)[1])
    assert abs(float(result.log_evidence) - log_evidence) < 1e-10 * abs(log_evidence)
    smc = msp.compile(offset_net(), particles=50, seed=0, dtype=torch.float64)   # Rao-Blackwellised: exact too
    assert smc.method == "rao_blackwell"
    assert abs(float(smc.run({"z": torch.tensor(z[:, None])}).log_evidence) - log_evidence) < 1e-10


def test_a_static_real_parameter_compiles_with_the_default_options():
    """float32 defaults: the planned kernels, the static real node part of the Gaussian block's state."""
    z = torch.tensor([[0.7], [1.1], [0.4]])
    exact = float(msp.exact(offset_net()).run({"z": z}).log_evidence)
    smc = msp.compile(offset_net(), particles=20, seed=0)
    assert smc.method == "rao_blackwell"
    assert abs(float(smc.run({"z": z}).log_evidence) - exact) < 1e-5


def test_a_net_with_inputs_but_no_observed_node_filters_the_prior():
    net = msp.DBN("open-loop")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([1.0, np.ones((1, 1))], np.zeros(1), 0.1, given=["x[t-1]", "u"]))
    u = torch.ones(4, 1, dtype=torch.float64)
    result = msp.exact(net).run({"u": u})
    np.testing.assert_allclose(result.mean("x")[:, 0].numpy(), [0.0, 1.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(result.cov("x")[:, 0, 0].numpy(), 1 + 0.01 * np.arange(4), rtol=1e-12)
    assert float(result.log_evidence) == 0.0


def test_a_net_with_nothing_observed_is_refused_with_a_message_that_says_so():
    net = msp.DBN("prior-only")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.Gaussian(0.1, given=["x[t-1]"]))
    for engine in (msp.exact(net), msp.compile(net, particles=10)):
        with pytest.raises(msp.ModelError, match="no observed node and no input node.*msp.simulate"):
            engine.run({})


def test_imm_takes_a_control_input_and_mode_indexed_weights():
    """With no switching (Sticky(1.0)) the IMM filter is exact: it equals the Kalman bank, input included."""
    from motorsim_ppl.compiler.exact import imm_approximate

    def net(stay):
        net = msp.DBN("imm-input")
        net.node("u", msp.Real(1), input=True)
        net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Sticky(stay))
        net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
                 cpd=cpd.LinearGaussian([MODE_WEIGHTS[:2], np.ones((2, 1))], np.zeros(2), 0.1,
                                        given=["x[t-1]", "u", "m"]))
        net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.2, given=["x"]), observed=True)
        return net

    rng = np.random.default_rng(5)
    obs = {"y": torch.tensor(rng.normal(size=(8, 2))), "u": torch.tensor(rng.normal(size=(8, 1)) * 3)}
    imm, bank = imm_approximate(net(1.0)).run(obs), msp.exact(net(1.0)).run(obs)
    torch.testing.assert_close(imm.marginal("m"), bank.marginal("m"), rtol=0, atol=1e-10)
    assert abs(float(imm.log_evidence) - float(bank.log_evidence)) < 1e-9
    switching = msp.exact(net(0.9), approximate=True).run(obs)
    assert switching.method == "imm_approximate" and bool(torch.isfinite(torch.as_tensor(switching.log_evidence)))
