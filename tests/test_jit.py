"""The bootstrap filter on compiled numba kernels (``kernels="numba"``, ``inference/jit/``) against exact answers.

Each statistical check filters ``B`` copies of one clip as independent streams (one run, fixed seed); each
stream gives one statistic ``d_b`` (its error against the exact filter summed over frames) and the check is
``|mean d| <= K_SIGMA * sd(d) / sqrt(B)`` (a t-test of "no bias", as ``tests/test_one_engine.py``). The same
checks against ``kernels="torch"`` compare the two engines in law. Breaking the kernel once (the goal left
out of resampling) fails the reaching check; see the report of issue 13.
"""
from __future__ import annotations

import math
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch
from test_fused_novelty import FORCED, _per_stream
from test_one_engine import ar_net, control_clip, control_net, impossible_hmm

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.models import demonstrators, reaching

pytest.importorskip("numba")

K_SIGMA = 4.0
STREAMS = 16


def replicated(observations: dict, streams: int = STREAMS) -> dict:
    return {n: v.expand(streams, *v.shape) for n, v in observations.items()}


def bias_sigmas(per_stream: torch.Tensor) -> float:
    """``|mean d| / (sd(d) / sqrt(B))`` of per-stream statistics ``d`` ``(B,)``."""
    d = per_stream.double()
    return float(d.mean().abs() / (d.std() / math.sqrt(d.numel())))


def compiled(net, particles=500, seed=0, **options):
    smc = msp.compile(net, particles=particles, seed=seed, proposal="bootstrap", kernels="numba", **options)
    assert isinstance(smc.engine, FusedEngine), repr(smc)
    assert repr(smc).endswith("kernels='numba')"), repr(smc)
    return smc


def reaching_clip(frames=25):
    targets = demonstrators.layout(5)
    z = demonstrators.human_reach(targets, 2, frames=frames, seed=4).z.clone()
    z[[6, 7]] = math.nan          # missing frames: predicted, not reweighted
    z[9, 1] = math.nan            # one missing coordinate
    return reaching.build(targets), {"z": z}


def hmm_net():
    net = msp.DBN("hmm")
    net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]),
             cpd=cpd.Table([[0.8, 0.1, 0.1], [0.15, 0.7, 0.15], [0.1, 0.2, 0.7]], given=["h[t-1]"]))
    net.node("o", msp.Discrete(4), cpd=cpd.Table([[0.6, 0.2, 0.1, 0.1], [0.1, 0.5, 0.3, 0.1],
                                                  [0.1, 0.1, 0.2, 0.6]], given=["h"]), observed=True)
    return net


def test_importing_the_package_does_not_import_numba():
    code = "import sys, motorsim_ppl as msp; msp.compile; print('numba' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.stat
def test_reaching_goal_marginals_and_evidence_match_the_exact_bank():
    net, observations = reaching_clip()
    exact = msp.exact(net).run(observations)
    result = compiled(net, particles=500).run(replicated(observations))
    for goal in (1, 2, 3):
        error = (result.marginal("i")[..., goal] - exact.marginal("i")[:, goal]).sum(1)   # (B,)
        assert bias_sigmas(error) < K_SIGMA, (goal, error)
    evidence = result.log_evidence - float(exact.log_evidence)
    assert bias_sigmas(evidence) < K_SIGMA, evidence
    assert float((result.marginal("i").sum(-1) - 1).abs().max()) < 1e-9


@pytest.mark.stat
def test_a_discrete_hmm_matches_the_forward_algorithm():
    net = hmm_net()
    o = msp.simulate(net, 20, seed=5)["o"].clone()
    o[[3, 9]] = -1
    exact = msp.exact(net).run({"o": o})
    result = compiled(net, particles=300).run(replicated({"o": o}))
    for state in range(3):
        error = (result.marginal("h")[..., state] - exact.marginal("h")[:, state]).sum(1)
        assert bias_sigmas(error) < K_SIGMA, (state, error)
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


@pytest.mark.stat
def test_an_input_node_and_a_linear_gaussian_state_match_the_kalman_filter():
    observations = control_clip()
    exact = msp.exact(control_net()).run(observations)
    result = compiled(control_net(), particles=1000).run(replicated(observations))
    error = (result.mean("x") - exact.mean("x")).sum((1, 2))
    assert bias_sigmas(error) < K_SIGMA, error
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


def test_the_numba_and_torch_kernels_agree_in_law():
    """Stream by stream the two engines' goal marginals and evidence differ by Monte Carlo error only."""
    net, observations = reaching_clip()
    ours = compiled(net, particles=500, seed=1).run(replicated(observations))
    torch_result = msp.compile(net, particles=500, seed=2, proposal="bootstrap").run(replicated(observations))
    error = (ours.marginal("i")[..., 2] - torch_result.marginal("i")[..., 2]).sum(1)
    assert bias_sigmas(error) < K_SIGMA, error
    assert bias_sigmas(ours.log_evidence - torch_result.log_evidence) < K_SIGMA


