"""Parameters that require gradients with the planned detector, the optimal proposal or Rao-Blackwellisation.

Where ``KLNovelty`` (or a detector with its own ``score``) fires on a Gaussian block, ``fused_novelty.inject`` gives
every particle a host, redraws the injected ones' actions and places their states at ``N_x``, the weighted Gaussian
of the states before the injection. The differentiated run records what the detector did and the replay
(``fused_gradient.replay_injected``) writes it again on the replayed block:

- Rao-Blackwellised, the blocks are carried per particle (``novelty_plan.differentiated``) and an injected
  particle's Gaussian becomes ``N_x`` itself (``fused_novelty_replay.replay_gaussians``): the per-node engine's
  estimator, so its replayed gradient is the per-node engine's autograd at the same seed (float64 round-off);
- with the optimal proposal (SQMC or i.i.d.), the injected posterior means are drawn from ``N_x``'s between-particle
  part before the block's draw after resampling adds ``P'``, and the replay writes that draw again as
  ``mu + chol(S) eps`` with ``eps`` recovered from the run (``fused_novelty_replay.replay_block``); the per-node
  engine injects otherwise (``N_x`` whole), so the two agree in law (two-sample t over streams).

Checked on the switching reaching model (gain and control noise fitted): the replay is the run (1e-9) with a
threshold that fires and with a forced schedule; under the forced schedule (the same frames fire whatever the
parameters) the gradient is the central finite difference of the run at the same seed; Rao-Blackwellised without a
discrete latent every particle is the Kalman filter and so is ``N_x``: the evidence and gradient are ``msp.exact``'s.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_fused_gradient import (
    STREAMS,
    assert_same_law,
    attached,
    flat_per_stream_gradients,
    gradients_on_both_engines,
    switching,
)
from test_fused_gradient_novelty import FORCED, STEP, feint

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.fused_gradient import Recorder, run_with_gradient
from motorsim_ppl.inference.fused_hooks_replay import hook_record
from motorsim_ppl.learning import Objective, demonstrations
from motorsim_ppl.models import demonstrators, reaching

METHODS = {"optimal-sqmc": dict(proposal="optimal"), "optimal-iid": dict(proposal="optimal", qmc=False),
           "rao_blackwell": dict(rao_blackwellize=True)}
FIRING = dict(threshold=0.2)   # the switching model's scores reach 0.3 on the feint: it fires on its own


def the_run(smc, observations: dict, recorded: bool = False):
    """The planned engine's run itself, as ``fused_gradient.run_with_gradient`` makes it (under ``no_grad``,
    recording, the hook's calls too where the detector runs its own code), without the replay: its log-evidence
    increments ``(B, T)`` (``recorded``: and its ``Recorder``)."""
    engine = smc.engine
    engine.recorder = Recorder(preserve=engine.preserve, hooks=hook_record(engine))
    try:
        with torch.no_grad():
            increments = engine.run(observations).log_evidence_increments
        return (increments, engine.recorder) if recorded else increments
    finally:
        engine.recorder = None


def lineage(recorder: Recorder) -> torch.Tensor:
    """``(B, frames * P)``: every frame's resampling ancestors and injection hosts, stream by stream (the run's
    discrete decisions: where they match at theta +- h the log-evidence is smooth between them)."""
    parts = []
    for t, ancestors in enumerate(recorder.ancestors):
        if ancestors is not None:
            parts.append(ancestors)
        if t in recorder.injected:
            parts.append(recorder.injected[t].hosts)
    return torch.cat(parts, 1)


def run_and_replay(smc, observations: dict) -> tuple:
    """``(the run's log-evidence increments (B, T), the differentiated result)``: the same seed, so the same run,
    then ``run_with_gradient`` (that run again, and its replay)."""
    return the_run(smc, observations), run_with_gradient(smc.engine, observations)


@pytest.mark.parametrize("method", METHODS)
def test_the_planned_detector_with_fitted_params_runs_planned_and_the_replay_is_the_run(method):
    z = feint()
    for options in (FIRING, FORCED):
        net, leaves = attached(switching(), z.unsqueeze(0))
        smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, novelty=novelty.KLNovelty(**options),
                          **METHODS[method])
        assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), options
        run, result = run_and_replay(smc, {"z": z.expand(8, *z.shape)})
        assert len(result.injections) >= 8, options
        torch.testing.assert_close(result.log_evidence_increments.detach(), run, rtol=0, atol=1e-9)
        gradients = flat_per_stream_gradients(result.log_evidence, leaves)
        assert bool(torch.isfinite(gradients).all() and (gradients.abs() > 0).all())
        with pytest.raises(msp.ModelError, match="differentiate whole runs"):
            smc.step(smc.init(), {"z": z[0]})


def test_rao_blackwellised_the_gradient_is_the_per_node_engines_at_the_same_seed():
    """The blocks carried per particle, an injected particle's Gaussian ``N_x``: the planned run is the per-node
    engine's filter (the same numbers drawn in the same order), and the replay is its autograd graph."""
    z = feint()
    found = {}
    for build in (msp.compile, msp.compile_reference):
        net, leaves = attached(switching(), z.unsqueeze(0))
        smc = build(net, particles=64, seed=0, dtype=torch.float64, rao_blackwellize=True,
                    novelty=novelty.KLNovelty(**FIRING))
        result = smc.run({"z": z.expand(8, *z.shape)})
        found[build] = result.log_evidence.detach(), flat_per_stream_gradients(result.log_evidence, leaves)
    assert isinstance(smc.engine, msp.inference.smc.SMCEngine)
    (planned, planned_gradients), (reference, reference_gradients) = found.values()
    torch.testing.assert_close(planned, reference, rtol=0, atol=1e-9)
    torch.testing.assert_close(planned_gradients, reference_gradients, rtol=0, atol=1e-9)


@pytest.mark.parametrize("method", ["optimal-sqmc", "optimal-iid"])
def test_optimal_gradients_with_injections_agree_in_law_with_the_per_node_engine(method):
    z = feint()
    planned, reference = gradients_on_both_engines(
        lambda: attached(switching(), z.unsqueeze(0)), {"z": z.expand(STREAMS, *z.shape)},
        novelty=novelty.KLNovelty(**FORCED), **METHODS[method])
    assert_same_law(planned, reference)


@pytest.mark.parametrize("method", METHODS)
def test_under_a_forced_schedule_the_gradient_is_the_finite_difference_of_the_run(method):
    """The same seed at theta +- h draws the same numbers and, with a schedule that ignores the score, fires at the
    same frames: the run's log-evidence is smooth in theta where no resampling index moves, and its central
    difference is the replay's gradient. The ends are compiled with Params that require gradients too, so that
    they are the run being differentiated (Rao-Blackwellised, its blocks carried per particle), and read off the
    run itself (``the_run``), not its replay."""
    z = feint()
    observations = {"z": z.expand(8, *z.shape)}
    options = dict(particles=64, seed=0, dtype=torch.float64, **METHODS[method])
    net, leaves = attached(switching(), z.unsqueeze(0))
    result = msp.compile(net, novelty=novelty.KLNovelty(**FORCED), **options).run(observations)
    gradients = flat_per_stream_gradients(result.log_evidence, leaves)
    objective = Objective(switching(), demonstrations(switching(), {"z": z.unsqueeze(0)}), "smc")
    theta = objective.initial()
    columns = []
    for name in theta:
        ends = []
        for h in (STEP, -STEP):
            moved = {n: (t + h if n == name else t).clone().requires_grad_() for n, t in theta.items()}
            smc = msp.compile(objective.network(moved), novelty=novelty.KLNovelty(**FORCED), **options)
            ends.append(the_run(smc, observations).sum(1))
        columns.append((ends[0] - ends[1]) / (2 * STEP))
    torch.testing.assert_close(gradients, torch.stack(columns, 1), rtol=0, atol=1e-6)


def per_goal() -> tuple:
    """``(network, feint (T, 2))``: the reaching model with a gain and a noise scale per goal (a block varying across
    the configurations), both fitted."""
    targets, clips = demonstrators.clip_set(3, 1, True, seed=31, frames=20)
    net = reaching.build(targets, gain=msp.Param(np.array([0.8, 1.0, 1.4])),
                         sigma_i=msp.Param(np.array([0.2, 0.3, 0.45]), positive=True))
    return net, clips[0].z.double()


def attached_per_goal():
    net, z = per_goal()
    return attached(net, z.unsqueeze(0))


@pytest.mark.parametrize("qmc", [None, False])
def test_optimal_with_a_varying_block_runs_planned_and_the_replay_is_the_run(qmc):
    """``fused_novelty.draw_injected``: an injected particle drawn at once from its Gaussian into a zero-covariance
    configuration (``fused_novelty_replay.replay_configurations``)."""
    _, z = per_goal()
    for options in (FIRING, FORCED):
        net, leaves = attached_per_goal()
        smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal="optimal", qmc=qmc,
                          novelty=novelty.KLNovelty(**options))
        assert isinstance(smc.engine, FusedEngine) and smc.engine.novelty_plan.blocks is not None, options
        run, result = run_and_replay(smc, {"z": z.expand(8, *z.shape)})
        assert len(result.injections) >= 8, options
        torch.testing.assert_close(result.log_evidence_increments.detach(), run, rtol=0, atol=1e-9)
        gradients = flat_per_stream_gradients(result.log_evidence, leaves)
        assert bool(torch.isfinite(gradients).all() and (gradients.abs() > 0).all())


