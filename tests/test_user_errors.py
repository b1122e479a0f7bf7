"""Issue 17's list of raw tracebacks and silent cases: each is now a ModelError (or a warning) naming the fix."""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch.distributions import Independent, Normal

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import novelty
from motorsim_ppl.models import reaching

TARGETS = np.array([[0.3, 0.3], [-0.3, 0.3]])


@pytest.mark.parametrize("frames", [0, -3, 2.5, True])
def test_simulate_needs_a_positive_frame_count(frames, hmm):
    with pytest.raises(msp.ModelError, match="frames must be a positive integer"):
        msp.simulate(hmm, frames=frames)


@pytest.mark.parametrize("clamp, words", [({"h": 7}, r"outside node 'h''s values 0..2"),
                                          ({"h": -1}, "outside"), ({"h": 1.5}, "not an integer")])
def test_simulate_clamp_outside_the_space(clamp, words, hmm):
    with pytest.raises(msp.ModelError, match=words):
        msp.simulate(hmm, 3, clamp=clamp)


def test_simulate_clamp_of_a_real_node_needs_its_dimension():
    with pytest.raises(msp.ModelError, match="Real\\(2\\), so give a vector of length 2"):
        msp.simulate(reaching.build(TARGETS), 3, clamp={"x": [0.1, 0.2, 0.3]})
    assert msp.simulate(reaching.build(TARGETS), 3, clamp={"i": 1})["i"].tolist() == [1, 1, 1]


def _spec_without(tmp_path, net, key):
    spec = net.to_spec()
    spec["nodes"][0].pop(key)
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    return path


def test_load_a_spec_whose_node_lacks_space(tmp_path, hmm):
    with pytest.raises(msp.ModelError, match=r"node 'h': no 'space'; give e.g."):
        msp.DBN.load(_spec_without(tmp_path, hmm, "space"))


def test_load_reports_missing_names_files_and_bad_json(tmp_path, hmm):
    with pytest.raises(msp.ModelError, match="node entry 0 has no 'name'"):
        msp.DBN.load(_spec_without(tmp_path, hmm, "name"))
    with pytest.raises(msp.ModelError, match="no such file"):
        msp.DBN.load(tmp_path / "absent.json")
    broken = tmp_path / "broken.json"
    broken.write_text('{"nodes": [')
    with pytest.raises(msp.ModelError, match="not valid JSON"):
        msp.DBN.load(broken)
    spec = hmm.to_spec()
    spec["nodes"][0]["space"] = {"type": "Discrete"}
    (tmp_path / "card.json").write_text(json.dumps(spec))
    with pytest.raises(msp.ModelError, match="a Discrete space needs 'card'"):
        msp.DBN.load(tmp_path / "card.json")
    assert sorted(msp.DBN.load(hmm.save(tmp_path / "fine.json")).nodes) == ["h", "o"]


def _fn_net(fn):
    net = msp.DBN("fn")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], [0.0], 1.0),
             cpd=cpd.Fn(fn, given=["x[t-1]"]))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(0.1, given=["x"]), observed=True)
    return net


@pytest.mark.parametrize("fn, words", [
    (lambda x: Independent(Normal(torch.zeros(5, 1), 1.0), 1), "batch shape \\(5,\\), which does not broadcast"),
    (lambda x: Normal(x, 1.0), "event shape \\(\\), expected \\(1,\\).*Independent\\(dist, 1\\)"),
    (lambda x: x, "Tensor, not a torch/Pyro distribution")])
def test_fn_returning_the_wrong_shape(fn, words):
    with pytest.raises(msp.ModelError, match="node 'x': its Fn returned .*" + words):
        msp.compile(_fn_net(fn), particles=10, proposal="bootstrap").run({"z": torch.zeros(4, 1)})


def test_fn_batched_correctly_runs():
    net = _fn_net(lambda x: Independent(Normal(0.9 * x, 0.1), 1))
    result = msp.compile(net, particles=50, proposal="bootstrap").run({"z": torch.zeros(4, 1)})
    assert tuple(result.mean("x").shape) == (4, 1)


def test_a_model_with_no_observed_node_says_what_to_declare():
    net = msp.DBN("prior-only")
    net.node("h", msp.Discrete(3), init=cpd.Table(np.full(3, 1 / 3)),
             cpd=cpd.Table(np.full((3, 3), 1 / 3), given=["h[t-1]"]))
    with pytest.raises(msp.ModelError, match="no observed node"):
        msp.compile(net, particles=10).run({})
    assert tuple(msp.simulate(net, 4)["h"].shape) == (4,)   # the prior itself is sampled with msp.simulate


@dataclass
class ForgetfulDetector(novelty.NoveltyDetector):
    """Returns memory=None (the mistake the issue reports)."""

    calibrated = {"bootstrap": 2.0}

    def score(self, belief, memory):
        return torch.zeros(belief.present.shape[0], dtype=torch.float64), None


@dataclass
class UncalibratedDetector(novelty.NoveltyDetector):
    """No calibrated table and no threshold: used to fire at the base class's placeholder 1.0."""

    def score(self, belief, memory):
        return torch.full((belief.present.shape[0],), 1.5, dtype=torch.float64), dict(memory or {})


def _run_with(detector):
    smc = msp.compile(reaching.build(TARGETS), particles=50, proposal="bootstrap", novelty=detector)
    return smc.run({"z": torch.zeros(5, 2)})


def test_custom_detector_returning_no_memory():
    with pytest.raises(msp.ModelError, match="ForgetfulDetector.score returned memory=None; return a dict"):
        _run_with(ForgetfulDetector())


def test_custom_detector_without_calibration_or_threshold():
    with pytest.raises(msp.ModelError, match="UncalibratedDetector: no threshold given and no calibrated defaults"):
        _run_with(UncalibratedDetector())
    result = _run_with(UncalibratedDetector(threshold=2.0))   # an explicit threshold is honoured
    assert not bool(result.extras["novelty_fired"].any())


def test_filter_state_prints_in_one_line(hmm):
    smc = msp.compile(hmm, particles=5000, seed=0)
    state = smc.step(smc.init(), {"o": torch.tensor(1)})
    text = repr(state)
    assert len(text) < 200 and "\n" not in text and "particles=5000" in text and "t=1" in text
    assert "(t=0" in str(smc.init())


def test_method_is_honest_for_discrete_optimal_and_user_proposals(hmm):
    assert msp.compile(hmm, proposal="optimal").method == "bootstrap"   # no real block: nothing to be optimal on
    optimal, bootstrap = (msp.compile(hmm, particles=200, proposal=p, seed=3).run({"o": torch.tensor([0, 1, 1])})
                          for p in ("optimal", "bootstrap"))
    assert torch.equal(optimal.marginal("h"), bootstrap.marginal("h"))  # and it runs as the bootstrap filter

    def proposal(t, previous, frame, generator):
        return {}

    assert msp.compile(hmm, proposal=proposal).method != "bootstrap"
