"""The SMC engine: determinism, resume, batching, missing data, collapse, bad observations."""
import math
import pickle
import warnings

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.models import demonstrators, reaching

# Each method's options; {} is the default, the exact bank on this model (nothing sampled).
METHODS = [{"proposal": "bootstrap"}, {"proposal": "optimal"}, {"rao_blackwellize": True}, {}]
METHOD_IDS = ["bootstrap", "optimal", "rao_blackwell", "default"]


@pytest.fixture
def clip(targets):
    return demonstrators.human_reach(targets, 2, seed=3)


@pytest.mark.parametrize("proposal", METHODS, ids=METHOD_IDS)
def test_same_seed_same_bits_other_seed_differs(targets, clip, proposal):
    net = reaching.build(targets)
    first = msp.compile(net, particles=200, **proposal, seed=7).run(clip.observations)
    again = msp.compile(net, particles=200, **proposal, seed=7).run(clip.observations)
    other = msp.compile(net, particles=200, **proposal, seed=8).run(clip.observations)
    assert torch.equal(first.marginal("i"), again.marginal("i"))
    assert torch.equal(first.log_evidence, again.log_evidence)
    if first.method == "exact_bank":     # exact: the seed changes nothing
        assert torch.equal(first.mean("x"), other.mean("x"))
    else:
        assert not torch.equal(first.mean("x"), other.mean("x"))


@pytest.mark.parametrize("proposal", METHODS, ids=METHOD_IDS)
def test_pickled_state_resumes_bit_identically(targets, clip, proposal):
    smc = msp.compile(reaching.build(targets), particles=200, **proposal, seed=1)
    whole = smc.run(clip.observations)
    state = smc.init()
    for t in range(15):
        state = smc.step(state, {"z": clip.z[t]})
    state = pickle.loads(pickle.dumps(state))
    for t in range(15, clip.z.shape[0]):
        state = smc.step(state, {"z": clip.z[t]})
        assert torch.equal(state.marginal("i"), whole.marginal("i")[t])
    assert torch.equal(state.log_evidence[0], whole.log_evidence)


def test_step_does_not_mutate_its_input(hmm):
    smc = msp.compile(hmm, particles=100, seed=0)
    state = smc.step(smc.init(), {"o": torch.tensor(1)})
    a = smc.step(state, {"o": torch.tensor(0)})
    b = smc.step(state, {"o": torch.tensor(0)})
    assert torch.equal(a.marginal("h"), b.marginal("h"))


def test_batched_streams_match_lone_streams_in_distribution(targets):
    """Each stream of a batch is its own filter: same law as running it alone."""
    net = reaching.build(targets)
    clip = demonstrators.human_reach(targets, 1, seed=11)
    repeats = 64
    with warnings.catch_warnings():
        # 128 bootstrap filters at 100 particles on a human reach: a few lose the track for some frames
        # (DegeneracyWarning, rightly); the law of the estimates is compared with those runs included.
        warnings.simplefilter("ignore", msp.DegeneracyWarning)
        batch = msp.compile(net, particles=100, proposal="bootstrap", seed=0).run(
            {"z": clip.z.expand(repeats, -1, -1)})
        lone = torch.stack([
            msp.compile(net, particles=100, proposal="bootstrap", seed=s).run(clip.observations).log_evidence
            for s in range(1, repeats + 1)])
    # Two-sample z-test on the log-evidence estimates (independent runs either way).
    a, b = batch.log_evidence, lone
    z = (a.mean() - b.mean()) / torch.sqrt(a.var() / repeats + b.var() / repeats)
    assert abs(float(z)) < 4.0
    assert len({float(v) for v in a}) == repeats, "streams of a batch must not share randomness"


@pytest.mark.parametrize("proposal", METHODS, ids=METHOD_IDS)
def test_missing_frames_add_exactly_zero(targets, clip, proposal):
    z = clip.z.clone()
    z[4:12] = float("nan")
    result = msp.compile(reaching.build(targets), particles=200, **proposal, seed=0).run({"z": z})
    assert torch.all(result.log_evidence_increments[0, 4:12] == 0)
    assert not torch.isnan(result.marginal("i")).any()
    assert not torch.isnan(result.mean("x")[1:]).any()


@pytest.mark.parametrize("proposal", METHODS, ids=METHOD_IDS)
def test_all_missing_stream_returns_the_prior(targets, proposal):
    prior = np.array([0.1, 0.2, 0.3, 0.25, 0.15])
    net = reaching.build(targets, action_prior=prior)
    z = torch.full((12, 2), float("nan"))
    result = msp.compile(net, particles=500, **proposal, seed=0).run({"z": z})
    # Stratified allocation makes the slice-0 marginal exactly the prior.
    assert torch.allclose(result.marginal("i"), torch.tensor(prior).expand(12, -1), atol=1e-12)
    assert float(result.log_evidence) == 0.0