@pytest.mark.parametrize("qmc", [None, False])
def test_optimal_with_a_varying_block_the_gradient_is_the_finite_difference_of_the_run(qmc):
    """As above, every entry of the per-goal gain and noise scale: the injected particles' covariance (host's
    posterior, ``N_x`` over the states) and the kept ones' host's configuration reach the noise scales."""
    _, z = per_goal()
    observations = {"z": z.expand(8, *z.shape)}
    options = dict(particles=64, seed=0, dtype=torch.float64, proposal="optimal", qmc=qmc)
    net, leaves = attached_per_goal()
    smc = msp.compile(net, novelty=novelty.KLNovelty(**FORCED), **options)
    decisions = lineage(the_run(smc, observations, recorded=True)[1])
    gradients = flat_per_stream_gradients(smc.run(observations).log_evidence, leaves)
    objective = Objective(per_goal()[0], demonstrations(per_goal()[0], {"z": z.unsqueeze(0)}), "smc")
    theta = objective.initial()
    columns, smooth = [], torch.ones(len(decisions), dtype=torch.bool)
    for name in theta:
        for index in range(theta[name].numel()):
            ends = []
            for h in (STEP, -STEP):
                moved = {n: t.clone() for n, t in theta.items()}
                moved[name].view(-1)[index] += h
                moved = {n: t.requires_grad_() for n, t in moved.items()}
                smc = msp.compile(objective.network(moved), novelty=novelty.KLNovelty(**FORCED), **options)
                increments, recorder = the_run(smc, observations, recorded=True)
                smooth &= (lineage(recorder) == decisions).all(1)
                ends.append(increments.sum(1))
            columns.append((ends[0] - ends[1]) / (2 * STEP))
    # A stream whose ancestors or hosts moved within the step (SQMC's Hilbert order of near-tied particles) has no
    # derivative there: the others are held to it.
    assert int(smooth.sum()) >= 6, smooth
    torch.testing.assert_close(gradients[smooth], torch.stack(columns, 1)[smooth], rtol=0, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("qmc", [None, False])
def test_optimal_with_a_varying_block_agrees_in_law_with_the_per_node_engine(qmc):
    _, z = per_goal()
    planned, reference = gradients_on_both_engines(attached_per_goal, {"z": z.expand(STREAMS, *z.shape)},
                                                   novelty=novelty.KLNovelty(**FORCED), proposal="optimal", qmc=qmc)
    assert_same_law(planned, reference)


def walk(**values) -> msp.DBN:
    """A random walk seen in noise, ``pos_t = a pos_{t-1} + 0.1 + N(0, s^2)``, ``obs = pos + N(0, 0.2^2)``; ``a``
    and ``s`` fitted: no discrete latent, so every Rao-Blackwellised particle is the Kalman filter."""
    net = msp.DBN("walk")
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.3),
             cpd=cpd.LinearGaussian([msp.Param(values.get("a", 0.9))], bias=[0.1],
                                    scale=msp.Param(values.get("s", 0.1), positive=True), given=["pos[t-1]"]))
    net.node("obs", msp.Real(1), cpd=cpd.Gaussian(0.2, given=["pos"]), observed=True)
    return net


