"""Parameters that require gradients with ``novelty=``, Rao-Blackwellised, on a model with no real node to integrate.

A Rao-Blackwellised filter of a discrete chain has no Gaussian block in either slice (``block_plan`` plans both
slices' real nodes or neither): every latent is sampled, so its kernels are the bootstrap's
(``fused_plan.plan_program`` plans them with ``method="bootstrap"``), and so are the detector's view of the
particles (values, no Gaussian), its injections and the replay that differentiates the run
(``BootstrapReplay``, ``fused_hooks_replay.HookRecord.replay``). The per-node engine's Rao-Blackwellised filter of
such a model is its bootstrap filter, bit for bit. It ran there before (the later slice had no block, "nothing to
carry per particle": ``novelty_plan.differentiated`` returned ``None``), and, without a detector, the planned run
dropped the gradient of an observed table's Params (its evidence did not require grad) and raised an ``IndexError``
with a Param in the slice-0 table.

Only a detector that binds no real state reaches it (``KLNovelty`` needs one): ``Rejuvenating`` here, not a
``NoveltyDetector``, redraws a fraction of a firing stream's regimes from the filter's generator and hands them a
fixed share of the weight, the kept particles the rest in proportion to theirs, so the gradient passes through the
weights it returns; and ``test_novelty_not_a_detector.Tempering``. Checked on a three-regime chain (the slice-0
table and the emission table fitted), float64: the replay is the run; at the same seed both engines draw the same
numbers and give the same evidence and gradient; under a forced schedule the gradient is the central difference of
the run.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_fused_gradient import flat_per_stream_gradients
from test_fused_gradient_discrete_observed import attached
from test_fused_gradient_novelty import STEP
from test_fused_gradient_novelty_block import lineage, the_run
from test_novelty_not_a_detector import Tempering

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import fused_hooks_replay
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.fused_gradient import run_with_gradient
from motorsim_ppl.inference.smc import Particles, SMCEngine

REGIMES = 3
STREAMS, PARTICLES, FRAMES = 8, 64, 30


def chain() -> msp.DBN:
    """Regime ``s`` (``Sticky``-like fixed transitions), observed through a noisy symbol ``y``; the slice-0 table
    ``p(s_0)`` and the emission table ``p(y | s)`` are Params."""
    net = msp.DBN("regime-chain")
    stay = np.full((REGIMES, REGIMES), 0.05) + np.eye(REGIMES) * (0.9 - 0.05 * (REGIMES - 2))
    net.node("s", msp.Discrete(REGIMES), init=cpd.Table(msp.Param(np.array([0.5, 0.3, 0.2]))),
             cpd=cpd.Table(stay, given=["s[t-1]"]))
    emission = np.array([[0.7, 0.2, 0.1], [0.15, 0.7, 0.15], [0.1, 0.25, 0.65]])
    net.node("y", msp.Discrete(REGIMES), cpd=cpd.Table(msp.Param(emission), given=["s"]), observed=True)
    return net


def symbols() -> dict:
    """``{"y": (STREAMS, FRAMES)}``: one clip simulated from the chain, a regime switch the filter must follow."""
    clip = msp.simulate(chain(), FRAMES, streams=1, seed=3)["y"][0]
    return {"y": clip.expand(STREAMS, FRAMES)}


class Rejuvenating:
    """Not a ``NoveltyDetector`` (it binds no real state). It fires on its own schedule (``every``: frames 0,
    ``every``, ``2 every``, ... counted in its ``state.info`` key) or where a stream's ESS falls below ``ess`` of
    the particles; a firing stream's particles are each chosen with probability ``fraction`` (the filter's
    generator), their regime redrawn uniformly, and they share ``mass`` of the weight, the kept ones ``1 - mass``
    in proportion to their weights."""

    def __init__(self, every: int | None = None, ess: float | None = None, fraction=0.3, mass=0.2):
        self.every, self.ess, self.fraction, self.mass = every, ess, fraction, mass

    def binding(self, program):
        return None

    def apply(self, program, particles, log_weights, frame, generator, state, log_increment=None):
        count = state.info.get("rejuvenating_count", 0) + 1
        streams, num = log_weights.shape
        if self.every is not None:
            fire = torch.full((streams,), (count - 1) % self.every == 0)
        else:
            fire = 1.0 / torch.softmax(log_weights, -1).square().sum(-1) < self.ess * num
        info = {"rejuvenating_count": count, "novelty_fired": fire.clone()}
        if not bool(fire.any()):
            return particles, log_weights, info
        chosen = (torch.rand(streams, num, generator=generator, dtype=torch.float64) < self.fraction) & fire[:, None]
        drawn = torch.randint(REGIMES, (streams, num), generator=generator)
        values = dict(particles.values)
        values["s"] = torch.where(chosen, drawn.to(values["s"].device), values["s"])
        kept = torch.log_softmax(log_weights.masked_fill(chosen, -math.inf), -1) + math.log(1 - self.mass)
        injected = math.log(self.mass) - torch.log(chosen.sum(-1, keepdim=True).clamp(min=1).double())
        new = torch.where(chosen, injected.expand(streams, num), kept)
        return Particles(values), torch.where(fire[:, None], new, log_weights), info


FORCED = dict(every=5)   # fires at frames 0, 5, 10, ... whatever the parameters
DETECTORS = {"forced": lambda: Rejuvenating(**FORCED), "ess": lambda: Rejuvenating(ess=0.6), "tempering": Tempering,
             "none": lambda: None}


def compiled(build, detector: str, theta=None):
    """``(compiled filter, leaves)``: the chain with its Params attached (``theta``: at those unconstrained values,
    not leaves), Rao-Blackwellised, float64."""
    net, leaves, objective = attached(chain(), symbols())
    if theta is not None:
        net, leaves = objective.network(theta), []
    smc = build(net, particles=PARTICLES, seed=0, dtype=torch.float64, rao_blackwellize=True,
                novelty=DETECTORS[detector]())
    return smc, leaves


@pytest.mark.parametrize("detector", sorted(DETECTORS))
def test_a_chain_rao_blackwellised_with_fitted_params_runs_planned_and_the_replay_is_the_run(detector):
    """(Was: on the per-node engine; without a detector, planned with a log-evidence that did not require grad, or an
    ``IndexError`` with the slice-0 table fitted.) The bootstrap's kernels and replay, the method still the one asked
    for. Measured: the replay's increments are the run's bit for bit in float64 (0.0)."""
    smc, leaves = compiled(msp.compile, detector)
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
    assert smc.method == "rao_blackwell" and smc.engine.program.method == "bootstrap"
    assert smc.engine.program.first.block is None and smc.engine.program.step.block is None
    if detector != "none":
        assert smc.engine.novelty_plan.duck and not smc.engine.novelty_plan.rao_blackwell
    run, result = the_run(smc, symbols()), run_with_gradient(smc.engine, symbols())
    torch.testing.assert_close(result.log_evidence_increments.detach(), run, rtol=0, atol=1e-12)
    gradients = flat_per_stream_gradients(result.log_evidence, leaves)
    assert bool(torch.isfinite(gradients).all()) and bool((gradients.abs() > 1e-3).any(0).all()), gradients
    with pytest.raises(msp.ModelError, match="differentiate whole runs"):
        smc.step(smc.init(), {"y": symbols()["y"][:, 0]})


@pytest.mark.parametrize("detector", sorted(DETECTORS))
def test_the_gradient_is_the_per_node_engines_at_the_same_seed(detector):
    """Both engines draw the same numbers in the same order on a chain: the same filter (the detector fires at the
    same frames, its draws the same), so the same evidence and gradient to float64 round-off (measured with each
    detector: evidence 1.1e-14 apart, gradients 1.3e-15 of up to 3.2 over 12 entries and 8 streams; the per-node
    engine's Rao-Blackwellised filter is its bootstrap's). Breaking the replay (the hook's returned weights
    detached) puts the gradients 0.41-1.6 off."""
    found = {}
    for build, engine in ((msp.compile, FusedEngine), (msp.compile_reference, SMCEngine)):
        smc, leaves = compiled(build, detector)
        assert isinstance(smc.engine, engine)
        result = smc.run(symbols())
        found[build] = result.log_evidence.detach(), flat_per_stream_gradients(result.log_evidence, leaves)
    (planned, planned_gradients), (reference, reference_gradients) = found.values()
    torch.testing.assert_close(planned, reference, rtol=0, atol=1e-12)
    torch.testing.assert_close(planned_gradients, reference_gradients, rtol=0, atol=1e-12)


def test_under_a_forced_schedule_the_gradient_is_the_finite_difference_of_the_run():
    """The same seed at theta +- h draws the same numbers and fires at the same frames: where no resampling index
    and no allocation moves (checked: the run's ancestors), the run's log-evidence is smooth in theta and its
    central difference is the replay's gradient (measured: 7.8e-9 of gradients up to 3.2, 12 entries)."""
    smc, leaves = compiled(msp.compile, "forced")
    gradients = flat_per_stream_gradients(smc.run(symbols()).log_evidence, leaves)
    _, recorded = the_run(smc, symbols(), recorded=True)
    _, _, objective = attached(chain(), symbols())
    theta = objective.initial()
    columns = []
    for name, value in theta.items():
        for entry in range(value.numel()):
            ends = []
            for h in (STEP, -STEP):
                moved = {n: t.clone() for n, t in theta.items()}
                moved[name].view(-1)[entry] += h
                increments, record = the_run(compiled(msp.compile, "forced", moved)[0], symbols(), recorded=True)
                assert torch.equal(lineage(record), lineage(recorded)), (name, entry, h)
                ends.append(increments.sum(1))
            columns.append((ends[0] - ends[1]) / (2 * STEP))
    torch.testing.assert_close(gradients, torch.stack(columns, 1), rtol=0, atol=1e-7)


def test_the_comparison_catches_a_replay_that_skips_the_detector(monkeypatch):
    """Power: a replay that never calls the detector again (its weights and redraws left out) is not the run
    (measured: 0.13 nats off with the forced schedule; 0.34 at the ESS threshold, 0.31 with ``Tempering``)."""
    monkeypatch.setattr(fused_hooks_replay.HookRecord, "replay", lambda self, t, values, log_weights, *_: (values,
                                                                                                        log_weights))
    smc, leaves = compiled(msp.compile, "forced")
    run, result = the_run(smc, symbols()), run_with_gradient(smc.engine, symbols())
    assert float((result.log_evidence_increments.detach() - run).abs().max()) > 0.05


@pytest.mark.parametrize("detector", sorted(DETECTORS))
def test_without_params_a_chain_rao_blackwellised_is_the_bootstrap_filter(detector):
    """(Was, with a detector that is not a ``NoveltyDetector``: a ``TypeError``, its view of the particles reading a
    carried covariance there is none of.) The bootstrap's filter bit for bit, and the per-node engine's (measured
    over the four: evidence 7.1e-15, marginals 1.9e-13 apart)."""
    results = {}
    for build, options in ((msp.compile, dict(rao_blackwellize=True)), (msp.compile_reference, dict(
            rao_blackwellize=True)), (msp.compile, dict(proposal="bootstrap", rao_blackwellize=False))):
        smc = build(chain(), particles=PARTICLES, seed=0, dtype=torch.float64, novelty=DETECTORS[detector](),
                    **options)
        results[len(results)] = smc.run(symbols())
    planned, reference, bootstrap = results.values()
    assert torch.equal(planned.log_evidence, bootstrap.log_evidence)
    assert torch.equal(planned.marginal("s"), bootstrap.marginal("s"))
    torch.testing.assert_close(planned.log_evidence, reference.log_evidence, rtol=0, atol=1e-12)
    torch.testing.assert_close(planned.marginal("s"), reference.marginal("s"), rtol=0, atol=1e-12)


def test_numba_kernels_run_a_chain_rao_blackwellised_as_the_bootstrap():
    """(Was: a ``ModelError``, the numba Rao-Blackwellised kernel having no block to run.) The numba bootstrap kernels,
    bit for bit."""
    pytest.importorskip("numba")
    options = dict(particles=PARTICLES, seed=0, dtype=torch.float64, kernels="numba")
    planned = msp.compile(chain(), rao_blackwellize=True, **options)
    assert planned.method == "rao_blackwell" and "kernels='numba'" in repr(planned)
    result = planned.run(symbols())
    bootstrap = msp.compile(chain(), proposal="bootstrap", rao_blackwellize=False, **options).run(symbols())
    assert torch.equal(result.log_evidence, bootstrap.log_evidence)
    assert torch.equal(result.marginal("s"), bootstrap.marginal("s"))
