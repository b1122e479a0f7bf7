"""Options moved from the per-node engine (``smc.py``) onto the planned kernels (``fused.py``; issue 13, one engine).

For each: the planned engine runs it (``smc.engine`` is a ``FusedEngine`` and ``repr`` names no per-node engine),
and its answer agrees with the exact one within Monte Carlo error. The error is measured, not assumed: one run
filters ``B`` copies of the same clip as independent streams, each stream gives one statistic ``d_b`` (its summed
error against the exact filter), and ``|mean d| <= K_SIGMA * sd(d) / sqrt(B)`` (a t-test of "no bias", fixed seed).
Breaking each feature once (inputs not copied in, collapsed weights not restored, float32 tables under float64
values) fails these tests; see the report of issue 13.
"""
from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import torch
from test_linear_gaussian_core import input_hmm

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.models import demonstrators, reaching

K_SIGMA = 4.0
STREAMS = 16
A = np.array([[1.0, 0.1], [0.0, 0.95]])
B = np.array([[0.0], [0.5]])


def control_net(observation_scale=0.3):
    """x_t = A x_{t-1} + B u_t + N(0, 0.15^2 I), y_t = x_t + N(0, s^2 I), u an input (diagonal noise throughout)."""
    net = msp.DBN("control")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
             cpd=cpd.LinearGaussian([A, B], np.zeros(2), 0.15, given=["x[t-1]", "u"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(observation_scale, given=["x"]), observed=True)
    return net


def control_clip(frames=15):
    rng = np.random.default_rng(2)
    u = torch.tensor(rng.normal(size=(frames, 1)))
    y = msp.simulate(control_net(), frames=frames, seed=3, dtype=torch.float64, inputs={"u": u})["y"]
    return {"y": y, "u": u}


def replicated(observations: dict, streams: int = STREAMS) -> dict:
    return {n: v.expand(streams, *v.shape) for n, v in observations.items()}


def bias_sigmas(per_stream: torch.Tensor) -> float:
    """``|mean d| / (sd(d) / sqrt(B))`` of per-stream statistics ``d`` ``(B,)``."""
    d = per_stream.double()
    return float(d.mean().abs() / (d.std() / math.sqrt(d.numel())))


def assert_planned(smc) -> None:
    assert isinstance(smc.engine, FusedEngine), repr(smc)
    assert "per-node" not in repr(smc)


# -- input nodes ------------------------------------------------------------------------------------------------
def test_input_nodes_run_on_the_planned_engine_and_match_the_kalman_filter():
    observations = control_clip()
    exact = msp.exact(control_net()).run(observations)
    smc = msp.compile(control_net(), particles=1000, seed=0, proposal="bootstrap")
    assert_planned(smc)
    result = smc.run(replicated(observations))
    error = (result.mean("x") - exact.mean("x")).sum((1, 2))             # (B,): summed over frames and dims
    assert bias_sigmas(error) < K_SIGMA, error
    evidence = result.log_evidence - float(exact.log_evidence)
    assert bias_sigmas(evidence) < K_SIGMA, evidence
    assert "u" not in result.means   # an input is given, not inferred: no summary (as on the per-node engine)
    # Online, the input arrives with each frame: the same bits as the run.
    state = smc.init()
    for t in range(observations["y"].shape[0]):
        state = smc.step(state, {"y": observations["y"][t], "u": observations["u"][t]})
    single = smc.run(observations)
    assert float(state.log_evidence) == float(single.log_evidence)


def test_a_discrete_input_selects_the_planned_table_row():
    """k_t chooses the emission table: with k given, the bootstrap HMM filter matches the forward algorithm."""
    net = input_hmm()[0]
    observations = {"o": torch.tensor([1, 1, 0, 1, 1, 0, 0, 1]), "k": torch.tensor([0, 1, 1, 0, 1, 0, 1, 1])}
    exact = msp.exact(net).run(observations)
    smc = msp.compile(net, particles=500, seed=1, proposal="bootstrap")
    assert_planned(smc)
    result = smc.run(replicated(observations))
    assert bias_sigmas((result.marginal("h")[..., 0] - exact.marginal("h")[:, 0]).sum(1)) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


def test_input_nodes_with_a_gaussian_block_run_planned():
    """The block reads u_t as a column of A: Rao-Blackwellised (the default here; no discrete latent, so it is the
    Kalman filter itself) to float32 round-off, the optimal proposal within Monte Carlo error."""
    observations = control_clip()
    exact = msp.exact(control_net()).run(observations)
    smc = msp.compile(control_net(), particles=50, seed=0)
    assert_planned(smc) and smc.method == "rao_blackwell"
    result = smc.run(observations)
    assert abs(float(result.log_evidence) - float(exact.log_evidence)) < 1e-5
    assert float((result.mean("x") - exact.mean("x")).abs().max()) < 1e-5
    optimal = msp.compile(control_net(), particles=300, seed=0, proposal="optimal")
    assert_planned(optimal)
    result = optimal.run(replicated(observations))
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    assert bias_sigmas((result.mean("x") - exact.mean("x")).sum((1, 2))) < K_SIGMA


def test_an_input_read_at_t_and_at_t_minus_1_by_a_gaussian_block_runs_planned():
    # (Was: stays on the per-node engine. Its second slot holds u_t: tests/test_block_inputs.py.)
    net = msp.DBN("lagged-input")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([np.ones((1, 1)), np.ones((1, 1)), np.ones((1, 1))], np.zeros(1), 0.1,
                                    given=["x[t-1]", "u[t-1]", "u"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    smc = msp.compile(net, particles=50)
    assert isinstance(smc.engine, FusedEngine) and "per-node engine" not in repr(smc)
    assert isinstance(msp.compile(net, particles=50, proposal="bootstrap").engine, FusedEngine)


# -- on_collapse="continue" ----------------------------------------------------------------------------------------
def impossible_hmm():
    net = msp.DBN("hmm")
    net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]),
             cpd=cpd.Table([[0.8, 0.1, 0.1], [0.15, 0.7, 0.15], [0.1, 0.2, 0.7]], given=["h[t-1]"]))
    net.node("o", msp.Discrete(4), cpd=cpd.Table([[0.7, 0.2, 0.1, 0.0], [0.1, 0.6, 0.3, 0.0],
                                                  [0.2, 0.1, 0.7, 0.0]], given=["h"]), observed=True)
    return net