def test_rao_blackwellised_without_a_discrete_latent_the_injections_keep_the_exact_evidence_and_gradient():
    """Every particle holds the Kalman filter's Gaussian, so ``N_x`` is that Gaussian too (no spread between the
    particles): under forced injections the evidence and its gradient stay ``msp.exact``'s."""
    observations = {"obs": msp.simulate(walk(), 30, seed=3, dtype=torch.float64)["obs"].clone()}
    observations["obs"][7] = math.nan

    def fitted():
        objective = Objective(walk(), demonstrations(walk(), observations), "smc")
        theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
        return objective.network(theta), list(theta.values())

    net, leaves = fitted()
    detector = novelty.KLNovelty(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.3, actions=(),
                                 states="pos")
    smc = msp.compile(net, particles=16, seed=0, dtype=torch.float64, rao_blackwellize=True, novelty=detector)
    assert isinstance(smc.engine, FusedEngine) and smc.engine.novelty_plan.per_particle
    result = smc.run(observations)
    assert len(result.injections) >= 5
    exact_net, exact_leaves = fitted()
    exact = msp.exact(exact_net).run(observations)
    torch.testing.assert_close(result.log_evidence.detach(), exact.log_evidence.detach(), rtol=0, atol=1e-9)
    gradient = flat_per_stream_gradients(result.log_evidence.reshape(1), leaves)
    expected = flat_per_stream_gradients(exact.log_evidence.reshape(1), exact_leaves)
    assert float(expected.abs().min()) > 1e-3
    torch.testing.assert_close(gradient, expected, rtol=1e-7, atol=1e-9)
