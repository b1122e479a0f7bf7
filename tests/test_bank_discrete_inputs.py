"""Discrete inputs in the batched Kalman bank: the maps (noise, offsets) of each frame chosen by each stream's
input value, the covariance half per (input sequence, missing pattern) class -- against ``ProgramBank`` (the
never-resampled Rao-Blackwellised particles, an independent implementation) and, for smoothing, against the
same maps chosen by a deterministic clock (a path the bank plans without inputs)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler.exact_bank import KalmanBank
from motorsim_ppl.compiler.program_bank import ProgramBank

TOL = 1e-10   # two exact filters in float64: they agree to ~1e-15 (round-off); 1e-10 leaves margin


def regime_net(lagged: bool = False):
    """A static goal ``g`` (2) and a regime ``k`` (3, an input) that picks the dynamics, the noise and the offset of
    ``x`` frame by frame (and its slice-0 prior); a real control ``u`` is read too."""
    rng = np.random.default_rng(0)
    A = 0.6 + 0.4 * rng.random((2, 3, 2, 2)) * np.array([[1.0, 0.2], [-0.2, 1.0]])     # (g, k, 2, 2)
    bias = rng.normal(size=(2, 3, 2))
    scale = np.array([[0.2, 0.5, 1.0], [0.3, 0.1, 0.7]])[..., None] * np.ones(2)      # (g, k, 2)
    net = msp.DBN("regimes")
    net.node("k", msp.Discrete(3), input=True)
    net.node("u", msp.Real(1), input=True)
    net.node("g", msp.Discrete(2), init=cpd.Table([0.4, 0.6]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=rng.normal(size=(3, 2)), scale=[1.0, 0.5, 2.0],
                                                        given=["k"]),
             cpd=cpd.LinearGaussian([A, np.array([[0.5], [-0.3]])], bias=bias, scale=scale,
                                    given=["x[t-1]", "u", "g", "k[t-1]" if lagged else "k"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.4, given=["x"]), observed=True)
    return net


def regime_data(streams: int = 5, frames: int = 14, seed: int = 1):
    rng = np.random.default_rng(seed)
    k = torch.tensor(rng.integers(0, 3, size=(streams, frames)))
    k[3] = k[2]                                            # two streams share an input sequence (one class) ...
    z = torch.tensor(rng.normal(size=(streams, frames, 2)) * 2.0)
    z[1, 0] = float("nan")                                 # ... and differ in it by missing frames
    z[1, 6] = float("nan")
    z[4, 3, 1] = float("nan")                              # a partial frame
    u = torch.tensor(rng.normal(size=(streams, frames, 1)))
    return {"z": z, "k": k, "u": u}


def assert_same(one, other, nodes=("g",), real=("x",)):
    torch.testing.assert_close(one.log_evidence, other.log_evidence, rtol=0, atol=TOL)
    for name in nodes:
        torch.testing.assert_close(one.marginal(name), other.marginal(name), rtol=0, atol=TOL)
    for name in real:
        torch.testing.assert_close(one.mean(name), other.mean(name), rtol=0, atol=TOL)
        torch.testing.assert_close(one.cov(name), other.cov(name), rtol=0, atol=TOL)


def batched_against_program_bank(net, obs, backend, nodes=("g",), online=()):
    """``(bank, result, reference)``: ``msp.exact`` runs the batched bank; its run equals ``ProgramBank``'s
    (``assert_same``), and its online steps equal the run: ``x``'s means (and the marginals of ``online``) to 1e-12
    each frame, the log-evidence to 1e-10."""
    assert isinstance(msp.exact(net), KalmanBank)
    bank = KalmanBank(net, backend=backend)
    reference = ProgramBank(net).run(obs)
    result = bank.run(obs)
    assert_same(result, reference, nodes=nodes)
    state = bank.init()
    for t in range(obs["z"].shape[1]):
        state = bank.step(state, {n: v[:, t] for n, v in obs.items()})
        torch.testing.assert_close(state.mean("x"), result.mean("x")[:, t], rtol=0, atol=1e-12)
        for name in online:
            torch.testing.assert_close(state.marginal(name), result.marginal(name)[:, t], rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence, result.log_evidence, rtol=0, atol=1e-10)
    return bank, result, reference


def test_msp_exact_runs_the_batched_bank_for_a_discrete_input():
    net = regime_net()
    assert isinstance(msp.exact(net), KalmanBank)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_batched_bank_equals_the_program_bank(backend):
    """Streams with their own input sequences, missing frames and a partial frame."""
    net, obs = regime_net(), regime_data()
    batched = KalmanBank(net, backend=backend).run(obs)
    reference = ProgramBank(net).run(obs)
    assert_same(batched, reference)
    # One stream at a time gives the same numbers as the batch (the classes do not mix streams up).
    alone = KalmanBank(net, backend=backend).run({n: v[2] for n, v in obs.items()})
    torch.testing.assert_close(alone.mean("x"), batched.mean("x")[2], rtol=0, atol=TOL)


def test_power_the_inputs_of_each_frame_matter():
    """Frame 0's input for every frame (the bug a bank that plans one input per stream would have) is far off."""
    net, obs = regime_net(), regime_data()
    reference = ProgramBank(net).run(obs)
    frozen = dict(obs, k=obs["k"][:, :1].expand_as(obs["k"]))
    wrong = KalmanBank(net).run(frozen)
    assert float((wrong.log_evidence - reference.log_evidence).abs().max()) > 1.0