@pytest.mark.parametrize("streams", [1, STREAMS])
def test_on_collapse_continue_runs_planned_and_matches_the_forward_algorithm(streams):
    """A stream whose frame 3 no state can emit: -inf evidence, the frame treated as missing, as the exact engine."""
    clean, broken = [0, 1, 2, 0, 0, 1, 2], [0, 1, 2, 3, 0, 1, 2]
    exact = msp.exact(impossible_hmm(), on_collapse="continue").run({"o": torch.tensor([clean, broken])})
    smc = msp.compile(impossible_hmm(), particles=1000, seed=0, proposal="bootstrap", on_collapse="continue")
    assert_planned(smc)
    for row, clip in enumerate((clean, broken)):
        result = smc.run({"o": torch.tensor([clip] * streams)})
        marginal = result.marginal("h").reshape(streams, len(clip), 3)
        assert not bool(torch.isnan(marginal).any())
        torch.testing.assert_close(marginal.sum(-1), torch.ones(streams, len(clip), dtype=torch.float64))
        evidence = result.log_evidence.reshape(streams)
        if row:
            assert bool((evidence == -math.inf).all())
            assert bool((result.log_evidence_increments.reshape(streams, -1)[:, 3] == -math.inf).all())
        else:
            assert bool(torch.isfinite(evidence).all())
        if streams > 1:
            assert bias_sigmas((marginal[..., 0] - exact.marginal("h")[row, :, 0]).sum(1)) < K_SIGMA
    with pytest.raises(msp.InferenceError, match="frame 3: .* stream 1"):
        msp.compile(impossible_hmm(), particles=100, proposal="bootstrap").run({"o": torch.tensor([clean, broken])})


def test_on_collapse_continue_keeps_the_collapsed_stream_online():
    smc = msp.compile(impossible_hmm(), particles=200, seed=0, proposal="bootstrap", on_collapse="continue")
    state = smc.init()
    for value in [0, 3, 1]:
        state = smc.step(state, {"o": torch.tensor(value)})
    assert float(state.log_evidence) == -math.inf and not bool(torch.isnan(state.log_weights).any())
    assert float(smc.run({"o": torch.tensor([0, 3, 1])}).log_evidence) == -math.inf



KERNELS = [("torch", {"rao_blackwellize": True}), ("torch", {"proposal": "optimal"}),
           pytest.param("numba", {"rao_blackwellize": True}, marks=pytest.mark.skipif(
               importlib.util.find_spec("numba") is None, reason="kernels='numba' needs numba (the jit extra)"))]