def test_online_steps_resume_from_pickles_with_the_bits_of_a_run():
    net, observations = reaching_clip(frames=12)
    smc = compiled(net, particles=200)
    batch = replicated(observations, 3)
    run = smc.run(batch)
    state = smc.init()
    for t in range(12):
        state = pickle.loads(pickle.dumps(smc.step(state, {"z": batch["z"][:, t]})))
        torch.testing.assert_close(state.summary["marginal"]["i"], run.marginal("i")[:, t], rtol=0, atol=0)
    torch.testing.assert_close(state.log_evidence, run.log_evidence, rtol=0, atol=0)


def test_same_seed_same_bits_and_batched_streams_are_independent():
    net, observations = reaching_clip(frames=10)
    first = compiled(net, particles=200, seed=3).run(replicated(observations, 4))
    again = compiled(net, particles=200, seed=3).run(replicated(observations, 4))
    assert torch.equal(first.marginal("i"), again.marginal("i"))
    assert not torch.equal(first.marginal("i")[0], first.marginal("i")[1])
    assert first.marginal("i").shape == (4, 10, 5) and first.mean("x").shape == (4, 10, 2)


def test_collapse_raises_naming_the_frame_or_continues_with_minus_infinity():
    clean, broken = [0, 1, 2, 0, 0, 1, 2], [0, 1, 2, 3, 0, 1, 2]
    with pytest.raises(msp.InferenceError, match="frame 3: .* stream 1"):
        compiled(impossible_hmm(), particles=100).run({"o": torch.tensor([clean, broken])})
    result = compiled(impossible_hmm(), particles=100, on_collapse="continue").run({"o": torch.tensor([clean, broken])})
    assert math.isfinite(float(result.log_evidence[0])) and float(result.log_evidence[1]) == -math.inf
    assert not bool(torch.isnan(result.marginal("h")).any())


def full_noise_net():
    net = msp.DBN("full")
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], np.zeros(2), 1.0),
             cpd=cpd.LinearGaussian([np.eye(2)], np.zeros(2), cov=[[0.1, 0.05], [0.05, 0.1]], given=["x[t-1]"]))
    net.node("y", msp.Real(2), cpd=cpd.Gaussian(0.5, given=["x"]), observed=True)
    return net


def test_what_the_numba_kernels_do_not_cover_is_a_model_error_naming_the_fix():
    net, _ = reaching_clip()
    with pytest.raises(msp.ModelError, match="kernels='torch'"):
        msp.compile(net, proposal="optimal", kernels="numba")   # no compiled kernels for the optimal proposal
    with pytest.raises(msp.ModelError, match="not an option"):
        msp.compile(net, proposal="bootstrap", kernels="jax")
    with pytest.raises(msp.ModelError, match="not 'optimal'.*kernels='torch'"):   # the method, detector or not
        msp.compile(net, proposal="optimal", kernels="numba", novelty=msp.inference.KLNovelty())
    for options in ({"device": "cuda"}, {"device": "cuda", "novelty": msp.inference.KLNovelty()}):
        with pytest.raises(msp.ModelError, match="device"):
            try:
                msp.compile(net, proposal="bootstrap", kernels="numba", **options)
            except msp.ModelError as error:
                assert "kernels='torch'" in str(error) or "not a torch device" in str(error) or "cuda" in str(error)
                raise
    with pytest.raises(msp.ModelError, match="node 'x'.*covariance.*kernels='torch'"):
        msp.compile(full_noise_net(), proposal="bootstrap", kernels="numba")
    with pytest.raises(msp.ModelError, match="node '[xy]'.*Fn.*kernels='torch'"):
        msp.compile(ar_net(with_fn=True), proposal="bootstrap", kernels="numba")


class OwnScore(msp.inference.KLNovelty):
    """KLNovelty's score through a subclass: not the planned score (``NoveltyPlan.fast``), so never between numba
    frames."""

    def score(self, belief, memory):
        return super().score(belief, memory)


BOOTSTRAP, RAO_BLACKWELL = {"proposal": "bootstrap"}, {"rao_blackwellize": True}
TORCH_ONLY = [(RAO_BLACKWELL, {"novelty": msp.inference.KLNovelty()}, "novelty=KLNovelty"),
              (BOOTSTRAP, {"novelty": OwnScore()}, "novelty=OwnScore")]
TORCH_ONLY += [(method, options, named) for method in (BOOTSTRAP, RAO_BLACKWELL) for options, named in (
    ({"preserve": "i"}, "preserve='i'"), ({"qmc": True}, "qmc=True"), ({"resampling": "multinomial"},
                                                                        "resampling='multinomial'"),
    ({"resampling": "stratified", "preserve": "i"}, "preserve='i', resampling='stratified'"))]