def test_online_steps_equal_the_run():
    net, obs = regime_net(), regime_data()
    bank = KalmanBank(net)
    result, state = bank.run(obs), bank.init()
    for t in range(obs["z"].shape[1]):
        state = bank.step(state, {n: v[:, t] for n, v in obs.items()})
        torch.testing.assert_close(state.mean("x"), result.mean("x")[:, t], rtol=0, atol=1e-12)
        torch.testing.assert_close(state.cov("x"), result.cov("x")[:, t], rtol=0, atol=1e-12)
        torch.testing.assert_close(state.marginal("g"), result.marginal("g")[:, t], rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence, result.log_evidence, rtol=0, atol=1e-10)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_an_input_read_at_a_lag_runs_the_batched_bank(backend):
    """``x_t`` given ``k[t-1]`` (slice 0 given ``k_0``): each frame's maps picked by the previous input
    (``BankPlan.lagged_inputs``). Measured: log-evidence within 2.8e-14 of ``ProgramBank``, marginals 4.0e-15,
    moments 4.8e-15. Power: the maps picked by ``k_t`` instead are 25 nats off."""
    net, obs = regime_net(lagged=True), regime_data()
    bank, result, reference = batched_against_program_bank(net, obs, backend)
    unshifted = KalmanBank(regime_net(lagged=True), backend=backend)
    unshifted.plan.lagged_inputs = frozenset()
    assert float((unshifted.run(obs).log_evidence - reference.log_evidence).abs().max()) > 1.0


def both_lags_net(one_cpd: bool = False):
    """``regime_net`` with the input read at both lags: an observed ``w_t`` given ``x_t, k[t-1]`` (its offset and
    noise per previous regime) beside ``x_t`` given ``k``; ``one_cpd``: ``x_t`` itself given ``k`` and ``k[t-1]``
    (its offset per pair), no ``w``."""
    if one_cpd:
        rng = np.random.default_rng(7)
        net = msp.DBN("regime-pairs")
        net.node("k", msp.Discrete(3), input=True)
        net.node("u", msp.Real(1), input=True)
        net.node("g", msp.Discrete(2), init=cpd.Table([0.4, 0.6]))
        net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=rng.normal(size=(3, 2)), scale=1.0, given=["k"]),
                 cpd=cpd.LinearGaussian([np.array([[0.9, 0.1], [-0.1, 0.8]]), np.array([[0.5], [-0.3]])],
                                        bias=rng.normal(size=(2, 3, 3, 2)),
                                        scale=0.2 + rng.random((1, 3, 3, 1)) * np.ones((2, 1, 1, 2)),
                                        given=["x[t-1]", "u", "g", "k", "k[t-1]"]))
        net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.4, given=["x"]), observed=True)
        return net
    net = regime_net()
    net.node("w", msp.Real(1), cpd=cpd.LinearGaussian([np.ones((1, 2))], bias=np.array([[0.5], [-0.4], [1.1]]),
                                                       scale=[0.3, 0.6, 0.2], given=["x", "k[t-1]"]), observed=True)
    return net


def both_lags_data(one_cpd: bool):
    obs = regime_data()
    if not one_cpd:
        obs["w"] = torch.tensor(np.random.default_rng(9).normal(size=(5, 14, 1)))
        obs["w"][2, 5] = float("nan")
        obs["w"][1, 0] = float("nan")
    return obs


