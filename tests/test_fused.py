"""The bootstrap filter on planned kernels (``inference/fused.py``) against exact filters and the per-node engine.

``proposal="bootstrap"`` runs on kernels planned at compile time; ``msp.compile_reference`` keeps the
per-node reference engine (``smc.py``) for these cross-checks.

Accuracy is judged relative to the generic bootstrap at the same particle count:
both are run over the same clips with the same seed numbers (different random
streams), and the fused backend's mean total-variation distance to the exact
marginals must not exceed the generic one's by more than k sigma, sigma the
standard error of the mean paired difference (pairing by clip cancels how hard
each clip is). A deliberately broken variant (the goal not resampled with the
positions) fails the same check.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import fused_buffers, fused_one_stream
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.models import demonstrators, reaching

K_SIGMA = 4.0   # one-sided, on the mean of 12 paired differences
SEEDS = range(2)


def reaching_case(frames=20, clips=6):
    targets = demonstrators.layout(5)
    net = reaching.build(targets)
    observations = []
    for clip in range(clips):
        z = demonstrators.human_reach(targets, clip % 5, frames=frames, seed=clip).z.clone()
        z[[4, 9]] = math.nan   # missing frames: predict without reweighting
        observations.append({"z": z})
    return net, observations, "i"


def hmm_net(impossible: bool = False):
    net = msp.DBN("hmm")
    net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.3, 0.2]),
             cpd=cpd.Table([[0.8, 0.1, 0.1], [0.15, 0.7, 0.15], [0.1, 0.2, 0.7]], given=["h[t-1]"]))
    emission = [[0.7, 0.2, 0.1, 0.0], [0.1, 0.6, 0.3, 0.0], [0.2, 0.1, 0.7, 0.0]] if impossible else \
        [[0.6, 0.2, 0.1, 0.1], [0.1, 0.5, 0.3, 0.1], [0.1, 0.1, 0.2, 0.6]]
    net.node("o", msp.Discrete(4), cpd=cpd.Table(emission, given=["h"]), observed=True)
    return net


def hmm_case(frames=15, clips=6):
    net = hmm_net()
    observations = []
    for clip in range(clips):
        o = msp.simulate(net, frames, seed=clip)["o"].clone()
        o[3] = -1
        observations.append({"o": o})
    return net, observations, "h"


def switching_case(frames=15, clips=6):
    """A static mode selecting the drift and noise of a linear-Gaussian state (LinearGaussian with a discrete
    parent, per-mode scales): exact by the Kalman bank."""
    net = msp.DBN("modes")
    net.node("m", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], 0.0, 1.0),
             cpd=cpd.LinearGaussian([0.9], bias=[[0.3], [-0.3]], scale=[0.3, 0.6], given=["x[t-1]", "m"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.5, given=["x"]), observed=True)
    observations = []
    for clip in range(clips):
        y = msp.simulate(net, frames, seed=clip)["y"].clone()
        y[5] = math.nan
        observations.append({"y": y})
    return net, observations, "m"


def mean_tv(net, observations, node, particles, reference=False, **options):
    """Mean TV of the filtering marginals to the exact ones, per (clip, seed): a list."""
    engine = msp.exact(net)
    values = []
    for obs in observations:
        exact = engine.run(obs).marginal(node)
        for seed in SEEDS:
            build = msp.compile_reference if reference else msp.compile
            smc = build(net, particles=particles, seed=seed, proposal="bootstrap", **options)
            values.append(float(0.5 * (smc.run(obs).marginal(node) - exact).abs().sum(-1).mean()))
    return values


def within_bound(fused, generic) -> tuple[bool, str]:
    difference = np.asarray(fused) - np.asarray(generic)
    bound = K_SIGMA * difference.std(ddof=1) / math.sqrt(difference.size)
    return difference.mean() <= bound, (f"fused {np.mean(fused):.4f}, generic {np.mean(generic):.4f}, mean "
                                        f"difference {difference.mean():.4f}, bound {bound:.4f}")


@pytest.mark.parametrize("case, particles", [(reaching_case, 2000), (hmm_case, 300),
                                                    (switching_case, 300)])
def test_accuracy_matches_generic_bootstrap(case, particles):
    net, observations, node = case()
    fused = mean_tv(net, observations, node, particles)
    generic = mean_tv(net, observations, node, particles, reference=True)
    ok, message = within_bound(fused, generic)
    assert ok, message


def forgets_the_goal(resample):
    """Broken on purpose: resampling moves the positions but leaves the goals where they were."""

    def broken(self, *args):
        before = list(self.index)
        ancestors = resample(self, *args)
        self.index = [self.index[0], before[1]]
        return ancestors

    return broken


def forgets_the_goal_on_one_stream(resample):
    """``forgets_the_goal`` on one CPU stream's frames (``fused_one_stream``), which resample by themselves."""

    def broken(self, weights, index):
        goals = index[1]
        parents = resample(self, weights, index)
        index[1] = goals
        return parents

    return broken