@pytest.mark.parametrize("method, options, named", TORCH_ONLY,
                         ids=[f"{'rb' if m is RAO_BLACKWELL else 'bootstrap'}-{n}" for m, _, n in TORCH_ONLY])
def test_options_the_numba_passes_lack_run_on_the_torch_kernels_with_their_bits(method, options, named):
    """``novelty=`` (but the planned ``KLNovelty`` on the bootstrap, below), ``preserve=``, ``qmc=True`` and another
    resampling scheme (once refused): the torch planned kernels with those options (``compile_jit.TorchForOptions``),
    ``repr`` naming them; the run of ``kernels="torch"`` at the same seed, bit for bit (its statistical tests are
    the torch kernels' own). The numba-kind engine seeded ``seed + 1`` fails every case's comparison (10 of 10).
    Goals switch (``stay=0.95``), so that the Rao-Blackwellised filter draws them with ``preserve=`` too (with
    static goals it draws nothing there)."""
    _, observations = reaching_clip()
    net = reaching.build(demonstrators.layout(5), stay=0.95)
    found = {}
    for kernels in ("torch", "numba"):
        smc = msp.compile(net, particles=100, seed=3, kernels=kernels, **method, **options)
        assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
        found[kernels] = smc.run(replicated(observations, 4))
    assert type(smc.engine).__name__ == "TorchForOptions" and smc.engine.kernels == "numba"
    assert f"kernels='numba' (torch kernels: the numba passes do not run {named})" in repr(smc), repr(smc)
    torch_run, numba_run = found["torch"], found["numba"]
    assert torch.equal(numba_run.log_evidence, torch_run.log_evidence)
    assert torch.equal(numba_run.ess, torch_run.ess)
    for name, marginal in torch_run.marginals.items():
        assert torch.equal(numba_run.marginals[name], marginal), name
    assert torch.equal(numba_run.mean("x"), torch_run.mean("x"))
    if "novelty" in options:
        assert len(torch_run.injections) > 0   # the detector fired: the comparison covers its rejuvenation
        assert len(numba_run.injections) == len(torch_run.injections)


@pytest.mark.parametrize("kernels, detector", [("torch", OwnScore), ("numba", OwnScore),
                                              ("numba", msp.inference.KLNovelty)])
def test_online_steps_with_a_detector_on_numba_give_the_bits_of_a_run(kernels, detector):
    """``init``/``step`` of ``kernels="numba"`` with ``novelty=``, pickled between frames: the run's bits, on the
    torch kernels (``OwnScore``; the same as ``kernels="torch"``) and between numba frames (``KLNovelty``)."""
    net, observations = reaching_clip()
    frames = replicated(observations, 3)["z"]
    smc = msp.compile(net, particles=100, seed=3, proposal="bootstrap", kernels=kernels, novelty=detector())
    state = smc.init(streams=3)
    for t in range(frames.shape[1]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"z": frames[:, t]})))
    run = msp.compile(net, particles=100, seed=3, proposal="bootstrap", kernels="torch", novelty=detector())
    whole = (run if detector is OwnScore else smc).run({"z": frames})
    assert len(whole.injections) > 0
    assert torch.equal(state.log_evidence, whole.log_evidence)


def test_a_missing_numba_is_a_model_error_saying_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "numba", None)   # import numba now raises ImportError
    net, _ = reaching_clip()
    with pytest.raises(msp.ModelError, match=r"pip install motorsim-ppl\[jit\]"):
        msp.compile(net, proposal="bootstrap", kernels="numba")
    with pytest.raises(msp.ModelError, match=r"pip install motorsim-ppl\[jit\]"):   # the torch-kernel fallback too
        msp.compile(net, proposal="bootstrap", kernels="numba", preserve="i")


@pytest.mark.parametrize("case", ["reaching", "hmm", "control"])
def test_the_generated_kernels_agree_with_the_interpreted_op_rows(monkeypatch, tmp_path, case):
    """``codegen.py`` writes each slice's op rows out as source; interpreting the same rows (``bootstrap.frame``)
    on the same draws gives the same filter to round-off."""
    from motorsim_ppl.inference.jit import bootstrap

    monkeypatch.setenv("MOTORSIM_JIT_CACHE", str(tmp_path))
    if case == "reaching":
        net, observations = reaching_clip(frames=15)
    elif case == "hmm":
        net, observations = hmm_net(), {"o": msp.simulate(hmm_net(), 15, seed=2)["o"]}
    else:
        net, observations = control_net(), control_clip()
    batch = replicated(observations, 3)
    smc = compiled(net, particles=300, seed=4)
    generated = smc.run(batch)
    assert smc.engine.generated is not None   # (the module is written once per source, then imported)
    monkeypatch.setattr(bootstrap, "GENERATED", False)
    interpreted = compiled(net, particles=300, seed=4).run(batch)
    for name in interpreted.marginals:
        torch.testing.assert_close(generated.marginal(name), interpreted.marginal(name), rtol=0, atol=1e-9)
    for name in interpreted.means:
        torch.testing.assert_close(generated.mean(name), interpreted.mean(name), rtol=1e-5, atol=1e-6, equal_nan=True)
    torch.testing.assert_close(generated.log_evidence, interpreted.log_evidence, rtol=0, atol=1e-6)


