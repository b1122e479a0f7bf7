"""Discrete latents switched by a known input in the Kalman bank (``compiler/bank_switches.py``).

A phase ``h`` that stays or advances as a cue ``k`` (an input given per frame and per stream) says, one-hot:
each configuration ``(g, h_0)`` follows one path per stream, so the bank stays exact. Held against a
brute-force oracle written here (every stream's paths enumerated by hand, one textbook Kalman filter and RTS
smoother per path in numpy, nothing of the package's engines) at 1e-10, and against the per-node SMC filter
within its Monte Carlo error.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler.exact_bank import KalmanBank
from motorsim_ppl.compiler.program_bank import ProgramBank

TOL = 1e-10   # two exact filters in float64 agree to ~1e-14 (round-off); 1e-10 leaves margin
PRIOR_G, PRIOR_H, SENSOR = np.array([0.4, 0.6]), np.array([0.5, 0.3, 0.2]), 0.3
PHASES = 3


def advance(h: int, k: int, skip: bool) -> int:
    """The phase rule the tables encode: cue 0 stays, cue 1 advances (cue 2, with ``skip``, advances twice)."""
    return (h + k) % PHASES if skip or k < 2 else (h + 2) % PHASES


def parameters(real_reads_cue: bool):
    """``A``, ``bias``, ``scale`` of ``x_t`` per ``(g, h, k)`` (the cue ignored unless ``real_reads_cue``)."""
    rng = np.random.default_rng(0)
    shape = (2, PHASES, 3 if real_reads_cue else 1)
    return 0.5 + 0.45 * rng.random(shape), rng.normal(size=shape) * 1.5, 0.2 + rng.random(shape)


def switched_net(lag: bool = False, real_reads_cue: bool = False, cues: int = 2, bias=None) -> msp.DBN:
    """A static goal ``g`` (2) and a phase ``h`` (3) switched by the cue ``k`` (``cues`` values; at ``[t-1]``
    with ``lag``); ``x`` reads ``(g, h)`` (and ``k``, ``real_reads_cue``); ``bias`` replaces ``x``'s offsets
    (a ``Param`` to learn)."""
    table = np.zeros((PHASES, cues, PHASES))
    for h in range(PHASES):
        for k in range(cues):
            table[h, k, advance(h, k, skip=True)] = 1.0
    offsets = bias
    A, bias, scale = parameters(real_reads_cue)
    net = msp.DBN("switched")
    net.node("k", msp.Discrete(cues), input=True)
    net.node("g", msp.Discrete(2), init=cpd.Table(PRIOR_G))
    net.node("h", msp.Discrete(PHASES), init=cpd.Table(PRIOR_H),
             cpd=cpd.Table(table, given=["h[t-1]", "k[t-1]" if lag else "k"]))
    given = ["x[t-1]", "g", "h"] + (["k"] if real_reads_cue else [])
    squeeze = (slice(None), slice(None)) if real_reads_cue else (slice(None), slice(None), 0)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
             cpd=cpd.LinearGaussian([A[squeeze][..., None, None]], bias=bias[squeeze][..., None] if offsets is None
                                    else offsets,
                                    scale=scale[squeeze][..., None], given=given))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(SENSOR, given=["x"]), observed=True)
    return net


def switched_data(streams: int = 5, frames: int = 12, cues: int = 2, seed: int = 1) -> dict:
    rng = np.random.default_rng(seed)
    k = torch.tensor(rng.integers(0, cues, size=(streams, frames)))
    k[3] = k[2]                                    # two streams share a cue sequence ...
    z = torch.tensor(rng.normal(size=(streams, frames, 1)) * 2.0)
    z[3, 4] = float("nan")                         # ... and differ by a missing frame
    z[0, 0] = float("nan")
    z[1, 7:9] = float("nan")
    return {"z": z, "k": k}


# -- the oracle --------------------------------------------------------------------------------------------
def oracle(obs: dict, lag: bool = False, real_reads_cue: bool = False, successor=None) -> dict:
    """Per stream, every configuration ``(g, h_0)``'s phase path by the rule, one scalar Kalman filter and RTS
    smoother each; mixed by the exact weights. ``successor`` replaces the rule (the power check)."""
    successor = successor or (lambda h, k: advance(h, k, skip=True))
    A, bias, scale = parameters(real_reads_cue)
    z, cue = obs["z"].numpy()[..., 0], obs["k"].numpy()
    streams, frames = z.shape
    out = {key: np.zeros((streams, frames) + shape) for key, shape in
           (("g", (2,)), ("h", (PHASES,)), ("mean", ()), ("var", ()), ("smooth_mean", ()), ("smooth_var", ()),
            ("smooth_h", (PHASES,)))}
    out["log_evidence"] = np.zeros(streams)
    for b in range(streams):
        runs = []
        for g in range(2):
            for h0 in range(PHASES):
                path = [h0]
                for t in range(1, frames):
                    path.append(successor(path[-1], cue[b, t - 1] if lag else cue[b, t]))
                maps = [(A[g, h, c if real_reads_cue else 0], bias[g, h, c if real_reads_cue else 0],
                         scale[g, h, c if real_reads_cue else 0] ** 2) for h, c in zip(path, cue[b])]
                runs.append((g, path, math.log(PRIOR_G[g] * PRIOR_H[h0])) + kalman(z[b], maps))
        log_joint = np.array([[r[2] + r[3][: t + 1].sum() for r in runs] for t in range(frames)])   # (T, C)
        weights = np.exp(log_joint - log_joint.max(1, keepdims=True))
        weights /= weights.sum(1, keepdims=True)
        out["log_evidence"][b] = np.logaddexp.reduce(log_joint[-1])
        for c, (g, path, _, _, mean, _, smooth_mean, _) in enumerate(runs):
            out["g"][b, :, g] += weights[:, c]
            out["h"][b, np.arange(frames), path] += weights[:, c]
            out["smooth_h"][b, np.arange(frames), path] += weights[-1, c]
            for key, w, m in (("mean", weights[:, c], mean), ("smooth_mean", weights[-1, c], smooth_mean)):
                out[key][b] += w * m
        for c, run in enumerate(runs):
            mean, var, smooth_mean, smooth_var = run[4:]
            out["var"][b] += weights[:, c] * (var + (mean - out["mean"][b]) ** 2)
            out["smooth_var"][b] += weights[-1, c] * (smooth_var + (smooth_mean - out["smooth_mean"][b]) ** 2)
    return out


def kalman(z: np.ndarray, maps: list) -> tuple:
    """``(log p(z_t | z_<t) (T,), filtered means, variances, smoothed means, variances)`` of
    ``x_0 ~ N(0, 1)``, ``x_t = a x_{t-1} + c + N(0, q)``, ``z_t = x_t + N(0, SENSOR^2)`` (NaN: missing)."""
    frames = len(z)
    log_p, mean, var, prior_mean, prior_var = (np.zeros(frames) for _ in range(5))
    for t in range(frames):
        a, c, q = maps[t]
        m, v = (0.0, 1.0) if t == 0 else (a * mean[t - 1] + c, a * a * var[t - 1] + q)
        prior_mean[t], prior_var[t] = m, v
        if not np.isnan(z[t]):
            s = v + SENSOR**2
            log_p[t] = -0.5 * (math.log(2 * math.pi * s) + (z[t] - m) ** 2 / s)
            m, v = m + v / s * (z[t] - m), v - v * v / s
        mean[t], var[t] = m, v
    smooth_mean, smooth_var = mean.copy(), var.copy()
    for t in range(frames - 2, -1, -1):
        gain = var[t] * maps[t + 1][0] / prior_var[t + 1]
        smooth_mean[t] = mean[t] + gain * (smooth_mean[t + 1] - prior_mean[t + 1])
        smooth_var[t] = var[t] + gain * gain * (smooth_var[t + 1] - prior_var[t + 1])
    return log_p, mean, var, smooth_mean, smooth_var


def assert_oracle(result, reference: dict, smoothed: bool = False, tol: float = TOL):
    prefix = "smooth_" if smoothed else ""
    np.testing.assert_allclose(result.log_evidence.numpy(), reference["log_evidence"], rtol=0, atol=tol)
    np.testing.assert_allclose(result.marginal("g").numpy(), reference["g"] if not smoothed else
                               np.broadcast_to(reference["g"][:, -1:], reference["g"].shape), rtol=0, atol=tol)
    np.testing.assert_allclose(result.marginal("h").numpy(), reference[f"{prefix}h" if smoothed else "h"],
                               rtol=0, atol=tol)
    np.testing.assert_allclose(result.mean("x").numpy()[..., 0], reference[f"{prefix}mean"], rtol=0, atol=tol)
    np.testing.assert_allclose(result.cov("x").numpy()[..., 0, 0], reference[f"{prefix}var"], rtol=0, atol=tol)


# -- exact against the oracle ------------------------------------------------------------------------------
CASES = [dict(), dict(lag=True), dict(real_reads_cue=True, cues=3)]


@pytest.mark.parametrize("backend", ["numpy", "torch"])
@pytest.mark.parametrize("case", CASES, ids=["cue", "lagged_cue", "real_reads_cue"])
def test_switched_bank_equals_the_enumerated_paths(backend, case):
    """Filtering and RTS smoothing, streams with their own cues and missing frames. Measured: within 2e-14 of
    the oracle."""
    cues = case.get("cues", 2)
    net, obs = switched_net(**case), switched_data(cues=cues)
    assert isinstance(msp.exact(net), KalmanBank)
    bank = KalmanBank(net, backend=backend)
    options = {k: v for k, v in case.items() if k != "cues"}
    reference = oracle(obs, **options)
    assert_oracle(bank.run(obs), reference)
    assert_oracle(bank.smooth(obs), reference, smoothed=True)
    # One stream alone gives its row of the batch (the classes do not mix streams up).
    alone = bank.run({n: v[2] for n, v in obs.items()})
    torch.testing.assert_close(alone.marginal("h"), torch.as_tensor(reference["h"][2]), rtol=0, atol=TOL)


def test_switched_bank_equals_the_program_bank():
    """``ProgramBank`` (one never-resampled Rao-Blackwellised particle per configuration, its phase drawn from the
    one-hot table) is an independent implementation too."""
    net, obs = switched_net(real_reads_cue=True, cues=3), switched_data(cues=3)
    result, reference = KalmanBank(net).run(obs), ProgramBank(net).run(obs)
    torch.testing.assert_close(result.log_evidence, reference.log_evidence, rtol=0, atol=TOL)
    for name in ("g", "h"):
        torch.testing.assert_close(result.marginal(name), reference.marginal(name), rtol=0, atol=TOL)
    torch.testing.assert_close(result.mean("x"), reference.mean("x"), rtol=0, atol=TOL)


@pytest.mark.parametrize("case", CASES[:2], ids=["cue", "lagged_cue"])
def test_online_steps_equal_the_run(case):
    net, obs = switched_net(**case), switched_data()
    bank = KalmanBank(net)
    result, state = bank.run(obs), bank.init()
    for t in range(obs["z"].shape[1]):
        state = bank.step(state, {n: v[:, t] for n, v in obs.items()})
        for name in ("g", "h"):
            torch.testing.assert_close(state.marginal(name), result.marginal(name)[:, t], rtol=0, atol=1e-12)
        torch.testing.assert_close(state.mean("x"), result.mean("x")[:, t], rtol=0, atol=1e-12)
        torch.testing.assert_close(state.cov("x"), result.cov("x")[:, t], rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence, result.log_evidence, rtol=0, atol=1e-10)


def test_power_a_broken_successor_is_far_off():
    """The oracle with the cue's successor read one frame late (the bank's ``k`` as if it were ``k[t-1]``) and
    with the cue ignored (every phase static) disagrees with the bank by nats: the comparisons above can fail."""
    net, obs = switched_net(), switched_data()
    result = KalmanBank(net).run(obs)
    late = oracle(obs, lag=True)
    static = oracle(obs, successor=lambda h, k: h)
    for wrong in (late, static):
        assert float(np.abs(result.log_evidence.numpy() - wrong["log_evidence"]).max()) > 1.0


def test_gradients_equal_the_program_bank():
    """A learnable offset per (goal, phase): the torch bank's gradient of the evidence along the switched paths is
    the never-resampled particles'."""
    obs, grads = switched_data(), []
    for make in (KalmanBank, ProgramBank):
        bias = msp.Param(np.random.default_rng(3).normal(size=(2, PHASES, 1)))
        bias.unconstrained.requires_grad_()
        make(switched_net(bias=bias)).run(obs).log_evidence.sum().backward()
        grads.append(bias.unconstrained.grad)
    assert float(grads[0].abs().max()) > 1.0
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-10)


