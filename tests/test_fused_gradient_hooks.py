"""Parameters that require gradients with a detector that runs its own code, bootstrap, on the planned kernels.

A detector overriding ``apply()`` / ``belief()``, one whose observation of the state has no planned form (here: it
reads the goal too), or a ``novelty=`` that is not a ``NoveltyDetector`` runs its own ``apply`` every frame on the
buffers viewed as ``Particles`` (``fused_hooks.hooked_step``); the per-node engine differentiates that code with
autograd. The differentiated run records the generator's state before each call and what the hook left in the
buffers; the replay (``inference/fused_hooks_replay.py``) calls ``apply`` again on the replayed, attached particles
with a generator so set, checks that it gives the run's particles and weights again, and takes them: the gradient
is what the per-node engine's autograd sees through the hook.

Rao-Blackwellised, the hooks read and return each particle's Gaussian (the blocks carried per particle); the replay
hands them the replayed means and covariances and takes what they return. With the optimal proposal they read the
posterior means and each configuration's ``P'``; a particle whose covariance they change is drawn at once, and the
replay writes that draw again pathwise.

Checked, float64, 64 particles: the replay is the run (1e-9) for every kind of detector, bootstrap and a user
proposal; Rao-Blackwellised, the planned run is the per-node engine's filter at the same seed, and the gradient its
gradient (1e-9); under a forced schedule (and a detector whose own rule ignores the parameters) the replayed
gradient is the central finite difference of the run itself at the same seed, bootstrap and optimal (SQMC, i.i.d.);
it agrees in law with the per-node engine's (two-sample |t| < K_SIGMA over 64 streams, independent seeds); a
detector drawing from a generator it was not handed is a ``ModelError`` naming it and the frame.
"""
from __future__ import annotations

import pytest
import torch
from test_fused_gradient import (
    assert_same_law,
    attached,
    flat_per_stream_gradients,
    gradients_on_both_engines,
    switching,
)
from test_fused_gradient_novelty import FORCED, feint
from test_fused_gradient_proposal import control_proposal
from test_fused_novelty import Counted, Wary
from test_novelty_not_a_detector import Delegating, Tempering
from test_novelty_unplanned import TABLE

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.learning import Objective, demonstrations

# Central differences of the run: its round-off (1e-14 nats) over the step, 1e-7, below the test's 1e-6. (At 1e-6 one
# stream's systematic ancestor moves between theta + h and theta - h under ``Tempering``: a jump, 67 off the replay
# at 1e-6 and 174 at 1e-5, 1.9e-7 at 1e-7, the other streams within 2e-8 at every step.)
STEP = 1e-7
STREAMS = 64

DETECTORS = {"apply-forced": lambda: Counted(**FORCED), "apply": lambda: Counted(threshold=0.5),
             "belief": lambda: Wary(threshold=0.5), "not-a-detector": lambda: Delegating(**FORCED),
             "not-a-detector-tempering": Tempering}
PROPOSALS = {"bootstrap": "bootstrap", "user": control_proposal}


def unplanned(**values):
    """``tests/test_novelty_unplanned.toy("other")`` with its two noise scales fitted: the goal ``g`` (``Sticky``),
    1-D ``pos`` drifting to the goal's side, observed as ``obs`` reading ``pos`` and ``g`` (a bias per goal), which
    ``KLNovelty``'s planned observation model cannot write (``z = H x + b``, ``b`` one vector)."""
    net = msp.DBN("toy-unplanned-fitted")
    net.node("ctx", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("g", msp.Discrete(3), init=cpd.Table(TABLE, given=["ctx"]), cpd=cpd.Sticky(0.93))
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.1),
             cpd=cpd.LinearGaussian([0.9], bias=[[-0.2], [0.0], [0.2]],
                                    scale=msp.Param(values.get("drift", 0.05), positive=True),
                                    given=["pos[t-1]", "g"]))
    net.node("obs", msp.Real(1), observed=True,
             cpd=cpd.LinearGaussian([1.0], bias=[[0.0], [0.1], [-0.1]],
                                    scale=msp.Param(values.get("noise", 0.15), positive=True), given=["pos", "g"]))
    return net