@pytest.mark.parametrize("kernels, method", KERNELS)
def test_a_stream_collapsing_in_the_gaussian_block_keeps_its_weights_from_before_the_frame(kernels, method):
    """An observation whose residual overflows in the block (``1e200``): the stream's log-evidence is ``-inf`` and
    its weights are those from before the frame, so every later marginal is still a distribution (the weights
    once snapshotted after the block's residuals came back all zero, and so did the marginals); the other
    streams are the run without the outlier, bit for bit."""
    targets = demonstrators.layout(3)
    net = reaching.build(targets)
    z = torch.stack([demonstrators.human_reach(targets, goal, frames=8, seed=goal).z for goal in range(3)]).double()
    options = dict(particles=200, seed=0, dtype=torch.float64, on_collapse="continue", kernels=kernels, **method)
    clean = msp.compile(net, **options).run({"z": z})
    z[1, 3] = 1e200
    result = msp.compile(net, **options).run({"z": z})
    assert result.log_evidence[1] == -math.inf and bool(torch.isfinite(result.log_evidence[[0, 2]]).all())
    marginal = result.marginal("i")
    torch.testing.assert_close(marginal[1].sum(-1), torch.ones(8, dtype=torch.float64))
    assert torch.equal(marginal[[0, 2]], clean.marginal("i")[[0, 2]])


# -- float64 --------------------------------------------------------------------------------------------------------
def test_float64_runs_on_the_planned_engine_in_float64_and_matches_the_kalman_filter():
    observations = control_clip()
    exact = msp.exact(control_net()).run(observations)
    smc = msp.compile(control_net(), particles=1000, seed=0, proposal="bootstrap", dtype=torch.float64)
    assert_planned(smc)
    assert smc.engine.program.dtype == torch.float64
    state = smc.step(smc.init(), {"y": observations["y"][0], "u": observations["u"][0]})
    assert state.values["x"].dtype == torch.float64
    result = smc.run(replicated(observations))
    assert bias_sigmas((result.mean("x") - exact.mean("x")).sum((1, 2))) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


@pytest.mark.parametrize("method", [dict(proposal="optimal"), dict(rao_blackwellize=True)])
def test_float64_gaussian_block_methods_run_planned(method):
    from motorsim_ppl.models import demonstrators, reaching

    targets = demonstrators.layout(3)
    net = reaching.build(targets)
    z = demonstrators.human_reach(targets, 1, frames=12, seed=0).z
    exact = msp.exact(net).run({"z": z})
    smc = msp.compile(net, particles=300, seed=0, dtype=torch.float64, **method)
    assert_planned(smc)
    result = smc.run({"z": z.double().expand(STREAMS, *z.shape)})
    assert bias_sigmas((result.marginal("i")[..., 1] - exact.marginal("i")[:, 1]).sum(1)) < K_SIGMA


# -- preserve= --------------------------------------------------------------------------------------------------
def hypotheses_net():
    """A static hypothesis i (4 values) pulls x_t towards its level; y_t = x_t + noise (exact: a Kalman bank)."""
    net = msp.DBN("levels")
    net.node("i", msp.Discrete(4), init=cpd.Table([0.4, 0.3, 0.2, 0.1]), cpd=cpd.Persist())
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], np.zeros(1), 1.0),
             cpd=cpd.LinearGaussian([0.7 * np.ones((1, 1))], 0.3 * np.arange(4.0).reshape(4, 1), 0.3,
                                    given=["x[t-1]", "i"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.4, given=["x"]), observed=True)
    return net


def test_preserve_runs_on_the_planned_engine_keeps_every_hypothesis_and_matches_the_exact_bank():
    y = msp.simulate(hypotheses_net(), frames=20, seed=5, dtype=torch.float64)["y"]
    exact = msp.exact(hypotheses_net()).run({"y": y})
    smc = msp.compile(hypotheses_net(), particles=200, seed=0, preserve="i", proposal="bootstrap")
    assert_planned(smc)
    result = smc.run({"y": y.expand(STREAMS, *y.shape)})
    marginal = result.marginal("i")                                        # (B, T, 4)
    # i is static: a value whose mass exceeded the threshold at frame t still has particles at t + 1.
    assert bool(((marginal[:, 1:] > 0) | (marginal[:, :-1] <= 1e-4)).all())
    for value in range(4):
        assert bias_sigmas((marginal[..., value] - exact.marginal("i")[:, value]).sum(1)) < K_SIGMA, value
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    # Both engines draw the same numbers in the same order here: the per-node engine's answer to round-off.
    reference = msp.compile_reference(hypotheses_net(), particles=200, seed=0, preserve="i",
                                      proposal="bootstrap").run({"y": y.expand(STREAMS, *y.shape)})
    assert float((reference.marginal("i") - marginal).abs().max()) < 1e-5