def test_broken_variant_fails_the_same_check(monkeypatch):
    net, observations, node = reaching_case()
    generic = mean_tv(net, observations, node, 2000, reference=True)
    monkeypatch.setattr(fused_buffers.Buffers, "resample", forgets_the_goal(fused_buffers.Buffers.resample))
    frames = fused_one_stream.OneStreamFrames
    monkeypatch.setattr(frames, "resample", forgets_the_goal_on_one_stream(frames.resample))
    broken = mean_tv(net, observations, node, 2000)
    ok, message = within_bound(broken, generic)
    assert not ok, message


def test_same_seed_same_bits_and_seeds_differ():
    net, observations, _ = reaching_case(clips=1)
    runs = [msp.compile(net, particles=200, seed=s, proposal="bootstrap").run(observations[0]) for s in (3, 3, 4)]
    for field in ("marginals", "means", "covs", "active"):
        for name, value in getattr(runs[0], field).items():
            assert torch.equal(value.nan_to_num(), getattr(runs[1], field)[name].nan_to_num()), (field, name)
    assert torch.equal(runs[0].log_evidence, runs[1].log_evidence)
    assert not torch.equal(runs[0].marginal("i"), runs[2].marginal("i"))


def test_result_fields_and_missing_frames():
    net, observations, _ = reaching_case(clips=1)
    obs = observations[0]
    fused = msp.compile(net, particles=300, proposal="bootstrap").run(obs)
    generic = msp.compile_reference(net, particles=300, proposal="bootstrap").run(obs)
    for name in ("marginal", "mean", "cov", "active_models"):
        for node in (("c", "i") if name in ("marginal", "active_models") else ("u", "x")):
            assert getattr(fused, name)(node).shape == getattr(generic, name)(node).shape, (name, node)
    assert fused.ess.shape == fused.resampled.shape == (20,)
    assert torch.isnan(fused.mean("u")[0]).all() and torch.isfinite(fused.mean("u")[1:]).all()
    assert torch.equal(fused.marginal("c"), torch.ones(20, 1, dtype=torch.float64))
    # A missing frame adds nothing to the evidence (the weights were normalised before it).
    assert fused.log_evidence_increments[0, [4, 9]].abs().max() < 1e-12
    assert torch.allclose(fused.marginal("i").sum(-1), torch.ones(20, dtype=torch.float64), atol=1e-9)
    assert ((fused.active_models("i") >= 1) & (fused.active_models("i") <= 5)).all()
    # Means agree with the generic engine's to within Monte Carlo error (posterior sd ~ 5 mm).
    assert (fused.mean("x")[1:] - generic.mean("x")[1:]).abs().max() < 0.02
    assert torch.isclose(fused.log_evidence, generic.log_evidence, atol=5.0)


def test_batched_streams_match_single_runs_in_shape():
    net, observations, _ = reaching_case(clips=2)
    z = torch.stack([o["z"] for o in observations])
    result = msp.compile(net, particles=100, proposal="bootstrap").run({"z": z})
    assert result.marginal("i").shape == (2, 20, 5) and result.cov("x").shape == (2, 20, 2, 2)
    assert result.log_evidence.shape == (2,)
    z[0, 7] = math.nan   # missing in one stream only: that stream predicts, the other reweights
    partial = msp.compile(net, particles=100, proposal="bootstrap").run({"z": z})
    assert abs(float(partial.log_evidence_increments[0, 7])) < 1e-12
    assert float(partial.log_evidence_increments[1, 7]) != 0.0
    big = msp.compile(net, particles=3000, proposal="bootstrap").run({"z": z})   # counting resampler (B P >= 4096)
    assert torch.allclose(big.marginal("i").sum(-1), torch.ones(2, 20, dtype=torch.float64), atol=1e-9)


