"""SQMC for the bootstrap and Rao-Blackwellised filters on the planned kernels (``compile(qmc=True)``).

The kernels' own randomness comes from one randomised Sobol set per stream and frame: the discrete
nodes invert their flat CDFs at its uniforms, the real ones take ``Phi^-1`` of them, and the set's first
coordinate picks the Hilbert-ordered ancestors at the end of the frame before (``Buffers.draw_points``,
``Resampling.sqmc_move_resample``). Tiers: the planned engine is chosen; per-cell errors over replicate
streams against exact answers (a Kalman bank; an enumerated switching filter), |t| < 4 at fixed seeds;
the TV-against-particles slope steeper than the i.i.d. filter's (slow); run against pickled steps, bit for
bit; and a move tied to its ancestor (the resampling coordinate reused) failing the same checks.
"""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import qmc
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.models import demonstrators, reaching

try:
    from .test_imm import enumerated_switching_filter
except ImportError:   # tests/ is not a package
    from test_imm import enumerated_switching_filter

REPLICATES, T_BOUND = 16, 4.0
OPTIONS = {"bootstrap": {"proposal": "bootstrap"}, "rao_blackwell": {"rao_blackwellize": True}}


def hybrid_net():
    """A static context and goal (``p(g | ctx)``) steering a 1-D position seen in noise: the exact answer is
    a Kalman bank over the four positive-prior configurations."""
    net = msp.DBN("sqmc-hybrid")
    net.node("ctx", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("g", msp.Discrete(3), init=cpd.Table([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]], given=["ctx"]),
             cpd=cpd.Persist())
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.1),
             cpd=cpd.LinearGaussian([0.9], bias=[[-0.02], [0.0], [0.02]], scale=0.05, given=["pos[t-1]", "g"]))
    net.node("obs", msp.Real(1), cpd=cpd.Gaussian(0.05, given=["pos"]), observed=True)
    return net


def hybrid_case(frames: int = 14):
    """The hybrid net, one sequence it generated (two frames missing) and its exact filter."""
    net = hybrid_net()
    obs = torch.as_tensor(msp.simulate(net, frames, seed=11)["obs"]).clone()
    obs[[4, 9]] = math.nan
    exact = msp.exact(net).run({"obs": obs})
    return net, obs, {"g": exact.marginal("g").double().numpy(), "ctx": exact.marginal("ctx").double().numpy()}, \
        float(exact.log_evidence)


def switching_case():
    """Reaching with a switching goal (``stay=0.9``), 2 targets, 12 frames of a feint, two missing: exact by
    enumerating the 4,096 goal sequences (``test_imm.enumerated_switching_filter``)."""
    targets = demonstrators.layout(2)
    clip = demonstrators.human_reach(targets, 0, frames=12, seed=1, switch_to=1, switch_at=0.3, duration=0.5)
    z = clip.z.double().numpy().copy()
    z[[3, 8]] = np.nan
    posterior, log_evidence = enumerated_switching_filter(z, targets, 0.9)
    return reaching.build(targets, stay=0.9), torch.tensor(z, dtype=torch.float32), {"i": posterior}, log_evidence


def replicate_errors(net, observed: dict, exact: dict, log_evidence: float, particles: int, **options):
    """``(max |t| over cells, |t| of the log-evidence)`` over ``REPLICATES`` independent streams of one sequence.

    The spread across streams estimates each cell's Monte Carlo standard error, floored at the i.i.d. value
    ``sqrt(p (1 - p) / P)`` where every stream agrees (the repo's pattern, ``test_exact_discrete._smc_errors``).
    """
    smc = msp.compile(net, particles=particles, seed=0, qmc=True, **options)
    assert isinstance(smc.engine, FusedEngine) and smc.engine.sqmc_moves
    batch = {name: value.expand(REPLICATES, *value.shape) for name, value in observed.items()}
    result = smc.run(batch)
    worst = 0.0
    for name, truth in exact.items():
        estimate = result.marginal(name).double().numpy()                       # (R, T, K)
        floor = np.sqrt(truth * (1 - truth) / particles)
        error = np.abs(estimate.mean(0) - truth)
        standard_error = np.maximum(estimate.std(0, ddof=1), floor) / math.sqrt(REPLICATES)
        worst = max(worst, float(np.max(error / np.maximum(standard_error, 1e-12))))
    errors = result.log_evidence.double().numpy() - log_evidence
    return worst, float(abs(errors.mean()) / (errors.std(ddof=1) / math.sqrt(REPLICATES)))


@pytest.mark.parametrize("method", ["bootstrap", "rao_blackwell"])
def test_sqmc_runs_on_the_planned_kernels(method):
    net = reaching.build(demonstrators.layout(3))
    smc = msp.compile(net, particles=64, qmc=True, **OPTIONS[method])
    assert isinstance(smc.engine, FusedEngine) and smc.engine.qmc and smc.engine.sqmc_moves
    assert smc.method == method and repr(smc).endswith("qmc=True)") and "per-node" not in repr(smc)
    assert smc.engine.ess_threshold == 1.0          # SQMC resamples every step unless told otherwise
    plain = msp.compile(net, particles=64, **OPTIONS[method])
    assert not plain.engine.qmc and not plain.engine.sqmc_moves   # off unless asked for (optimal: on)