def test_preserve_with_rao_blackwellisation_is_the_per_node_engine_run_on_kernels():
    """Static i, 50 Kalman filters per value: preserving resampling is all but deterministic here, so the planned
    and the per-node engine agree to float32 round-off, and both to the exact bank within 1e-4 (9e-3 without)."""
    y = msp.simulate(hypotheses_net(), frames=20, seed=5, dtype=torch.float64)["y"]
    exact = msp.exact(hypotheses_net()).run({"y": y}).marginal("i")
    planned, reference = (build(hypotheses_net(), particles=200, seed=0, preserve="i", rao_blackwellize=True)
                          for build in (msp.compile, msp.compile_reference))
    assert_planned(planned) and isinstance(reference.engine, SMCEngine)
    ours, theirs = planned.run({"y": y}).marginal("i"), reference.run({"y": y}).marginal("i")
    assert float((ours - theirs).abs().max()) < 1e-6
    assert float((ours - exact).abs().max()) < 1e-4


# -- full-covariance and zero noise -------------------------------------------------------------------------------
Q_FULL = np.array([[0.02, 0.012], [0.012, 0.03]])
R_FULL = np.array([[0.09, 0.05], [0.05, 0.12]])


def full_noise_net(deterministic: bool = False):
    """The control net with correlated noise (``cov=``) on x and y, or y read through a noiseless copy d = x."""
    net = msp.DBN("full-noise")
    net.node("u", msp.Real(1), input=True)
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), cov=np.eye(2)),
             cpd=cpd.LinearGaussian([A, B], np.zeros(2), cov=Q_FULL, given=["x[t-1]", "u"]))
    if deterministic:
        net.node("d", msp.Real(2), cpd=cpd.LinearGaussian([np.eye(2)], np.zeros(2), 0.0, given=["x"]))
        net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.3, given=["d"]), observed=True)
    else:
        net.node("y", msp.Real(2), cpd=cpd.Gaussian(cov=R_FULL, given=["x"]), observed=True)
    return net


@pytest.mark.parametrize("deterministic", [False, True])
def test_full_covariance_and_zero_noise_run_planned_and_match_the_kalman_filter(deterministic):
    u = torch.tensor(np.random.default_rng(2).normal(size=(15, 1)))
    y = msp.simulate(full_noise_net(deterministic), frames=15, seed=3, dtype=torch.float64, inputs={"u": u})["y"]
    y = y.clone()
    y[4, 1] = math.nan   # one coordinate missing: the density of the other under the full covariance
    y[7] = math.nan
    observations = {"y": y, "u": u}
    exact = msp.exact(full_noise_net(deterministic)).run(observations)
    smc = msp.compile(full_noise_net(deterministic), particles=2000, seed=0, proposal="bootstrap")
    assert_planned(smc)
    result = smc.run(replicated(observations))
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    for frame in (4, 14):   # the filtered mean at a partly observed frame and at the end, per coordinate
        for coordinate in range(2):
            error = result.mean("x")[:, frame, coordinate] - exact.mean("x")[frame, coordinate]
            assert bias_sigmas(error) < K_SIGMA, (frame, coordinate)
    if deterministic:
        torch.testing.assert_close(result.mean("d"), result.mean("x"), rtol=0, atol=1e-6)


# (test_per_value_noise_factors_with_the_bootstrap_stay_on_the_per_node_engine: they run planned now,
# tests/test_fused_noise.py.)


# -- mode-indexed weights ------------------------------------------------------------------------------------------
MODE_DYNAMICS = np.array([[[0.95, 0.2], [-0.2, 0.95]], [[0.6, 0.0], [0.3, 0.9]]])   # (mode, D, D)


def mode_weight_net():
    """x_t = W[m] x_{t-1} + N(0, 0.2^2 I), a static mode m with mode-indexed dynamics (exact: a Kalman bank)."""
    net = msp.DBN("modes")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.array([1.0, 0.0]), 0.5),
             cpd=cpd.LinearGaussian([MODE_DYNAMICS], np.zeros((2, 2)), 0.2, given=["x[t-1]", "m"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.3, given=["x"]), observed=True)
    return net