@pytest.mark.parametrize("one_cpd", [False, True])
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_an_input_read_at_both_lags_runs_the_batched_bank(backend, one_cpd):
    """``w_t`` given ``k[t-1]`` beside ``x_t`` given ``k`` (or ``x_t`` given both): each frame's maps picked by the
    pair ``(k_t, k_{t-1})`` (``BankPlan.both_lags``: two slots of the joint input value). Measured: log-evidence
    within 1.1e-13 of ``ProgramBank``, marginals 6.6e-15, moments 6.6e-15. Power: the pair read as
    ``(k_t, k_t)`` is 31 nats off (``w``), 60 nats (one CPD)."""
    net, obs = both_lags_net(one_cpd), both_lags_data(one_cpd)
    bank, result, reference = batched_against_program_bank(net, obs, backend, online=("g",))
    unshifted = KalmanBank(both_lags_net(one_cpd), backend=backend)
    index = unshifted.plan.input_index           # joint value 3 k_t + k_{t-1}: read as 3 k_t + k_t instead
    unshifted.plan.input_index = lambda values, previous=None: index(values, previous=previous) // 3 * 4
    assert float((unshifted.run(obs).log_evidence - reference.log_evidence).abs().max()) > 1.0


def latent_reader_net(prior=None):
    """A static goal ``g`` (3) whose prior reads the input ``k_0`` (``k = 1`` rules ``g = 0`` out), a static ``h``
    (2) given ``g`` and ``k_0``, and ``x`` whose maps read ``g``, ``h`` and ``k_t``: the configurations' prior
    differs stream by stream. ``prior``: ``g``'s table (a ``Param`` for gradients)."""
    rng = np.random.default_rng(8)
    table = np.array([[0.5, 0.3, 0.2], [0.0, 0.4, 0.6], [0.7, 0.2, 0.1]]) if prior is None else prior
    net = msp.DBN("latent-reader")
    net.node("k", msp.Discrete(3), input=True)
    net.node("g", msp.Discrete(3), init=cpd.Table(table, given=["k"]))
    net.node("h", msp.Discrete(2), init=cpd.Table(rng.dirichlet(np.ones(2), size=(3, 3)), given=["g", "k"]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=rng.normal(size=(3, 2)), scale=1.0, given=["g"]),
             cpd=cpd.LinearGaussian([np.array([[0.9, 0.1], [-0.1, 0.8]])], bias=rng.normal(size=(3, 2, 3, 2)),
                                    scale=0.4, given=["x[t-1]", "g", "h", "k"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.4, given=["x"]), observed=True)
    return net


def latent_reader_data():
    obs = regime_data()
    obs.pop("u")
    obs["k"][0, 0], obs["k"][1, 0] = 1, 0                  # a stream whose k_0 rules g = 0 out, one where it does not
    return obs


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_a_discrete_latent_reading_an_input_runs_the_batched_bank(backend):
    """``g_0`` given ``k_0``: the prior is planned per input value (``BankPlan.prior_inputs``, ``log_prior``
    ``(V_0, K)``) and each stream weighs the configurations by its own row. ``ProgramBank`` enumerates the same
    configurations (``slice0_configurations(inputs=True)``) and weighs them in the per-node engine. Measured:
    log-evidence within 8.5e-14 of it, marginals 5.1e-15, moments 3.8e-15. Power: every stream weighed by the
    prior at ``k = 0`` is 3.0 nats off; the prior read at the last frame's input instead of frame 0's, 67 nats."""
    net, obs = latent_reader_net(), latent_reader_data()
    bank, result, reference = batched_against_program_bank(net, obs, backend, nodes=("g", "h"), online=("h",))
    assert float(result.marginal("g")[0, :, 0].abs().max()) == 0.0          # ruled out by stream 0's k_0 = 1
    # log p(z | g = v) under each stream's prior: ruled-out values read -inf; mixed by p(g | k_0) it is the evidence.
    by_value = result.log_evidence_by_value["g"][:, -1]                      # (B, 3)
    assert float(by_value[0, 0]) == -np.inf and bool(torch.isfinite(by_value[1:]).all())
    prior_g = torch.log(torch.tensor([[0.5, 0.3, 0.2], [0.0, 0.4, 0.6], [0.7, 0.2, 0.1]], dtype=torch.float64))
    mixed = torch.logsumexp(prior_g[obs["k"][:, 0]] + by_value, -1)
    torch.testing.assert_close(mixed, result.log_evidence, rtol=0, atol=TOL)
    smoothed = bank.smooth(obs)
    torch.testing.assert_close(smoothed.log_evidence, result.log_evidence, rtol=0, atol=TOL)
    torch.testing.assert_close(smoothed.marginal("g")[:, -1], result.marginal("g")[:, -1], rtol=0, atol=TOL)
    broken = KalmanBank(latent_reader_net(), backend=backend)
    broken.plan.prior_index = lambda values: np.zeros(len(next(iter(values.values()))), dtype=np.int64)
    assert float((broken.run(obs).log_evidence - reference.log_evidence).abs().max()) > 1.0


def test_compile_runs_the_exact_bank_where_the_prior_reads_an_input():
    """``msp.compile``'s default picks the exact bank for ``g_0`` given ``k_0`` too (issue 13): the configurations it
    counts against the particles are those positive under some input value, the ones ``msp.exact``'s bank runs
    (6 here; a ``g`` that every ``k`` rules out leaves 4). The run and the smoother are ``msp.exact``'s bits, the
    online steps its evidence; with fewer particles than configurations a filter runs and ``repr`` names it."""
    net, obs = latent_reader_net(), latent_reader_data()
    smc, exact = msp.compile(net, particles=6), msp.exact(net)
    assert smc.method == "exact_bank" and "exact Kalman bank over 6 static configurations" in repr(smc)
    result, reference = smc.run(obs), exact.run(obs)
    assert result.method == "exact_bank"
    assert torch.equal(result.log_evidence, reference.log_evidence)
    for name in ("g", "h"):
        assert torch.equal(result.marginal(name), reference.marginal(name))
        assert torch.equal(result.log_evidence_by(name), reference.log_evidence_by(name))
    assert torch.equal(result.mean("x"), reference.mean("x")) and torch.equal(result.cov("x"), reference.cov("x"))
    assert torch.equal(smc.smooth(obs).marginal("g"), exact.smooth(obs).marginal("g"))
    state = smc.init()
    for t in range(obs["z"].shape[1]):
        state = smc.step(state, {n: v[:, t] for n, v in obs.items()})
    torch.testing.assert_close(state.log_evidence, reference.log_evidence, rtol=0, atol=1e-10)
    fewer = msp.compile(net, particles=5)                      # 6 configurations > 5 particles: a filter
    assert fewer.method == "rao_blackwell" and "method='rao_blackwell', particles=5" in repr(fewer)
    ruled_out = np.array([[0.0, 0.6, 0.4], [0.0, 0.4, 0.6], [0.0, 0.2, 0.8]])     # g = 0 under no k: 4 left
    assert msp.compile(latent_reader_net(ruled_out), particles=4).method == "exact_bank"

@pytest.mark.parametrize("zero", [False, True])
def test_gradients_through_an_input_read_prior(zero):
    """``g``'s table given ``k`` learnable (its softmax logits): the torch bank's gradient of the evidence is the
    particles'. With a zero entry (``k = 1`` rules ``g = 0`` out) the bank's gradient stays finite, since the prior is
    evaluated at the pairs it allows (``BankPlan._prior_given_inputs``), that row held to central finite differences
    here (``ProgramBank``'s, NaN there before ``programs.allowed_log_prob``, by the next test)."""
    obs = latent_reader_data()
    probs = np.array([[0.5, 0.3, 0.2], [0.0 if zero else 0.1, 0.4, 0.5 if zero else 0.5], [0.7, 0.2, 0.1]])
    probs[1] /= probs[1].sum()

    def evidence(make, logits):
        table = msp.Param(probs).as_simplex().with_unconstrained(logits)
        return make(latent_reader_net(table)).run(obs).log_evidence.sum()

    grads = []
    for make in (msp.exact, ProgramBank):
        logits = torch.log(torch.tensor(probs)).requires_grad_()
        evidence(make, logits).backward()
        grads.append(logits.grad)
    assert bool(torch.isfinite(grads[0]).all()) and float(grads[0].abs().max()) > 0.1
    rows = [0, 2] if zero else [0, 1, 2]
    torch.testing.assert_close(grads[0][rows], grads[1][rows], rtol=0, atol=1e-10)
    if zero:
        assert float(grads[0][1, 0]) == 0.0
        for j in (1, 2):
            moved = []
            for h in (1e-5, -1e-5):
                logits = torch.log(torch.tensor(probs))
                logits[1, j] += h
                moved.append(float(evidence(msp.exact, logits)))
            assert abs((moved[0] - moved[1]) / 2e-5 - float(grads[0][1, j])) < 1e-6



def test_per_node_gradients_where_a_zero_prior_entry_rules_a_configuration_out():
    """``ProgramBank`` (the per-node engine) with ``k = 1`` ruling ``g = 0`` out: the allocated prior is evaluated at
    the (stream, configuration) pairs it allows (``programs.allowed_log_prob``), so the gradient of the evidence over
    the table's logits is finite, equal to ``msp.exact``'s (1e-10) and to central finite differences of
    ``ProgramBank``'s own evidence at the finite logits of that row (step 1e-5: agreement to ~1e-9; bound 1e-6).
    Measured: max |gradient - finite difference| 1.5e-9 over the table's 8 finite logits; ``cpd.log_prob`` at every
    pair instead (the old weight) makes row ``k = 1`` NaN."""
    obs = latent_reader_data()
    probs = np.array([[0.5, 0.3, 0.2], [0.0, 0.4, 0.6], [0.7, 0.2, 0.1]])

    def evidence(make, logits):
        table = msp.Param(probs).as_simplex().with_unconstrained(logits)
        return make(latent_reader_net(table)).run(obs).log_evidence.sum()

    grads = []
    for make in (ProgramBank, msp.exact):
        logits = torch.log(torch.tensor(probs)).requires_grad_()
        evidence(make, logits).backward()
        grads.append(logits.grad)
    assert bool(torch.isfinite(grads[0]).all()) and float(grads[0][1].abs().max()) > 0.1
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-10)
    assert float(grads[0][1, 0]) == 0.0                       # the ruled-out entry: nothing moves it
    worst = 0.0
    for i, j in ((1, 1), (1, 2)):
        moved = []
        for h in (1e-5, -1e-5):
            logits = torch.log(torch.tensor(probs))
            logits[i, j] += h
            moved.append(float(evidence(ProgramBank, logits)))
        worst = max(worst, abs((moved[0] - moved[1]) / 2e-5 - float(grads[0][i, j])))
    assert worst < 1e-6