# -- msp.compile's choice ------------------------------------------------------------------------------------
def test_compile_runs_the_exact_bank_for_a_switch_within_the_particles():
    """Six configurations (goal x first phase), no more than the particles: the default compile runs the bank,
    says so, and gives ``msp.exact``'s numbers (run and online); fewer particles than configurations, or
    ``rao_blackwellize=True``, keep the filter."""
    net, obs = switched_net(), switched_data()
    smc = msp.compile(net, particles=6)
    assert smc.method == "exact_bank" and "6 configurations on deterministic paths" in repr(smc)
    result, exact = smc.run(obs), msp.exact(net).run(obs)
    torch.testing.assert_close(result.log_evidence, exact.log_evidence, rtol=0, atol=0)
    torch.testing.assert_close(result.marginal("h"), exact.marginal("h"), rtol=0, atol=0)
    state = smc.init()
    for t in range(obs["z"].shape[1]):
        state = smc.step(state, {n: v[:, t] for n, v in obs.items()})
    torch.testing.assert_close(state.log_evidence, exact.log_evidence, rtol=0, atol=1e-10)
    assert msp.compile(net, particles=5).method == "rao_blackwell"
    assert msp.compile(net, rao_blackwellize=True).method == "rao_blackwell"


def test_compile_keeps_the_filter_for_a_random_switch():
    table = np.zeros((PHASES, 2, PHASES))
    for h in range(PHASES):
        table[h, 0, h] = table[h, 1, (h + 1) % PHASES] = 1.0
    table[0, 1] = [0.0, 0.5, 0.5]
    smc = msp.compile(line_net("noisy", cpd.Table(table, given=["h[t-1]", "k"])))
    assert smc.method != "exact_bank"