def test_discrete_missing_observations(hmm):
    o = torch.tensor([-1, -1, -1, -1])
    num = 3000
    result = msp.compile(hmm, particles=num, seed=0).run({"o": o})
    # Frame 0 is allocated exactly; later frames are predictions sampled from the
    # (doubly stochastic) transition, whose marginal stays uniform: 5 sigma.
    assert torch.allclose(result.marginal("h")[0], torch.full((3,), 1 / 3, dtype=torch.float64), atol=1e-12)
    sigma = math.sqrt((1 / 3) * (2 / 3) / num)
    assert torch.all((result.marginal("h") - 1 / 3).abs() < 5 * sigma)
    assert torch.all(result.log_evidence_increments == 0)


def zero_probability_net():
    net = msp.DBN("zero")
    net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("o", msp.Discrete(3), cpd=cpd.Table([[0.5, 0.5, 0.0], [0.2, 0.8, 0.0]], given=["h"]), observed=True)
    return net


def test_impossible_observation_raises_naming_the_frame():
    with pytest.raises(msp.InferenceError, match="frame 2"):
        msp.compile(zero_probability_net(), particles=50, seed=0).run({"o": torch.tensor([0, 1, 2, 0])})


def test_impossible_observation_can_continue_with_minus_inf():
    result = msp.compile(zero_probability_net(), particles=50, seed=0, on_collapse="continue").run(
        {"o": torch.tensor([0, 1, 2, 0])})
    assert float(result.log_evidence) == -math.inf
    assert not torch.isnan(result.marginal("h")).any()
    assert torch.allclose(result.marginal("h").sum(-1), torch.ones(4, dtype=torch.float64))


def test_zero_probabilities_stay_exact():
    net = msp.DBN("zeros")
    net.node("h", msp.Discrete(3), init=cpd.Table([0.5, 0.5, 0.0]), cpd=cpd.Table(
        [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.9, 0.1]] * 3, given=["h"]), observed=True)
    result = msp.compile(net, particles=1000, seed=0, allocation="prior").run({"o": torch.zeros(6, dtype=torch.long)})
    assert torch.all(result.marginal("h")[:, 2] == 0.0)


BAD_OBSERVATIONS = [
    ({"z": torch.zeros(5, 3)}, ["'z'", "(T, 2)"]),
    ({"z": torch.zeros(5, 2), "w": torch.zeros(5)}, ["'w'", "not an observed node"]),
    ({}, ["'z'", "no observations"]),
    ({"z": torch.zeros(2, 5, 2, 1)}, ["'z'", "(B, T, 2)"]),
    ({"z": torch.tensor([[0.0, math.inf]] * 3)}, ["'z'", "infinite"]),
    ({"z": "hello"}, ["'z'", "not numeric"]),
    ({"z": torch.zeros(5, 2, dtype=torch.bool)}, ["'z'", "dtype torch.bool"]),
    ({"z": torch.zeros(5, 2, dtype=torch.complex64)}, ["'z'", "dtype torch.complex64"]),
]


@pytest.mark.parametrize("observations, fragments", BAD_OBSERVATIONS)
def test_bad_observations_name_the_node(targets, observations, fragments):
    smc = msp.compile(reaching.build(targets), particles=10, seed=0)
    with pytest.raises(msp.ModelError) as info:
        smc.run(observations)
    for fragment in fragments:
        assert fragment in str(info.value)


@pytest.mark.parametrize("value, fragment",
                         [(torch.tensor([0, 3]), "outside 0..1"), (torch.tensor([0.5, 1.0]), "integers")])
def test_bad_discrete_observations(hmm, value, fragment):
    with pytest.raises(msp.ModelError, match=fragment):
        msp.compile(hmm, particles=10, seed=0).run({"o": value})


def test_online_frame_shape_is_checked(targets):
    smc = msp.compile(reaching.build(targets), particles=10, seed=0)
    with pytest.raises(msp.ModelError, match="'z'.*\\(2,\\) or \\(B, 2\\)"):
        smc.step(smc.init(), {"z": torch.zeros(3)})


def test_inference_layer_does_not_import_graph():
    import ast
    import pathlib

    root = pathlib.Path(msp.__file__).parent / "inference"
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                module = ("." * node.level) + (node.module or "")
                assert not module.startswith("..graph") and "motorsim_ppl.graph" not in module, path.name
            elif isinstance(node, ast.Import):
                assert all("motorsim_ppl.graph" not in alias.name for alias in node.names), path.name