def clocked(frames: int, by_input: bool):
    """A goal ``i`` (2) and a drift read through the frame index: an input ``k_t = t`` or a deterministic
    clock ``p`` (one-hot shift), the same maps either way."""
    rng = np.random.default_rng(2)
    bias = rng.normal(size=(2, frames, 1)) * 0.3
    scale = 0.05 + rng.random((2, frames, 1))
    gains = 0.5 + 0.5 * rng.random((2, frames, 1, 1))
    net = msp.DBN("clocked")
    net.node("i", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))
    if by_input:
        net.node("p", msp.Discrete(frames), input=True)
    else:
        shift = np.eye(frames)[np.minimum(np.arange(frames) + 1, frames - 1)]
        net.node("p", msp.Discrete(frames), init=cpd.Table(np.eye(frames)[0]), cpd=cpd.Table(shift, given=["p[t-1]"]))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
             cpd=cpd.LinearGaussian([gains], bias=bias, scale=scale, given=["x[t-1]", "i", "p"]))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(0.2, given=["x"]), observed=True)
    return net


def test_input_clock_equals_the_deterministic_clock_filtered_and_smoothed():
    frames = 12
    z = torch.tensor(np.random.default_rng(5).normal(size=(3, frames, 1)))
    z[0, 4] = float("nan")
    by_input = msp.exact(clocked(frames, True))
    by_clock = msp.exact(clocked(frames, False))
    assert isinstance(by_input, KalmanBank) and isinstance(by_clock, KalmanBank)
    obs = {"z": z, "p": torch.arange(frames).expand(3, frames)}
    assert_same(by_input.run(obs), by_clock.run({"z": z}), nodes=("i",))
    assert_same(by_input.smooth(obs), by_clock.smooth({"z": z}), nodes=("i",))
    assert_same(by_input.run(obs), ProgramBank(clocked(frames, True)).run(obs), nodes=("i",))