def test_sqmc_with_a_user_proposal_runs_on_the_planned_engine():
    """A user's draws come from its own code, not from the points; the nodes it leaves to the kernels, and the
    resampling, take theirs (docs/engine.md; tests/test_fused_proposals.py holds it to the Kalman filter)."""
    from motorsim_ppl.inference.fused import FusedEngine

    def prior_draw(t, previous, frame, generator):
        return {}

    smc = msp.compile(hybrid_net(), particles=32, proposal=prior_draw, qmc=True)
    assert isinstance(smc.engine, FusedEngine) and smc.method == "proposal" and smc.engine.sqmc_moves


def _tie_move_to_ancestor(monkeypatch):
    """The bug: the next frame's move reads the set's coordinates from 0, not 1 -- the first move coordinate is
    the one that picked the ancestor."""
    original = qmc.shifted_points

    def broken(shift, num, start=0, stop=None):
        if start == 1:
            return original(shift, num, 0, shift.shape[0] - 1)
        return original(shift, num, start, stop)

    monkeypatch.setattr(qmc, "shifted_points", broken)


@pytest.mark.stat
def test_bootstrap_sqmc_agrees_with_the_exact_bank():
    """16 streams x 400 particles on the hybrid net; measured max |t| 1.2 over the cells, 1.4 in evidence."""
    net, obs, exact, log_evidence = hybrid_case()
    worst, evidence_t = replicate_errors(net, {"obs": obs}, exact, log_evidence, 400, **OPTIONS["bootstrap"])
    assert worst < T_BOUND and evidence_t < T_BOUND, (worst, evidence_t)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_rao_blackwellised_sqmc_agrees_with_the_enumerated_switching_filter():
    """16 streams x 300 particles: the Sticky goal is drawn by inverting its flat CDF at the points' uniforms;
    measured max |t| 1.2 over the cells, 1.2 in evidence."""
    net, z, exact, log_evidence = switching_case()
    worst, evidence_t = replicate_errors(net, {"z": z}, exact, log_evidence, 300, **OPTIONS["rao_blackwell"])
    assert worst < T_BOUND and evidence_t < T_BOUND, (worst, evidence_t)


@pytest.mark.stat
def test_rao_blackwellised_sqmc_with_a_covariance_per_particle_agrees_with_the_exact_switching_filter():
    """The manoeuvring model (a switching mode with mode-dependent dynamics: one Kalman covariance per particle,
    gathered with its ancestor) against ``linear_oracle.switching_posterior``, 16 streams x 300 particles; measured
    max |t| 1.4 over the cells, 0.9 in evidence (TV 0.007 against the i.i.d. filter's 0.019)."""
    try:
        from . import linear_oracle, test_slds
    except ImportError:   # tests/ is not a package
        import linear_oracle
        import test_slds
    from motorsim_ppl.models import manoeuvring

    y = test_slds.observations(8, seed=3)
    modes, Q, m0, P0, H, R = test_slds.numpy_model()
    marginal, log_evidence = linear_oracle.switching_posterior(y.numpy(), modes, Q, m0, P0, H, R, np.full(3, 1 / 3),
                                                               test_slds.sticky_transition())
    net = manoeuvring.build(stay=test_slds.STAY, **test_slds.PARAMS)
    assert msp.compile(net, particles=8, rao_blackwellize=True, qmc=True).engine.program.step.block.per_particle
    worst, evidence_t = replicate_errors(net, {"y": y}, {"m": marginal}, log_evidence, 300, **OPTIONS["rao_blackwell"])
    assert worst < T_BOUND and evidence_t < T_BOUND, (worst, evidence_t)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("method", ["bootstrap", "rao_blackwell"])
def test_the_exact_checks_catch_a_move_tied_to_the_ancestor(monkeypatch, method):
    """Power: measured max |t| 95 (bootstrap) and 13 (Rao-Blackwellised) over the cells, 106 and 26 in evidence."""
    _tie_move_to_ancestor(monkeypatch)
    if method == "bootstrap":
        net, obs, exact, log_evidence = hybrid_case()
        worst, evidence_t = replicate_errors(net, {"obs": obs}, exact, log_evidence, 400, **OPTIONS[method])
    else:
        net, z, exact, log_evidence = switching_case()
        worst, evidence_t = replicate_errors(net, {"z": z}, exact, log_evidence, 300, **OPTIONS[method])
    assert worst > T_BOUND or evidence_t > T_BOUND, (worst, evidence_t)