# -- errors --------------------------------------------------------------------------------------------------
def test_a_cue_outside_its_values_names_the_input_and_the_frame():
    net, obs = switched_net(), switched_data()
    obs["k"][2, 5] = 2
    with pytest.raises(msp.ModelError, match=r"input node 'k' is 2 at frame 5 \(stream 2\), outside its values 0..1"):
        msp.exact(net).run(obs)
    bank = msp.exact(net)
    with pytest.raises(msp.ModelError, match="input node 'k' is 7 at stream 1 of this frame"):
        bank.step(bank.init(), {"z": obs["z"][:, 0], "k": torch.tensor([0, 7, 0, 0, 1])})
    obs["k"][2, 5] = -1
    with pytest.raises(msp.ModelError, match=r"input node 'k' is missing \(NaN / -1\) at frame 5 \(stream 2\)"):
        msp.exact(net).run(obs)


def line_net(name: str, switch) -> msp.DBN:
    """A phase ``h`` with step CPD ``switch`` (a ``Table`` over ``given``) driving a random walk ``x``."""
    net = msp.DBN(name)
    net.node("k", msp.Discrete(2), input=True)
    net.node("h", msp.Discrete(PHASES), init=cpd.Table(PRIOR_H), cpd=switch)
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
             cpd=cpd.LinearGaussian([np.ones((PHASES, 1, 1))], bias=np.arange(PHASES)[:, None] * 1.0, scale=1.0,
                                    given=["x[t-1]", "h"]))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(SENSOR, given=["x"]), observed=True)
    return net