def learned_regimes(name: str, bias) -> msp.DBN:
    """A goal ``g`` and an input ``k`` indexing ``x``'s learnable offset ``bias`` ``(2, 3, 2)``; ``z`` sees ``x``."""
    net = msp.DBN(name)
    net.node("k", msp.Discrete(3), input=True)
    net.node("g", msp.Discrete(2), init=cpd.Table([0.4, 0.6]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=np.zeros(2), scale=1.0),
             cpd=cpd.LinearGaussian([np.array([[0.9, 0.1], [-0.1, 0.8]])], bias=bias, scale=0.5,
                                    given=["x[t-1]", "g", "k"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.4, given=["x"]), observed=True)
    return net


def test_gradients_equal_the_program_bank():
    """A learnable offset indexed by (goal, input): the torch bank's gradient of the evidence is the particles'."""
    obs = regime_data()
    obs.pop("u")
    grads = []
    for make in (KalmanBank, ProgramBank):
        bias = msp.Param(np.random.default_rng(3).normal(size=(2, 3, 2)))
        bias.unconstrained.requires_grad_()
        net = learned_regimes("regimes-learned", bias)
        make(net).run(obs).log_evidence.sum().backward()
        grads.append(bias.unconstrained.grad)
    assert float(grads[0].abs().max()) > 1.0
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-10)