@pytest.mark.parametrize("method", ["bootstrap", "rao_blackwell"])
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_run_and_pickled_steps_agree_bit_for_bit(method):
    """The digital shift the move reads travels in ``FusedState.qmc_shift``: a run, and steps resumed from a pickle,
    give the same bits, missing frames included; another seed gives other bits."""
    net, z, _, _ = switching_case()
    batch = torch.stack([z, z.flip(-1)])
    smc = msp.compile(net, particles=128, seed=5, qmc=True, **OPTIONS[method])
    whole = smc.run({"z": batch})
    state = smc.init()
    for t in range(batch.shape[1]):
        state = smc.step(state, {"z": batch[:, t]})
        if t == 4:
            state = pickle.loads(pickle.dumps(state))
            assert state.qmc_shift.shape == (1 + smc.engine.take_buffers(2).move_dim(), 2, 1)
        assert torch.equal(state.marginal("i"), whole.marginal("i")[:, t])
    assert torch.equal(state.log_evidence, whole.log_evidence)
    other = msp.compile(net, particles=128, seed=6, qmc=True, **OPTIONS[method]).run({"z": batch})
    assert not torch.equal(other.marginal("i"), whole.marginal("i"))


@pytest.mark.parametrize("method", ["bootstrap", "rao_blackwell"])
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_sqmc_with_a_novelty_detector_runs_planned_and_resumes_bit_for_bit(method):
    """Injections between the frame's resampling points (the detector draws from the filter's generator)."""
    from motorsim_ppl.inference import novelty

    targets = demonstrators.layout(3)
    z = torch.stack([demonstrators.human_reach(targets, k, switch_to=(k + 2) % 3, frames=24, seed=k).z
                     for k in range(2)])
    detector = novelty.KLNovelty(threshold=0.1, refractory=3)
    smc = msp.compile(reaching.build(targets), particles=100, seed=3, qmc=True, novelty=detector, **OPTIONS[method])
    assert isinstance(smc.engine, FusedEngine) and smc.engine.sqmc_moves
    whole = smc.run({"z": z})
    assert len(whole.injections) >= 2
    state = smc.init()
    for t in range(z.shape[1]):
        state = smc.step(state, {"z": z[:, t]})
        if t == 11:
            state = pickle.loads(pickle.dumps(state))
        assert torch.equal(state.marginal("i"), whole.marginal("i")[:, t])
    assert torch.equal(state.log_evidence, whole.log_evidence)


def _slope(net, observed, exact: torch.Tensor, particles, seeds, **options) -> tuple[float, list]:
    """Slope of log(mean TV of ``marginal("i")``) against log(P), and the TVs."""
    errors = []
    for num in particles:
        tv = [float((0.5 * (msp.compile(net, particles=num, seed=seed, **options).run(observed).marginal("i").double()
                            - exact).abs().sum(-1)).mean()) for seed in range(seeds)]
        errors.append(float(np.mean(tv)))
    return float(np.polyfit(np.log(particles), np.log(errors), 1)[0]), errors


@pytest.mark.slow
@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_rao_blackwellised_sqmc_converges_faster_than_iid():
    """8 switching feints, P = 100, 400, 1600, 4 seeds: SQMC's slope measured -0.83 against i.i.d.'s -0.45."""
    targets = demonstrators.layout(2)
    clips = [demonstrators.human_reach(targets, k % 2, frames=12, seed=k, switch_to=(k + 1) % 2, switch_at=0.3,
                                       duration=0.5) for k in range(8)]
    exact = torch.tensor(np.stack([enumerated_switching_filter(c.z.double().numpy(), targets, 0.9)[0] for c in clips]))
    observed = {"z": torch.stack([c.z for c in clips])}
    net = reaching.build(targets, stay=0.9)
    particles = [100, 400, 1600]
    sqmc, sqmc_tv = _slope(net, observed, exact, particles, 4, rao_blackwellize=True, qmc=True)
    iid, iid_tv = _slope(net, observed, exact, particles, 4, rao_blackwellize=True)
    assert sqmc < iid - 0.2 and sqmc_tv[-1] < iid_tv[-1] / 2, (sqmc, iid, sqmc_tv, iid_tv)


@pytest.mark.slow
@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_bootstrap_sqmc_converges_faster_than_iid():
    """10 five-target reaches, P = 100, 400, 1600, 3 seeds: SQMC's slope measured -0.72 against i.i.d.'s -0.60."""
    targets = demonstrators.layout(5)
    rng = np.random.default_rng(1005)
    goals = rng.integers(5, size=10)
    observed = {"z": torch.stack([demonstrators.human_reach(targets, int(g), seed=rng).z for g in goals])}
    net = reaching.build(targets)
    exact = msp.exact(net).run(observed).marginal("i").double()
    particles = [100, 400, 1600]
    sqmc, sqmc_tv = _slope(net, observed, exact, particles, 3, proposal="bootstrap", qmc=True)
    iid, iid_tv = _slope(net, observed, exact, particles, 3, proposal="bootstrap")
    assert sqmc < iid - 0.05 and sqmc_tv[-1] < iid_tv[-1], (sqmc, iid, sqmc_tv, iid_tv)