def attached_to(net, clip: dict):
    """``test_fused_gradient.attached`` for any observed nodes: ``(network at theta, theta leaves)``."""
    objective = Objective(net, demonstrations(net, clip), "smc")
    theta = {n: t.clone().requires_grad_() for n, t in objective.initial().items()}
    return objective.network(theta), list(theta.values())


def unplanned_detector(**options):
    return novelty.KLNovelty(actions="g", states="pos", **options)


def unplanned_clip() -> torch.Tensor:
    return msp.simulate(unplanned(), 30, streams=1, seed=5)["obs"][0].double()


def assert_hooks_planned(smc) -> None:
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
    assert smc.engine.novelty_plan.hooks and smc.engine.program.gradient


def replayed_and_detached(detector: str, **options) -> tuple:
    """``(result, detached, leaves)``: 8 streams of the feint, 64 particles, float64, seed 0, run with the Params
    attached (the hooks planned) and without; the replay's increments are the run's to 1e-9 and the injections
    as many."""
    z = feint()
    observations = {"z": z.expand(8, *z.shape)}
    net, leaves = attached(switching(), z.unsqueeze(0))
    options = dict(particles=64, seed=0, dtype=torch.float64, **options)
    smc = msp.compile(net, novelty=DETECTORS[detector](), **options)
    assert_hooks_planned(smc)
    result = smc.run(observations)
    detached = msp.compile(switching(), novelty=DETECTORS[detector](), **options).run(observations)
    torch.testing.assert_close(result.log_evidence_increments.detach(), detached.log_evidence_increments, rtol=0,
                               atol=1e-9)
    assert len(result.injections) == len(detached.injections)
    return result, detached, leaves


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("proposal", PROPOSALS)
@pytest.mark.parametrize("detector", DETECTORS)
def test_the_replay_calls_the_hooks_again_and_is_the_run(detector, proposal):
    result, _, leaves = replayed_and_detached(detector, proposal=PROPOSALS[proposal])
    if detector != "not-a-detector-tempering":
        assert len(result.injections) >= 8
    gradients = flat_per_stream_gradients(result.log_evidence, leaves)
    assert bool(torch.isfinite(gradients).all() and (gradients.abs() > 0).all())


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_an_unplanned_observation_model_is_replayed_as_the_run():
    z = unplanned_clip()
    observations = {"obs": z.expand(8, *z.shape)}
    net, leaves = attached_to(unplanned(), {"obs": z.unsqueeze(0)})
    for options in (FORCED, dict(threshold=0.44)):
        smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal="bootstrap",
                          novelty=unplanned_detector(**options))
        assert_hooks_planned(smc)
        result = smc.run(observations)
        detached = msp.compile(unplanned(), particles=64, seed=0, dtype=torch.float64, proposal="bootstrap",
                               novelty=unplanned_detector(**options)).run(observations)
        torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
        assert len(result.injections) == len(detached.injections) >= 8, options
        assert bool(torch.isfinite(flat_per_stream_gradients(result.log_evidence, leaves)).all())


COLLAPSE_METHODS = {"bootstrap": {"proposal": "bootstrap"}, "optimal": {"proposal": "optimal"},
                    "rao_blackwell": {"rao_blackwellize": True}}


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("method", sorted(COLLAPSE_METHODS))
@pytest.mark.parametrize("detector", ["apply-forced", "belief", "not-a-detector-tempering"])
def test_a_collapsed_stream_is_replayed_as_the_run(detector, method):
    """``on_collapse="continue"``: stream 0's frame 10 (1e200) is explained by no particle; the hook is handed it as
    missing (``frame_of``'s ``missing``), as in the run. The replay is the run (its -inf, with a zero gradient), with
    the bootstrap, the optimal proposal and Rao-Blackwellisation."""
    z = feint()
    data = z.expand(4, *z.shape).clone()
    data[0, 10] = 1e200
    net, leaves = attached(switching(), z.unsqueeze(0))
    options = dict(particles=64, seed=0, dtype=torch.float64, on_collapse="continue", **COLLAPSE_METHODS[method])
    smc = msp.compile(net, novelty=DETECTORS[detector](), **options)
    assert_hooks_planned(smc)
    result = smc.run({"z": data})
    detached = msp.compile(switching(), novelty=DETECTORS[detector](), **options).run({"z": data})
    assert torch.equal(torch.isinf(result.log_evidence.detach()), torch.tensor([True, False, False, False]))
    torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
    gradients = flat_per_stream_gradients(result.log_evidence, leaves)
    assert bool((gradients[0] == 0).all() and torch.isfinite(gradients).all() and (gradients[1:] != 0).all())


def run_gradient_and_finite_difference(build, make, observations: dict, **options) -> tuple:
    """``(replayed, finite difference)`` ``(B, parameters)``: the replay's per-stream gradient at the initial values and
    the central difference of the run itself at the same seed (``STEP`` in each unconstrained parameter)."""
    clip = {name: value[:1] for name, value in observations.items()}
    net, leaves = attached_to(build(), clip)
    result = msp.compile(net, novelty=make(), **options).run(observations)
    replayed = flat_per_stream_gradients(result.log_evidence, leaves)
    objective = Objective(build(), demonstrations(build(), clip), "smc")
    theta = objective.initial()
    columns = []
    for name in theta:
        ends = [msp.compile(objective.network({**theta, name: theta[name] + h}), novelty=make(),
                            **options).run(observations).log_evidence for h in (STEP, -STEP)]
        columns.append((ends[0] - ends[1]) / (2 * STEP))
    return replayed, torch.stack(columns, 1)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("detector", ["apply-forced", "not-a-detector", "not-a-detector-tempering"])
def test_under_a_forced_schedule_the_gradient_is_the_finite_difference_of_the_run(detector):
    """The same seed at theta +- h draws the same numbers (the kernels', and the hook's from the generator it is
    handed) and, with a rule that ignores the score (forced; ``Tempering``'s every third frame), changes the same
    frames: the run's log-evidence is smooth in theta where no resampling index moves, its central difference the
    replay's gradient."""
    z = feint()
    replayed, finite = run_gradient_and_finite_difference(
        switching, DETECTORS[detector], {"z": z.expand(8, *z.shape)}, particles=64, seed=0, dtype=torch.float64,
        proposal="bootstrap")
    torch.testing.assert_close(replayed, finite, rtol=0, atol=1e-6)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_an_unplanned_observation_models_gradient_is_the_finite_difference_of_the_run():
    """Its belief reads the fitted observation noise (the per-node program's CPD, attached): under the forced
    schedule that enters no decision, and the run's central difference is the replay's gradient."""
    z = unplanned_clip()
    replayed, finite = run_gradient_and_finite_difference(
        unplanned, lambda: unplanned_detector(**FORCED), {"obs": z.expand(8, *z.shape)}, particles=64, seed=0,
        dtype=torch.float64, proposal="bootstrap")
    torch.testing.assert_close(replayed, finite, rtol=0, atol=1e-6)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("proposal", PROPOSALS)
@pytest.mark.parametrize("detector", ["apply-forced", "not-a-detector-tempering"])
def test_gradients_agree_in_law_with_the_per_node_engine(detector, proposal):
    z = feint()
    planned, reference = gradients_on_both_engines(lambda: attached(switching(), z.unsqueeze(0)),
                                                   {"z": z.expand(STREAMS, *z.shape)}, proposal=PROPOSALS[proposal],
                                                   novelty=DETECTORS[detector]())
    assert_same_law(planned, reference)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_an_unplanned_observation_models_gradient_agrees_in_law_with_the_per_node_engine():
    z = unplanned_clip()
    planned, reference = gradients_on_both_engines(lambda: attached_to(unplanned(), {"obs": z.unsqueeze(0)}),
                                                   {"obs": z.expand(STREAMS, *z.shape)}, proposal="bootstrap",
                                                   novelty=unplanned_detector(**FORCED))
    assert_same_law(planned, reference)


class Unhanded(novelty.KLNovelty):
    """Overrides ``apply()``: jitters the weights with numbers from torch's global generator, not the one handed."""

    def apply(self, program, particles, log_weights, frame, generator, state, log_increment=None):
        jitter = 1e-3 * torch.rand(log_weights.shape, dtype=torch.float64)
        return super().apply(program, particles, torch.log_softmax(log_weights + jitter, -1), frame, generator, state,
                             log_increment)


def test_a_hook_drawing_from_another_generator_is_an_error_naming_it_and_the_frame():
    z = feint()
    net, _ = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=16, seed=0, dtype=torch.float64, proposal="bootstrap",
                      novelty=Unhanded(**FORCED))
    assert_hooks_planned(smc)
    with pytest.raises(msp.ModelError,
                       match=r"novelty=Unhanded at frame 1: .*node 'x' .*off the run's values.*compile_reference"):
        smc.run({"z": z.expand(2, *z.shape)})


RAO_BLACKWELLISED = {"apply-forced": DETECTORS["apply-forced"], "apply": lambda: Counted(threshold=0.1),
                     "belief": lambda: Wary(threshold=0.1), "not-a-detector": DETECTORS["not-a-detector"],
                     "not-a-detector-tempering": Tempering}


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("detector", RAO_BLACKWELLISED)
def test_rao_blackwellised_the_gradient_is_the_per_node_engines_at_the_same_seed(detector):
    """The hooks read and return a Gaussian per particle; the blocks carried per particle, the planned run is the
    per-node engine's filter at the same seed (``tests/test_novelty_hooks_planned.py``), and the replay hands the
    hook the replayed means and covariances (``HookRecord.replay_gaussians``): the per-node engine's gradient.
    Measured: evidence 1.4e-14 to 2.8e-14, gradients 5.1e-15 to 1.1e-14 apart (up to 3.4)."""
    z = feint()
    found = {}
    for build in (msp.compile, msp.compile_reference):
        net, leaves = attached(switching(), z.unsqueeze(0))
        smc = build(net, particles=64, seed=0, dtype=torch.float64, rao_blackwellize=True,
                    novelty=RAO_BLACKWELLISED[detector]())
        if build is msp.compile:
            assert_hooks_planned(smc)
            assert smc.engine.novelty_plan.per_particle
        result = smc.run({"z": z.expand(8, *z.shape)})
        found[build] = result, flat_per_stream_gradients(result.log_evidence, leaves)
    assert isinstance(smc.engine, SMCEngine)
    (planned, planned_gradients), (reference, reference_gradients) = found.values()
    assert len(planned.injections) == len(reference.injections)
    if detector != "not-a-detector-tempering":
        assert len(planned.injections) >= 8
    torch.testing.assert_close(planned.log_evidence.detach(), reference.log_evidence.detach(), rtol=0, atol=1e-9)
    torch.testing.assert_close(planned_gradients, reference_gradients, rtol=0, atol=1e-9)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_rao_blackwellised_an_unplanned_observation_models_gradient_is_the_per_node_engines():
    z = unplanned_clip()
    found = []
    for build in (msp.compile, msp.compile_reference):
        net, leaves = attached_to(unplanned(), {"obs": z.unsqueeze(0)})
        smc = build(net, particles=64, seed=0, dtype=torch.float64, rao_blackwellize=True,
                    novelty=unplanned_detector(**FORCED))
        result = smc.run({"obs": z.expand(8, *z.shape)})
        found.append((result.log_evidence.detach(), flat_per_stream_gradients(result.log_evidence, leaves)))
    assert isinstance(smc.engine, SMCEngine)
    torch.testing.assert_close(found[0][0], found[1][0], rtol=0, atol=1e-9)
    torch.testing.assert_close(found[0][1], found[1][1], rtol=0, atol=1e-9)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("qmc", [True, False], ids=["sqmc", "iid"])