# -- the planned KLNovelty between numba frames ---------------------------------------------------------------------
def numba_and_torch_agree(detector, count=48, frames=45, particles=200, sigmas=4.0):
    """The numba bootstrap with ``detector`` between its frames and the torch kernels (another seed) on the same 48
    three-target feints: per statistic (log-evidence, p(final goal) over the last 10 frames, injections), the paired
    difference across streams within ``sigmas`` standard errors, as ``test_fused_novelty._engines_agree``."""
    targets, clips = demonstrators.clip_set(3, count, True, seed=31, frames=frames)
    z = torch.stack([c.z for c in clips])
    net = reaching.build(targets)
    found = {}
    for kernels, seed in (("numba", 0), ("torch", 1)):
        smc = msp.compile(net, particles=particles, seed=seed, proposal="bootstrap", novelty=detector,
                          kernels=kernels)
        found[kernels] = _per_stream(smc.run({"z": z}), clips)
    assert type(smc.engine).__name__ == "FusedEngine"
    report = {}
    for name in found["numba"]:
        difference = found["numba"][name] - found["torch"][name]
        error = float(difference.std()) / math.sqrt(count)
        report[name] = (float(difference.mean()), error, float(found["numba"][name].mean()))
        assert abs(float(difference.mean())) <= sigmas * max(error, 1e-12), (name, report)
    return report


def test_kl_novelty_runs_between_the_numba_frames():
    net, observations = reaching_clip()
    smc = compiled(net, novelty=msp.inference.KLNovelty())
    assert type(smc.engine).__name__ == "JitBootstrap" and "torch kernels" not in repr(smc), repr(smc)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
def test_kl_novelty_on_the_numba_bootstrap_agrees_with_the_torch_kernels():
    """KLNovelty at its calibrated threshold, and forced to inject every 5th frame with mass 0.05."""
    report = numba_and_torch_agree(msp.inference.KLNovelty())
    assert report["injections"][2] > 0.5        # the calibrated detector fires on feints
    forced = numba_and_torch_agree(msp.inference.KLNovelty(**FORCED))
    assert forced["injections"][:2] == (0.0, 0.0)


def test_a_detector_that_never_fires_leaves_the_numba_bootstrap_bits():
    """Where the detector never fires, the numba pass with it draws what the pass without it draws, in the same
    order: the same bits (its resampling after the score, from the same offsets)."""
    net, observations = reaching_clip()
    silent = compiled(net, seed=2, novelty=msp.inference.KLNovelty(threshold=math.inf)).run(replicated(observations))
    plain = compiled(net, seed=2).run(replicated(observations))
    assert len(silent.injections) == 0
    assert torch.equal(silent.log_evidence, plain.log_evidence)
    assert torch.equal(silent.marginal("i"), plain.marginal("i")) and torch.equal(silent.mean("x"), plain.mean("x"))


def test_the_summaries_after_an_injection_are_the_injected_particles():
    """Forced to inject at frame 1 and never resampling (``ess_threshold=0``): each frame's marginals and means are
    the weighted sums over the particles the step leaves, the injected ones included (the summaries the frame's pass
    took before the detector, taken again). Left as the pass took them, frame 1's marginals are 0.017 off."""
    net, observations = reaching_clip()
    smc = compiled(net, particles=100, ess_threshold=0.0, novelty=msp.inference.KLNovelty(**FORCED))
    z = replicated(observations, 3)["z"]
    state = smc.init(streams=3)
    for t in range(3):
        state = smc.step(state, {"z": z[:, t]})
        weights, values = torch.exp(state.log_weights), state.particles.values
        assert bool(state.info.novelty_fired.all()) == (t == 1) and not state.info.resampled.any()
        marginal = torch.zeros(3, 5, dtype=torch.float64).scatter_add_(1, values["i"].long(), weights)
        torch.testing.assert_close(state.summary["marginal"]["i"], marginal, rtol=0, atol=1e-12)
        torch.testing.assert_close(state.summary["mean"]["x"], (weights.unsqueeze(-1) * values["x"]).sum(1),
                                   rtol=1e-5, atol=1e-5)