def test_bad_observations_and_unsupported_options_raise():
    net, observations, _ = reaching_case(clips=1)
    smc = msp.compile(net, particles=50, proposal="bootstrap")
    with pytest.raises(msp.ModelError, match="'z'"):
        smc.run({"z": torch.zeros(10, 3)})
    with pytest.raises(msp.ModelError, match="infinite"):
        smc.run({"z": torch.full((10, 2), math.inf)})
    with pytest.raises(msp.ModelError, match="not an observed node"):
        smc.run({"z": observations[0]["z"], "x": observations[0]["z"]})
    with pytest.raises(msp.ModelError, match="'z'"):
        smc.step(smc.init(), {"z": torch.zeros(3)})
    assert isinstance(smc.engine, FusedEngine)
    # Half precision is refused on both engines, naming the fix (it used to run on the per-node engine).
    for dtype in (torch.float16, torch.bfloat16):
        for backend in (None, "generic"):
            build = msp.compile_reference if backend == "generic" else msp.compile
            with pytest.raises(msp.ModelError, match=r"half precision.*use dtype=torch.float32"):
                build(net, particles=50, proposal="bootstrap", dtype=dtype)
    sqmc = msp.compile(net, particles=50, proposal="bootstrap", qmc=True)   # SQMC for the bootstrap: planned
    assert isinstance(sqmc.engine, FusedEngine) and sqmc.engine.sqmc_moves and sqmc.method == "bootstrap"
    with pytest.raises(msp.ModelError, match="backend"):
        msp.compile(net, backend="turbo")


def test_sticky_goal_agrees_with_generic_bootstrap():
    """Sticky (switching goal) has no exact engine; at 4,000 particles both filters sit within ~0.05 TV of it."""
    targets = demonstrators.layout(3)
    net = reaching.build(targets, stay=0.9)
    clip = demonstrators.human_reach(targets, 0, frames=15, seed=2, switch_to=2)
    fused = msp.compile(net, particles=4000, proposal="bootstrap").run({"z": clip.z}).marginal("i")
    generic = msp.compile_reference(net, particles=4000, proposal="bootstrap").run({"z": clip.z})
    generic = generic.marginal("i")
    assert float(0.5 * (fused - generic).abs().sum(-1).mean()) < 0.1


def test_fn_cpd_runs_on_the_planned_engine():
    net = msp.DBN("fn")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], 0.0, 1.0),
             cpd=cpd.Fn(lambda x: torch.distributions.Independent(torch.distributions.Normal(x, 1.0), 1),
                        given=["x[t-1]"]))
    net.node("y", msp.Real(1), cpd=cpd.Gaussian(0.5, given=["x"]), observed=True)
    smc = msp.compile(net, particles=50, proposal="bootstrap")
    assert isinstance(smc.engine, FusedEngine) and smc.method == "bootstrap"   # called on the batched parents
    assert smc.run({"y": torch.zeros(4, 1)}).mean("x").shape == (4, 1)


def test_collapse_raises_naming_the_frame():
    net = hmm_net(impossible=True)
    o = torch.tensor([0, 1, 2, 3, 0])   # no state emits 3
    with pytest.raises(msp.InferenceError, match="frame 3"):
        msp.compile(net, particles=100, proposal="bootstrap").run({"o": o})


def test_collapse_of_one_stream_among_many_raises_naming_the_frame():
    net = hmm_net(impossible=True)
    o = torch.tensor([[0, 1, 2, 0, 0, 1], [0, 1, 2, 3, 0, 1]])   # stream 1 collapses at frame 3
    with pytest.raises(msp.InferenceError, match="frame 3: .* stream 1"):
        msp.compile(net, particles=3000, proposal="bootstrap").run({"o": o})   # B P >= 4096: counting resampler


# 40 bootstrap particles lose the track on some clips (rightly warned); the test is about bits, not accuracy.
@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
# 2 x 3000: the counting resampler; 1 x 3000: one stream's block summaries at a contraction that goes to MKL
@pytest.mark.parametrize("streams, particles", [(1, 200), (3, 40), (2, 3000), (1, 3000)])
def test_online_steps_resume_from_pickles_with_the_bits_of_a_run(streams, particles):
    import pickle

    net, observations, _ = reaching_case(clips=streams)
    z = torch.stack([o["z"] for o in observations]) if streams > 1 else observations[0]["z"]
    smc = msp.compile(net, particles=particles, proposal="bootstrap", seed=5)
    assert isinstance(smc.engine, FusedEngine)
    whole = smc.run({"z": z})
    state = smc.init()
    for t in range(z.shape[-2]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"z": z[..., t, :]})))
        assert torch.equal(state.marginal("i"), whole.marginal("i")[..., t, :]), t
        assert torch.equal(state.mean("x").nan_to_num(), whole.mean("x")[..., t, :].nan_to_num()), t
    assert torch.equal(state.log_evidence if streams > 1 else state.log_evidence[0], whole.log_evidence)
    again = smc.step(state, {"z": z[..., 0, :]})
    assert torch.equal(again.log_weights, smc.step(state, {"z": z[..., 0, :]}).log_weights)   # the input state is kept


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("streams", [1, 3])
def test_distinct_ancestor_counts_are_those_of_the_steps_ancestors(streams):
    """``extras["distinct_ancestors"]`` of a run counts the different parents of each frame's ancestors, as read
    from ``init``/``step`` (the same bits): one stream copies them with NumPy, several with torch."""
    net, observations, _ = reaching_case(clips=streams)
    z = torch.stack([o["z"] for o in observations]) if streams > 1 else observations[0]["z"]
    smc = msp.compile(net, particles=200, proposal="bootstrap", seed=2)
    counts = smc.run({"z": z}).extras["distinct_ancestors"]
    state, expected = smc.init(), []
    for t in range(z.shape[-2]):
        state = smc.step(state, {"z": z[..., t, :]})
        expected.append([len(torch.unique(row)) for row in state.info.ancestors])
    expected = torch.tensor(expected).t()
    assert int(expected.min()) < 200   # some frame resampled
    assert torch.equal(counts, expected)