def cued_regime_net(maps: bool = True, cue_lag: bool = False):
    """``regime_net`` with an observed cue ``c ~ p(c | g, k)``: a discrete node that reads the input in its slice
    (``maps=False``: only the cue reads it; ``x`` given ``x[t-1], u, g``; ``cue_lag``: ``c_t`` given ``k[t-1]``,
    ``c_0`` given ``k_0``)."""
    net = regime_net()
    if not maps:
        net = msp.DBN("cue-only")
        net.node("k", msp.Discrete(3), input=True)
        net.node("u", msp.Real(1), input=True)
        net.node("g", msp.Discrete(2), init=cpd.Table([0.4, 0.6]))
        net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=np.zeros(2), scale=1.0),
                 cpd=cpd.LinearGaussian([np.array([[0.9, 0.1], [-0.1, 0.8]]), np.array([[0.5], [-0.3]])],
                                        bias=np.array([[0.3, -0.2], [-0.1, 0.4]]), scale=0.5,
                                        given=["x[t-1]", "u", "g"]))
        net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.4, given=["x"]), observed=True)
    probs = np.random.default_rng(4).dirichlet(np.ones(3), size=(2, 3))               # (g, k, c)
    probs[0, 1] = [0.0, 0.3, 0.7]                                                      # a zero entry too
    lagged = cpd.Table(probs[:, ::-1].copy(), given=["g", "k[t-1]"]) if cue_lag else None
    net.node("c", msp.Discrete(3), init=cpd.Table(probs, given=["g", "k"]) if cue_lag else None,
             cpd=lagged or cpd.Table(probs, given=["g", "k"]), observed=True)
    return net


def cued_data(streams: int = 5, frames: int = 14):
    obs = regime_data(streams, frames)
    cue = torch.tensor(np.random.default_rng(6).integers(0, 3, size=(streams, frames)))
    cue = torch.where((obs["k"] == 1) & (cue == 0), 1, cue)   # (never the zero entry's value under g = 0, k = 1)
    cue[0, 2] = cue[2, 0] = -1                                 # missing cue frames
    return dict(obs, c=cue)


@pytest.mark.parametrize("maps,cue_lag", [(True, False), (False, False), (True, True)])
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_an_observed_discrete_reader_of_the_input_runs_the_batched_bank(backend, maps, cue_lag):
    """Measured: log-evidence within 5.7e-14 of ``ProgramBank`` (2.3e-13 with the cue read at ``k[t-1]``), goal
    marginals 8.9e-15, means of x 2.4e-15, covariances 2.2e-16. Power: the cue weighed at k = 0 in every stream is
    11.2 nats off; the lagged cue read a frame late, 79 nats."""
    net, obs = cued_regime_net(maps, cue_lag), cued_data()
    assert isinstance(msp.exact(net), KalmanBank)
    batched = KalmanBank(net, backend=backend)
    reference = ProgramBank(net).run(obs)
    result = batched.run(obs)
    assert_same(result, reference)
    state = batched.init()
    for t in range(obs["z"].shape[1]):
        state = batched.step(state, {n: v[:, t] for n, v in obs.items()})
        torch.testing.assert_close(state.marginal("g"), result.marginal("g")[:, t], rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence, result.log_evidence, rtol=0, atol=1e-10)