def test_mode_indexed_weights_run_planned_and_match_the_exact_bank():
    y = msp.simulate(mode_weight_net(), frames=15, seed=4, dtype=torch.float64)["y"]
    exact = msp.exact(mode_weight_net()).run({"y": y})
    smc = msp.compile(mode_weight_net(), particles=1000, seed=0, proposal="bootstrap")
    assert_planned(smc)
    result = smc.run({"y": y.expand(STREAMS, *y.shape)})
    assert bias_sigmas((result.marginal("m")[..., 0] - exact.marginal("m")[:, 0]).sum(1)) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    assert bias_sigmas((result.mean("x") - exact.mean("x")).sum((1, 2))) < K_SIGMA
    # With a Gaussian block (the optimal proposal, Rao-Blackwellisation) it runs planned as well: one set of block
    # matrices per mode (test_block_configurations.py).
    assert_planned(msp.compile(mode_weight_net(), particles=20, proposal="optimal"))


# -- Fn CPDs ---------------------------------------------------------------------------------------------------------
def ar_net(with_fn: bool):
    """x_t = 0.9 x_{t-1} + N(0, 0.5^2), y_t = (x_t, x_t) + N(0, 0.4^2 I): as ``Fn`` callables or built-in families."""
    def transition(x):
        return torch.distributions.Independent(torch.distributions.Normal(0.9 * x, 0.5), 1)

    def emission(x):
        return torch.distributions.Independent(torch.distributions.Normal(x.expand(*x.shape[:-1], 2), 0.4), 1)

    net = msp.DBN("ar")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], 0.0, 1.0),
             cpd=cpd.Fn(transition, given=["x[t-1]"]) if with_fn else
             cpd.LinearGaussian([0.9 * np.ones((1, 1))], 0.0, 0.5, given=["x[t-1]"]))
    net.node("y", msp.Real(2), cpd=cpd.Fn(emission, given=["x"]) if with_fn else
             cpd.LinearGaussian([np.ones((2, 1))], np.zeros(2), 0.4, given=["x"]), observed=True)
    return net


def test_fn_cpds_are_called_on_the_batched_parents_and_match_the_kalman_filter():
    y = msp.simulate(ar_net(False), frames=12, seed=6, dtype=torch.float64)["y"].clone()
    y[4, 1] = math.nan   # one coordinate missing: the Fn's Normal marginalised on the other
    exact = msp.exact(ar_net(False)).run({"y": y})
    smc = msp.compile(ar_net(True), particles=1000, seed=0)
    assert_planned(smc) and smc.method == "bootstrap"
    result = smc.run({"y": y.expand(STREAMS, *y.shape)})
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
    for frame in (4, 11):
        assert bias_sigmas(result.mean("x")[:, frame, 0] - exact.mean("x")[frame, 0]) < K_SIGMA, frame
    state = smc.init()   # the node's generator is seeded from the frame's uniforms: online gives the run's bits
    for t in range(y.shape[0]):
        state = smc.step(state, {"y": y[t]})
    assert float(state.log_evidence) == float(smc.run({"y": y}).log_evidence)


def test_a_discrete_fn_transition_matches_the_forward_algorithm():
    move = torch.tensor([[0.8, 0.1, 0.1], [0.15, 0.7, 0.15], [0.1, 0.2, 0.7]])
    emission = [[0.6, 0.2, 0.1, 0.1], [0.1, 0.5, 0.3, 0.1], [0.1, 0.1, 0.2, 0.6]]

    def build(with_fn):
        net = msp.DBN("hmm-fn")
        net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]),
                 cpd=cpd.Fn(lambda h: torch.distributions.Categorical(probs=move[h]), given=["h[t-1]"]) if with_fn
                 else cpd.Table(move.numpy(), given=["h[t-1]"]))
        net.node("o", msp.Discrete(4), cpd=cpd.Table(emission, given=["h"]), observed=True)
        return net

    o = torch.tensor([0, 3, 3, 1, 2, 3, 0, 0, 1])
    exact = msp.exact(build(False)).run({"o": o})
    smc = msp.compile(build(True), particles=500, seed=0, proposal="bootstrap")
    assert_planned(smc)
    result = smc.run({"o": o.expand(STREAMS, -1)})
    for value in range(3):
        assert bias_sigmas((result.marginal("h")[..., value] - exact.marginal("h")[:, value]).sum(1)) < K_SIGMA
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA
