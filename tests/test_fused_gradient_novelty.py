"""Parameters that require gradients with the bootstrap filter's novelty detector, on the planned kernels.

Where the detector fires, ``fused_novelty.inject`` replaces a share of the stream's particles: every particle takes a
host (thinning), the injected ones redraw their actions and draw their states from ``N_x``, the weighted Gaussian of
the states before the injection, and the weights become constants. The per-node engine differentiates that as it
differentiates resampling, with the states drawn pathwise through ``N_x``. The run records what the detector did
and the replay (``inference/fused_novelty_replay.py``) writes it again on the replayed particles. Checked on the
switching reaching model (gain and control noise fitted), ``KLNovelty``: the replay is the run (1e-9), with the
calibrated threshold and with a forced schedule (every 5th frame); under the forced schedule (the same frames fire
whatever the parameters) the replayed gradient is the central finite difference of the run itself at the same seed
(the same draws: 1.7e-8 of gradients up to 71), and it agrees in law with the per-node engine's (two-sample t,
independent seeds); so too with a user proposal (``test_fused_gradient_proposal.control_proposal``: replay = run
2.8e-14, law |t| = 0.75 / 0.49). A detector with its own hooks: tests/test_fused_gradient_hooks.py. A replay that skips
the injections is 49 nats (calibrated threshold) / 17 nats (forced) off the run; one that gives the injected states
the run's values without their graph (no path through ``N_x``) is 13.3 off the finite differences (the law test,
|t| = 0.95, cannot see that term next to the gradient's spread over streams).
"""
from __future__ import annotations

import math

import pytest
import torch
from test_fused_gradient import K_SIGMA, attached, per_stream_gradients, switching, two_sample_sigmas
from test_fused_gradient_proposal import control_proposal

import motorsim_ppl as msp
from motorsim_ppl.inference import novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine
from motorsim_ppl.learning import Objective, demonstrations
from motorsim_ppl.models import demonstrators

FORCED = dict(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.3)   # injects at frames 1, 6, 11, 16
STEP = 1e-6   # central differences of the run: its round-off (1e-14 nats) over the step, far below the test's 1e-6
STREAMS = 64


def feint() -> torch.Tensor:
    from test_learning import TARGETS

    return demonstrators.human_reach(TARGETS, 0, switch_to=1, seed=1, frames=20).z.double()


PROPOSALS = {"bootstrap": "bootstrap", "user": control_proposal}


@pytest.mark.parametrize("proposal", PROPOSALS)
def test_injections_replay_as_the_run_drew_them(proposal):
    z = feint()
    for options in ({"threshold": 0.5}, FORCED):
        net, leaves = attached(switching(), z.unsqueeze(0))
        smc = msp.compile(net, particles=64, seed=0, dtype=torch.float64, proposal=PROPOSALS[proposal],
                          novelty=novelty.KLNovelty(**options))
        assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), options
        result = smc.run({"z": z.expand(8, *z.shape)})
        detached = msp.compile(switching(), particles=64, seed=0, dtype=torch.float64, proposal=PROPOSALS[proposal],
                               novelty=novelty.KLNovelty(**options)).run({"z": z.expand(8, *z.shape)})
        assert len(detached.injections) >= 8 and len(result.injections) == len(detached.injections), options
        torch.testing.assert_close(result.log_evidence.detach(), detached.log_evidence, rtol=0, atol=1e-9)
        gradients = per_stream_gradients(result.log_evidence, leaves)
        assert bool(torch.isfinite(gradients).all() and (gradients.abs() > 0).all())


def test_a_detector_with_its_own_hooks_runs_its_gradients_planned():
    # (Was: on the per-node engine. Its replay calls the hooks again: tests/test_fused_gradient_hooks.py.)
    class Hooked(novelty.KLNovelty):
        def apply(self, program, particles, log_weights, frame, generator, state, log_increment=None):
            return super().apply(program, particles, log_weights, frame, generator, state, log_increment)

    net, _ = attached(switching(), feint().unsqueeze(0))
    smc = msp.compile(net, particles=16, dtype=torch.float64, proposal="bootstrap", novelty=Hooked())
    assert isinstance(smc.engine, FusedEngine) and smc.engine.novelty_plan.hooks


@pytest.mark.parametrize("proposal", PROPOSALS)
def test_gradients_with_injections_agree_in_law_with_the_per_node_engine(proposal):
    z = feint()
    gradients = {}
    for build, seed in ((msp.compile, 0), (msp.compile_reference, 1)):
        net, leaves = attached(switching(), z.unsqueeze(0))
        smc = build(net, particles=64, seed=seed, dtype=torch.float64, proposal=PROPOSALS[proposal],
                    novelty=novelty.KLNovelty(**FORCED))
        assert isinstance(smc.engine, SMCEngine if build is msp.compile_reference else FusedEngine)
        result = smc.run({"z": z.expand(STREAMS, *z.shape)})
        assert len(result.injections) == 4 * STREAMS
        gradients[build] = per_stream_gradients(result.log_evidence, leaves)
    sigmas = two_sample_sigmas(gradients[msp.compile], gradients[msp.compile_reference])
    assert bool((sigmas < K_SIGMA).all()), (sigmas, gradients[msp.compile].mean(0),
                                            gradients[msp.compile_reference].mean(0))


def test_under_a_forced_schedule_the_gradient_is_the_finite_difference_of_the_run():
    """The same seed at theta +- h draws the same numbers (the kernels' normals and uniforms, the thinning's
    offsets, the injected states' normals) and, with a schedule that ignores the score, fires at the same frames:
    the run's log-evidence is then smooth in theta where no resampling index moves, and its central difference is
    the replay's gradient."""
    z = feint()
    net, leaves = attached(switching(), z.unsqueeze(0))
    options = dict(particles=64, seed=0, dtype=torch.float64, proposal="bootstrap")
    result = msp.compile(net, novelty=novelty.KLNovelty(**FORCED), **options).run({"z": z.expand(8, *z.shape)})
    gradients = per_stream_gradients(result.log_evidence, leaves)
    objective = Objective(switching(), demonstrations(switching(), {"z": z.unsqueeze(0)}), "smc")
    theta = objective.initial()
    columns = []
    for name in theta:
        ends = [msp.compile(objective.network({**theta, name: theta[name] + h}), novelty=novelty.KLNovelty(**FORCED),
                            **options).run({"z": z.expand(8, *z.shape)}).log_evidence for h in (STEP, -STEP)]
        columns.append((ends[0] - ends[1]) / (2 * STEP))
    torch.testing.assert_close(gradients, torch.stack(columns, 1), rtol=0, atol=1e-6)