BLOCK_METHODS = {"rao_blackwell": {"rao_blackwellize": True}, "optimal_iid": {"proposal": "optimal", "qmc": False},
                 "optimal_sqmc": {"proposal": "optimal"}}


def block_tv(net, observations, node, particles, options, reference=False):
    engine = msp.exact(net)
    values = []
    for obs in observations:
        exact = engine.run(obs).marginal(node)
        for seed in SEEDS:
            smc = (msp.compile_reference if reference else msp.compile)(net, particles=particles, seed=seed, **options)
            values.append(float(0.5 * (smc.run(obs).marginal(node) - exact).abs().sum(-1).mean()))
    return values


@pytest.mark.parametrize("method", sorted(BLOCK_METHODS))
def test_block_kernels_match_the_per_node_engine(method):
    """The linear-Gaussian block on kernels (``fused_block.py``) is as close to exact as the per-node engine."""
    net, observations, node = reaching_case()
    assert isinstance(msp.compile(net, **BLOCK_METHODS[method]).engine, FusedEngine)
    planned = block_tv(net, observations, node, 300, BLOCK_METHODS[method])
    per_node = block_tv(net, observations, node, 300, BLOCK_METHODS[method], reference=True)
    ok, message = within_bound(planned, per_node)
    assert ok, message


def test_a_block_that_forgets_its_covariance_fails_the_same_check(monkeypatch):
    """Broken on purpose: the Rao-Blackwellised block drops the carried covariance (treats m as exact)."""
    from motorsim_ppl.inference.fused_block import GaussianBlock

    net, observations, node = reaching_case()
    per_node = block_tv(net, observations, node, 300, BLOCK_METHODS["rao_blackwell"], reference=True)
    matrices = GaussianBlock.matrices
    monkeypatch.setattr(GaussianBlock, "matrices", lambda self, cov, present, device: matrices(self, None, present,
                                                                                                 device))
    broken = block_tv(net, observations, node, 300, BLOCK_METHODS["rao_blackwell"])
    ok, message = within_bound(broken, per_node)
    assert not ok, message


@pytest.mark.parametrize("method", sorted(BLOCK_METHODS))
def test_block_kernels_resume_from_pickles_with_the_bits_of_a_run(method):
    import pickle

    net, observations, _ = reaching_case(clips=2)
    z = torch.stack([o["z"] for o in observations])
    z[1, 3, 0] = math.nan                                   # one coordinate missing in one stream
    smc = msp.compile(net, particles=64, seed=2, **BLOCK_METHODS[method])
    whole = smc.run({"z": z})
    state = smc.init(2)
    for t in range(z.shape[1]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"z": z[:, t]})))
        assert torch.equal(state.marginal("i"), whole.marginal("i")[:, t]), t
    assert torch.equal(state.log_evidence, whole.log_evidence)
    assert torch.isfinite(whole.log_evidence).all() and torch.isfinite(whole.cov("x")[:, 1:]).all()


def test_sqmc_optimal_runs_on_kernels_as_accurately_as_the_per_node_engine():
    """The default optimal proposal (SQMC) on planned kernels: as close to exact as the per-node SQMC."""
    net, observations, node = reaching_case()
    smc = msp.compile(net, proposal="optimal")
    assert isinstance(smc.engine, FusedEngine) and smc.engine.qmc and smc.engine.ess_threshold == 1.0
    planned = block_tv(net, observations, node, 300, {"proposal": "optimal"})
    per_node = block_tv(net, observations, node, 300, {"proposal": "optimal"}, reference=True)
    ok, message = within_bound(planned, per_node)
    assert ok, message