def test_gradients_at_both_lags_equal_the_program_bank():
    """Learnable offsets of ``x`` per (goal, input) and of ``w`` per previous input: the torch bank's gradient of the
    evidence is the particles' (``msp.exact`` picks the torch backend for parameters that require grad)."""
    obs = both_lags_data(False)
    obs.pop("u")
    grads = []
    for make in (msp.exact, ProgramBank):
        rng = np.random.default_rng(3)
        bias, lagged = msp.Param(rng.normal(size=(2, 3, 2))), msp.Param(rng.normal(size=(3, 1)))
        for param in (bias, lagged):
            param.unconstrained.requires_grad_()
        net = learned_regimes("pairs-learned", bias)
        net.node("w", msp.Real(1), cpd=cpd.LinearGaussian([np.ones((1, 2))], bias=lagged, scale=0.3,
                                                           given=["x", "k[t-1]"]), observed=True)
        engine = make(net)
        assert isinstance(engine, KalmanBank if make is msp.exact else ProgramBank)
        engine.run(obs).log_evidence.sum().backward()
        grads.append(torch.cat([bias.unconstrained.grad.flatten(), lagged.unconstrained.grad.flatten()]))
    assert float(grads[0].abs().max()) > 1.0
    torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-10)


@pytest.mark.parametrize("make", ["bank", "smoothed", "compiled", "particles", "forward"])
def test_a_single_stream_reads_evidence_by_value_as_it_reads_marginals(make):
    """The contract's shapes (../shared/DESIGN.md): a single stream is ``B = 1`` inside and squeezed in what the API
    returns. ``log_evidence_by_value`` is a raw field like ``marginals``, ``(B, T, K)``, ``(1, T, K)`` for one
    stream; ``log_evidence_by(name)`` squeezes it to ``(T, K)`` as ``marginal(name)`` does. An unbatched
    observation's per-value evidence is the exact engines' batched row (the input-read prior's ``(1, K)``
    included). Engines: the bank (the input-read prior), its smoother, ``msp.compile``'s exact bank, a particle
    filter's estimate (the reaching model; shapes only) and discrete forward filtering."""
    if make == "forward":
        net = msp.DBN("cued-chain")
        net.node("g", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]))
        net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.8, 0.2], [0.3, 0.7], [0.5, 0.5]], given=["g"]), observed=True)
        obs = {"o": torch.tensor(np.random.default_rng(4).integers(0, 2, size=(3, 9)))}
    elif make == "particles":                      # reaches a human made: no hypothesis is lost (finite estimates)
        from motorsim_ppl.models import demonstrators, reaching

        targets = demonstrators.layout(3, jitter=0.002, seed=0)
        net = reaching.build(targets)
        obs = {"z": torch.stack([demonstrators.human_reach(targets, g, frames=5, seed=g).z for g in range(3)])}
    else:
        net, obs = latent_reader_net(), latent_reader_data()
    run = {"bank": lambda o: msp.exact(net).run(o), "smoothed": lambda o: msp.exact(net).smooth(o),
           "compiled": lambda o: msp.compile(net, particles=6).run(o), "forward": lambda o: msp.exact(net).run(o),
           "particles": lambda o: msp.compile(net, particles=200, rao_blackwellize=True).run(o)}[make]
    batched, single = run(obs), run({n: v[0] for n, v in obs.items()})
    frames = next(iter(obs.values())).shape[1]
    for name in single.log_evidence_by_value:
        card = single.marginals[name].shape[-1]
        assert tuple(single.log_evidence_by_value[name].shape) == tuple(single.marginals[name].shape) == (1, frames,
                                                                                                           card)
        assert tuple(single.log_evidence_by(name).shape) == tuple(single.marginal(name).shape) == (frames, card)
        assert tuple(batched.log_evidence_by(name).shape) == (len(batched.log_evidence), frames, card)
        if make != "particles":                    # (its draws for one stream are not the batch's first)
            torch.testing.assert_close(single.log_evidence_by(name), batched.log_evidence_by(name)[0], rtol=0,
                                       atol=TOL)
    assert len(single.log_evidence_by_value) >= 1