def test_a_switch_that_is_not_one_hot_given_the_input_is_refused():
    """One row of ``p(h_t | h_t-1, k_t)`` that branches: the configurations would branch every frame."""
    table = np.zeros((PHASES, 2, PHASES))
    for h in range(PHASES):
        table[h, 0, h] = table[h, 1, (h + 1) % PHASES] = 1.0
    table[0, 1] = [0.0, 0.5, 0.5]
    net = line_net("noisy", cpd.Table(table, given=["h[t-1]", "k"]))
    with pytest.raises(msp.ModelError, match=r"'h' changes over time at random .*not one-hot given the inputs "
                                             r"\['k'\].*exponential in T"):
        msp.exact(net)


def test_a_switch_that_reads_an_observed_node_is_refused():
    """A phase moved by what is *seen* (an observed discrete node, not a known input) is not fixed in advance."""
    net = line_net("reads_observed", cpd.Table(np.tile(np.eye(PHASES)[:, None], (1, 2, 1)), given=["h[t-1]", "o[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.9, 0.1], [0.5, 0.5], [0.1, 0.9]], given=["h"]), observed=True)
    with pytest.raises(msp.ModelError, match=r"'h' reads \['o\[t-1\]'\], which are neither discrete latents nor "
                                             r"discrete inputs"):
        msp.exact(net)


# -- SMC against the exact bank ------------------------------------------------------------------------------
def simulated(frames: int = 12, cues: int = 3, seed: int = 4) -> dict:
    """One stream drawn from ``switched_net(real_reads_cue=True, cues=cues)`` with ``g = 1``, ``h_0 = 0``, by hand."""
    rng = np.random.default_rng(seed)
    A, bias, scale = parameters(True)
    g, h, k = 1, 0, rng.integers(0, cues, size=frames)
    x, z = rng.normal(), []
    for t in range(frames):
        if t:
            h = advance(h, k[t], skip=True)
            x = A[g, h, k[t]] * x + bias[g, h, k[t]] + scale[g, h, k[t]] * rng.normal()
        z.append(x + SENSOR * rng.normal())
    return {"z": torch.tensor(z).reshape(1, frames, 1), "k": torch.tensor(k).reshape(1, frames)}


# Student t with R - 1 = 15 dof: P(|t| > 6) = 2.4e-5 per cell; 12 frames x 5 cells per method and the
# log-evidence keep the false-alarm rate below 4e-3 (fixed seeds: a one-off risk), as tests/test_exact_discrete.py.
T_BOUND, REPLICATES, PARTICLES = 6.0, 16, 2000


@pytest.mark.parametrize("proposal, rao_blackwellize", [("bootstrap", None), (None, True)])
def test_smc_agrees_with_the_switched_bank_within_monte_carlo_error(proposal, rao_blackwellize):
    """``R`` replicate streams of one simulated clip, each an independent filter: the spread across them is the
    Monte Carlo standard error (floored at the i.i.d. ``sqrt(p (1 - p) / P)``). Measured: t at most 2.4
    (bootstrap) and 0.09 (Rao-Blackwellised); the log-evidence's t 0.84 and 0.13. Power: the bank with the
    successor read a frame late (``switch_paths``) puts t at 712 (bootstrap) and 3268 (Rao-Blackwellised)."""
    clip = simulated()
    batch = {n: v.expand(REPLICATES, *v.shape[1:]).clone() for n, v in clip.items()}
    net = switched_net(real_reads_cue=True, cues=3)
    exact = msp.exact(net).run(clip)
    smc = msp.compile(net, particles=PARTICLES, seed=3, proposal=proposal, rao_blackwellize=rao_blackwellize)
    assert smc.method == ("bootstrap" if proposal else "rao_blackwell")
    result = smc.run(batch)
    for name in ("g", "h"):
        estimate, truth = result.marginal(name).numpy(), exact.marginal(name).numpy()
        floor = np.sqrt(truth * (1 - truth) / PARTICLES)
        standard_error = np.maximum(estimate.std(0, ddof=1), floor) / math.sqrt(REPLICATES)
        t_max = float(np.max(np.abs(estimate.mean(0) - truth) / np.maximum(standard_error, 1e-12)))
        assert t_max < T_BOUND, (name, t_max)
    errors = result.log_evidence.numpy() - float(exact.log_evidence)
    assert abs(errors.mean()) / (errors.std(ddof=1) / math.sqrt(REPLICATES)) < T_BOUND


# -- no Gaussian block: forward filtering with a transition per frame and stream ------------------------------
def cued_chain(lag: bool = False):
    """All discrete: ``h`` (3) moved by the cue ``k`` (2) through a random (not one-hot) table, seen through ``o``."""
    rng = np.random.default_rng(7)
    move = rng.dirichlet(np.ones(PHASES), size=(PHASES, 2))                  # (h[t-1], k, h)
    emit = rng.dirichlet(np.ones(2), size=PHASES)                            # (h, o)
    net = msp.DBN("cued_chain")
    net.node("k", msp.Discrete(2), input=True)
    net.node("h", msp.Discrete(PHASES), init=cpd.Table(PRIOR_H), cpd=cpd.Table(move, given=["h[t-1]",
                                                                                           "k[t-1]" if lag else "k"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(emit, given=["h"]), observed=True)
    return net, move, emit


def enumerated_chain(move, emit, o: np.ndarray, k: np.ndarray) -> tuple:
    """Brute force over every path ``h_0:T-1`` of one stream: filtering marginals ``(T, 3)`` and log-evidence."""
    frames = len(o)
    paths = np.array(np.meshgrid(*[np.arange(PHASES)] * frames, indexing="ij")).reshape(frames, -1)   # (T, 3^T)
    log_p = np.log(PRIOR_H[paths[0]])
    marginals, log_evidence = np.zeros((frames, PHASES)), None
    for t in range(frames):
        if t:
            log_p = log_p + np.log(move[paths[t - 1], k[t], paths[t]])
        if o[t] >= 0:
            log_p = log_p + np.log(emit[paths[t], o[t]])
        # p(h_t, o_0:t) sums the paths' weights up to t; the frames after t sum to one under the prior.
        weights = np.exp(log_p - log_p.max())
        for v in range(PHASES):
            marginals[t, v] = weights[paths[t] == v].sum() / weights.sum()
        log_evidence = np.log(np.exp(log_p - log_p.max()).sum()) + log_p.max()
    return marginals, log_evidence


def test_forward_filtering_takes_the_cue_in_the_transition():
    """``discrete_forward`` contracts the input's one-hot evidence into ``p(h_t | h_t-1, k_t)``: a transition per
    frame and per stream. Measured: within 9e-16 of brute force. Power: brute force fed ``k[t-1]`` instead moves
    the marginals by up to 0.33 (0.16 on the stream with a missing frame)."""
    net, move, emit = cued_chain()
    rng = np.random.default_rng(8)
    o, k = rng.integers(0, 2, size=(3, 6)), rng.integers(0, 2, size=(3, 6))
    o[1, 2] = -1                                                             # a missing frame
    engine = msp.exact(net)
    assert engine.method == "discrete_forward"
    result = engine.run({"o": torch.tensor(o), "k": torch.tensor(k)})
    for b in range(3):
        marginals, log_evidence = enumerated_chain(move, emit, o[b], k[b])
        np.testing.assert_allclose(result.marginal("h")[b].numpy(), marginals, rtol=0, atol=TOL)
        np.testing.assert_allclose(float(result.log_evidence[b]), log_evidence, rtol=0, atol=TOL)
        late = enumerated_chain(move, emit, o[b], np.concatenate([k[b, :1], k[b, :-1]]))[0]
        assert np.abs(late - marginals).max() > 0.1


def test_a_clocks_learnable_offsets_get_their_gradient():
    """A deterministic clock with its offsets per (goal, frame) a ``Param``: only the step maps hold it, which the
    bank's choice of backend did not look at (numpy, no gradient: ``backward`` raised). Measured: the
    particles' gradient to 3.6e-15."""
    frames, grads = 8, []
    z = torch.tensor(np.random.default_rng(5).normal(size=(3, frames, 1)))
    shift = np.eye(frames)[np.minimum(np.arange(frames) + 1, frames - 1)]
    for make in (KalmanBank, ProgramBank):
        bias = msp.Param(np.random.default_rng(2).normal(size=(2, frames, 1)) * 0.3)
        bias.unconstrained.requires_grad_()
        net = msp.DBN("clock")
        net.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))
        net.node("p", msp.Discrete(frames), init=cpd.Table(np.eye(frames)[0]), cpd=cpd.Table(shift, given=["p[t-1]"]))
        net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
                 cpd=cpd.LinearGaussian([np.full((2, frames, 1, 1), 0.8)], bias=bias, scale=0.5,
                                        given=["x[t-1]", "i", "p"]))
        net.node("z", msp.Real(1), cpd=cpd.Gaussian(0.2, given=["x"]), observed=True)
        make(net).run({"z": z}).log_evidence.sum().backward()
        grads.append(bias.unconstrained.grad)
    assert float(grads[0].abs().max()) > 1.0
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-10)