@pytest.mark.parametrize("detector", ["apply-forced", "belief", "not-a-detector-tempering"])
def test_optimal_the_replay_is_the_run(detector, qmc):
    result, _, leaves = replayed_and_detached(detector, proposal="optimal", qmc=qmc)
    assert bool(torch.isfinite(flat_per_stream_gradients(result.log_evidence, leaves)).all())


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("qmc", [True, False], ids=["sqmc", "iid"])
def test_optimal_under_a_forced_schedule_the_gradient_is_the_finite_difference_of_the_run(qmc):
    """The hooks see the posterior means and each configuration's ``P'``; an injected particle (its covariance
    ``N_x``) is drawn by ``write_back_optimal`` at once, into a zero configuration, and the replay writes that draw
    again pathwise (``HookRecord.drawn_at_once``; 608 such particles over 8 streams). Measured: 2.8e-7 (SQMC), 3.0e-7
    (i.i.d.) of gradients up to 3.6; that draw detached, 1.3 and 1.4 off."""
    z = feint()
    replayed, finite = run_gradient_and_finite_difference(
        switching, DETECTORS["apply-forced"], {"z": z.expand(8, *z.shape)}, particles=64, seed=0, dtype=torch.float64,
        proposal="optimal", qmc=qmc)
    torch.testing.assert_close(replayed, finite, rtol=0, atol=1e-6)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("qmc", [True, False], ids=["sqmc", "iid"])
def test_optimal_gradients_agree_in_law_with_the_per_node_engine(qmc):
    """The per-node engine sets an injected particle's Gaussian to ``N_x`` and draws it after resampling; the planned
    run draws it at once: the same law. Measured |t| 0.17 / 0.82 (SQMC), 0.43 / 0.82 (i.i.d.); the draw at once
    detached, 6.5 / 18.5 and 3.3 / 8.2."""
    z = feint()
    planned, reference = gradients_on_both_engines(lambda: attached(switching(), z.unsqueeze(0)),
                                                   {"z": z.expand(STREAMS, *z.shape)}, proposal="optimal", qmc=qmc,
                                                   novelty=DETECTORS["apply-forced"]())
    assert_same_law(planned, reference)


@pytest.mark.stat
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("detector", ["apply-forced", "apply"])
def test_a_float32_run_replays_its_evidence_and_differentiates_the_same_estimator(detector):
    """The default dtype: the replayed particles are the run's to float32's round-off, not bit for bit, so the hook
    is handed the run's values with the replay's gradient (``HookRecord.snapped``): the hosts its thinning picks from
    the weights are the run's (handed the replay's own values, one stream's host moved at frame 16 and left ``u``
    0.59 off the run's). The value is the detached run's to float32's relative round-off; the gradients agree in law
    with the per-node engine's float64 ones."""
    z = feint().float()
    data = {"z": z.expand(STREAMS, *z.shape)}
    net, leaves = attached(switching(), z.unsqueeze(0))
    smc = msp.compile(net, particles=64, seed=0, proposal="bootstrap", novelty=DETECTORS[detector]())
    assert_hooks_planned(smc)
    assert smc.engine.program.dtype == torch.float32
    result = smc.run(data)
    detached = msp.compile(switching(), particles=64, seed=0, proposal="bootstrap",
                           novelty=DETECTORS[detector]()).run(data)
    torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=1e-6, atol=0)
    assert len(result.injections) == len(detached.injections) >= STREAMS
    planned = flat_per_stream_gradients(result.log_evidence, leaves)
    net, leaves = attached(switching(), z.unsqueeze(0).double())
    reference = msp.compile_reference(net, particles=64, seed=1, dtype=torch.float64, proposal="bootstrap",
                                      novelty=DETECTORS[detector]()).run({"z": data["z"].double()})
    assert_same_law(planned, flat_per_stream_gradients(reference.log_evidence, leaves))
