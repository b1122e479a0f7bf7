"""Detectors that run their own code, Rao-Blackwellised, where no Gaussian block reads a discrete node.

A detector overriding ``apply()`` / ``belief()``, one whose observation or redraw has no planned form, and a
``novelty=`` that is not a ``NoveltyDetector`` run their own ``apply`` on the buffers viewed as particles
(``inference/fused_hooks.py``), reading and returning a Gaussian per particle. The compile stage then plans the
Rao-Blackwellised blocks per particle (``novelty_plan.carry_per_particle``); a block that reads no discrete node
is one configuration (``C = 1``, every particle's configuration 0), its covariance ``(B, P, E, E)`` carried and
resampled with the particles. (It used to stay on the per-node engine.)

The model: a goal ``g`` that only a discrete cue reads, and a real ``pos`` that reads no discrete node. In float64 at
one seed both engines give the same filter, injections included (1e-9). Without the cue every particle's Gaussian
is the Kalman filter's and ``N_x`` is it too, so under forced injections the log-evidence, means and covariances
are ``msp.exact``'s to round-off, and the goal's marginal stays its prior within Monte Carlo error.
"""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from test_fused_novelty import Counted, Wary
from test_novelty_not_a_detector import Delegating, Tempering

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler import novelty_plan
from motorsim_ppl.inference import fused_hooks, novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine

FORCED = dict(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.05, actions="g", states="pos")
PRIOR = [0.3, 0.3, 0.4]


def free(observation: str = "plain", cue: bool = True, goal: str = "sticky"):
    """``g`` (``Sticky`` or ``Persist``), a discrete ``cue`` observed given ``g`` (``cue=True``), ``pos`` a random walk
    that reads no discrete node, observed as ``obs``: ``Gaussian(given=[pos])`` (``"plain"``) or reading
    ``pos[t-1]`` too (``"lag"``: no planned form for the detector)."""
    net = msp.DBN("free-block")
    net.node("g", msp.Discrete(3), init=cpd.Table(PRIOR), cpd=cpd.Sticky(0.9) if goal == "sticky" else cpd.Persist())
    if cue:
        net.node("cue", msp.Discrete(3), observed=True,
                 cpd=cpd.Table([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]], given=["g"]))
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.3),
             cpd=cpd.LinearGaussian([0.9], bias=[0.1], scale=0.1, given=["pos[t-1]"]))
    if observation == "lag":
        model = cpd.LinearGaussian([1.0, 0.5], bias=[0.0], scale=0.2, given=["pos", "pos[t-1]"])
    else:
        model = cpd.Gaussian(0.2, given=["pos"])
    net.node("obs", msp.Real(1), cpd=model, observed=True)
    return net


@dataclasses.dataclass
class Widening(novelty.KLNovelty):
    """Overrides ``belief()``: the injected particles' state Gaussian is ``N_x`` with its covariance four times
    wider, so their covariances differ from the others' (and the carried ones must travel with them)."""

    def belief(self, *args):
        belief, mean, cov = super().belief(*args)
        return belief, mean, cov * 4.0


DETECTORS = {"wary": lambda: Wary(threshold=0.3, actions="g", states="pos"), "counted": lambda: Counted(**FORCED),
             "widening": lambda: Widening(**FORCED), "delegating": lambda: Delegating(**FORCED),
             "tempering": Tempering}
CASES = [("plain", name) for name in sorted(DETECTORS)] + [("lag", "kl"), ("lag", "widening")]


def detector(name: str):
    return novelty.KLNovelty(**FORCED) if name == "kl" else DETECTORS[name]()


def observations(net, streams: int, dtype=torch.float64) -> dict:
    data = msp.simulate(net, 40, streams=streams, seed=5)
    return {name: value.to(dtype) if value.is_floating_point() else value for name, value in data.items()
            if net.nodes[name].observed}


def assert_per_particle(smc) -> None:
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
    plan = smc.engine.novelty_plan
    assert plan.hooks and plan.per_particle
    for block in (smc.engine.program.first.block, smc.engine.program.step.block):
        assert block.per_particle and block.offsets.shape[1] == 1   # one configuration: no discrete parent


@pytest.mark.parametrize("observation,name", CASES)
def test_hooked_detectors_plan_a_block_without_discrete_parents_per_particle(observation, name):
    assert_per_particle(msp.compile(free(observation), particles=50, rao_blackwellize=True, novelty=detector(name)))


def test_a_plain_kl_detector_keeps_the_shared_block():
    """The default rule on a planned form stays on one covariance per stream and the fast score (its speed)."""
    smc = msp.compile(free(), particles=50, rao_blackwellize=True, novelty=novelty.KLNovelty(**FORCED))
    plan = smc.engine.novelty_plan
    assert plan.fast and not plan.hooks and not plan.per_particle
    assert not smc.engine.program.step.block.per_particle


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("observation,name", CASES)
def test_hooked_detectors_give_the_per_node_engines_filter(observation, name):
    net = free(observation)
    data = observations(net, 6)
    options = dict(particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64)
    planned = msp.compile(free(observation), novelty=detector(name), **options)
    reference = msp.compile_reference(free(observation), novelty=detector(name), **options)
    assert_per_particle(planned)
    assert isinstance(reference.engine, SMCEngine)
    result, expected = planned.run(data), reference.run(data)
    assert (int(result.diagnostics.injected.sum()) > 0) == (name != "tempering")
    torch.testing.assert_close(result.log_evidence, expected.log_evidence, rtol=0, atol=1e-9)
    torch.testing.assert_close(result.marginal("g"), expected.marginal("g"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.mean("pos"), expected.mean("pos"), rtol=0, atol=1e-9)
    torch.testing.assert_close(result.cov("pos"), expected.cov("pos"), rtol=0, atol=1e-9)
    assert torch.equal(result.diagnostics.injected, expected.diagnostics.injected)
    assert len(result.injections) == len(expected.injections)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_the_comparison_catches_a_write_back_that_drops_the_covariances(monkeypatch):
    """Power: a write-back that keeps the carried covariances instead of those the hook returned; ``Widening``
    measured 0.43 nats off in log-evidence (0.28 with the lagged observation), p(g) 0.12 (0.17). (The detectors that
    place ``N_x`` return every particle's covariance unchanged here, so they cannot tell.)"""
    write_back = fused_hooks.write_back

    def dropping(program, buffers, particles, hosts=None, generator=None):
        carried = buffers.cov.copy()
        write_back(program, buffers, particles, hosts, generator)
        buffers.cov[...] = carried

    monkeypatch.setattr(fused_hooks, "write_back", dropping)
    with pytest.raises(AssertionError, match="Tensor-likes are not close"):
        test_hooked_detectors_give_the_per_node_engines_filter("plain", "widening")


def test_online_steps_give_the_bits_of_a_run():
    net = free()
    data = observations(net, 2, torch.float32)
    smc = msp.compile(net, particles=100, seed=3, rao_blackwellize=True, novelty=Widening(**FORCED))
    state = smc.init()
    for t in range(40):
        state = smc.step(state, {name: value[:, t] for name, value in data.items()})
    result = smc.run(data)
    assert torch.equal(state.log_evidence, result.log_evidence)
    assert torch.equal(state.marginal("g"), result.marginal("g")[:, -1])


@dataclasses.dataclass
class Recording(novelty.KLNovelty):
    """Overrides ``apply()``: keeps every frame it is handed."""

    frames: list = dataclasses.field(default_factory=list)

    def apply(self, program, particles, log_weights, frame, *args, **kwargs):
        self.frames.append(dict(frame))
        return super().apply(program, particles, log_weights, frame, *args, **kwargs)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("method", ["bootstrap", "optimal", "rao_blackwell"])
def test_a_hook_is_handed_every_observed_node_as_on_the_per_node_engine(method):
    """The cue measures no state, yet the per-node engine hands ``apply`` the whole frame, and the default belief
    checks it (``program.checked_frame``): the planned hooks once handed only the state's observations and raised
    ``no observations for observed node(s) ['cue']`` (bootstrap, optimal; Rao-Blackwellised, this model ran
    per-node). The same values, missing ones as NaN / -1 (the per-node engine's as ``(value, present)``)."""
    options = dict(proposal="bootstrap", rao_blackwellize=False) if method == "bootstrap" else (
        dict(proposal="optimal", rao_blackwellize=False) if method == "optimal" else dict(rao_blackwellize=True))
    data = observations(free(), 2)
    data["cue"][0, 3] = -1   # a missing cue
    data["obs"][1, 4] = math.nan
    engines = []
    for compile_ in (msp.compile, msp.compile_reference):
        hook = Recording(**FORCED)
        smc = compile_(free(), particles=50, seed=0, novelty=hook, dtype=torch.float64, **options)
        smc.run(data)
        engines.append((type(smc.engine), hook.frames))
    (planned, frames), (reference, expected) = engines
    assert planned is FusedEngine and reference is SMCEngine
    assert len(frames) == len(expected) == 40
    for frame, checked in zip(frames, expected):
        assert sorted(frame) == sorted(checked) == ["cue", "obs"]
        for name, (value, present) in checked.items():   # (the per-node engine hands the checked frame)
            want = value.masked_fill(~present, -1 if name == "cue" else math.nan)
            assert torch.equal(frame[name].nan_to_num(7.0), want.nan_to_num(7.0)), name


@pytest.mark.parametrize("observation,name,why", [
    ("plain", "wary", r"novelty=Wary overrides belief\(\)"),
    ("plain", "counted", r"novelty=Counted overrides apply\(\)"),
    ("plain", "delegating", "novelty=Delegating is not a NoveltyDetector"),
    ("lag", "kl", r"novelty=KLNovelty observes the states through 'obs', which also reads pos\[t-1\]")])
def test_a_detector_running_its_own_code_says_why_it_needs_the_cpu(observation, name, why):
    """On a device other than the CPU such a detector is a ``ModelError`` saying why (it was the per-node fallback,
    then ``compile``'s bare "method 'rao_blackwell' with these options runs on the CPU engine only"). No CUDA here:
    the planner is called as ``compile`` calls it on one."""
    smc = msp.compile(free(observation), particles=50, rao_blackwellize=True, novelty=detector(name))
    plan = smc.engine.novelty_plan
    with pytest.raises(msp.ModelError, match=f"device='cuda:0': {why}.*on the CPU only; compile with device='cpu'"):
        novelty_plan.plan_novelty(free(observation), plan.detector, plan.program, smc.engine.program, "cuda:0")


def forced_against_exact(make, streams: int = 48) -> dict:
    """No cue, ``g`` static: each particle's Gaussian is the Kalman filter's, so under injections at frames 1, 6, ...
    the log-evidence, means and covariances are ``msp.exact``'s (float64 round-off), and ``p(g = 2)`` over the last
    10 frames is the prior's 0.4 within 4 standard errors across streams. Returns the figures."""
    net = free(cue=False, goal="persist")
    data = observations(net, streams)
    exact = msp.exact(net).run(data)
    smc = msp.compile(net, particles=200, seed=0, rao_blackwellize=True, dtype=torch.float64, novelty=make())
    assert_per_particle(smc)
    result = smc.run(data)
    assert int(result.diagnostics.injected.sum()) == 8 * streams
    goal = result.marginal("g")[:, -10:, 2].mean(1)
    report = {"log_evidence": float((result.log_evidence - exact.log_evidence).abs().max()),
              "mean": float((result.mean("pos") - exact.mean("pos")).abs().max()),
              "cov": float((result.cov("pos") - exact.cov("pos")).abs().max()),
              "goal": (float(goal.mean()) - PRIOR[2], float(goal.std()) / math.sqrt(streams))}
    assert max(report["log_evidence"], report["mean"], report["cov"]) < 1e-9, report
    assert abs(report["goal"][0]) <= 4 * report["goal"][1], report
    return report


@pytest.mark.stat
@pytest.mark.parametrize("name", ["counted", "delegating"])
def test_forced_injections_keep_the_exact_filter(name):
    """Measured (both detectors): log-evidence 1.2e-14 off, means 1.8e-15, covariances 4.4e-15; p(g = 2) 0.4046 +-
    0.0031 (|t| = 1.5)."""
    forced_against_exact(DETECTORS[name])


@pytest.mark.stat
def test_the_exact_check_catches_a_view_without_the_carried_covariances(monkeypatch):
    """Power: the hooks handed zero covariances (``N_x`` then misses the within-particle spread): the log-evidence
    measured 1.95 nats off (``Counted``), 6.05 (``Delegating``). And a redraw from the uniform instead of ``p(g)``
    moves p(g = 2) to 0.3764 +- 0.0027 (8.7 standard errors)."""
    view = fused_hooks.buffer_particles

    def without_covariances(program, buffers):
        particles = view(program, buffers)
        mean, cov = particles.gaussian
        return dataclasses.replace(particles, gaussian=(mean, torch.zeros_like(cov)))

    with monkeypatch.context() as patch:
        patch.setattr(fused_hooks, "buffer_particles", without_covariances)
        with pytest.raises(AssertionError, match="log_evidence"):
            forced_against_exact(DETECTORS["counted"])
    redraw = novelty._redraw_actions

    def uniform(binding, values, kept, generator):
        flat = dataclasses.replace(binding, action_cpds={name: None for name in binding.action_cpds})
        return redraw(flat, values, kept, generator)

    monkeypatch.setattr(novelty, "_redraw_actions", uniform)
    with pytest.raises(AssertionError, match="goal"):
        forced_against_exact(DETECTORS["counted"])
