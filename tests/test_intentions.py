"""The intention hierarchy (models/intentions.py): structure, tables, exact bank, SMC against it, the demo."""
import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.graph.layers import Layer, stack
from motorsim_ppl.models import demonstrators, intentions

SEQUENCES = {"pour": [0, 2], "drink": [0, 1], "give": [1, 3], "store": [2, 0]}
LINE = np.array([[0.3], [-0.3], [0.0]])                       # 1-D targets: small, fast Kalman blocks
LINE_SEQUENCES = {"a": [0, 1], "b": [0, 2], "c": [1]}
FAST = dict(segment_duration=0.4, duration_cv=0.3)            # 10-frame segments


@pytest.fixture
def four():
    return demonstrators.layout(4)


def test_top_level_names_marginal_shapes_and_mapping_order(four):
    net = intentions.build(four, SEQUENCES)
    assert sorted(net.nodes) == ["d", "i", "j", "s", "u", "x", "z"]
    assert intentions.intention_names(net) == tuple(SEQUENCES)
    clip = demonstrators.sequence_reach(four, [1, 3], frames=8, seed=0)
    result = msp.compile(net, particles=64, seed=0).run(clip.observations)
    assert tuple(result.marginal("j").shape) == (8, 4)
    assert tuple(result.marginal("s").shape) == (8, 2)
    assert tuple(result.marginal("i").shape) == (8, 4)
    assert msp.compile(net, particles=8).method == "rao_blackwell"


def test_namespaced_and_hazard_variants(four):
    net = intentions.build(four, SEQUENCES, namespaced=True, progress="hazard")
    assert sorted(net.nodes) == ["intent.i", "intent.j", "intent.s", "reach.u", "reach.x", "reach.z"]
    assert [str(p) for p in net.parents("reach.u")] == ["reach.x[t-1]", "intent.i"]
    assert msp.compile(net, particles=8).method == "rao_blackwell"


def test_mapping_order_is_the_order_of_j():
    """Reversing the mapping reverses the columns of the (exact) intention posterior."""
    forward = intentions.build(LINE, LINE_SEQUENCES, **FAST)
    backward = intentions.build(LINE, dict(reversed(list(LINE_SEQUENCES.items()))), **FAST)
    clip = msp.simulate(forward, 16, seed=2, clamp={"j": 0})
    one = intentions.SwitchTimeBank(forward, 16).run({"z": clip["z"]}).marginal("j")
    other = intentions.SwitchTimeBank(backward, 16).run({"z": clip["z"]}).marginal("j")
    assert torch.allclose(one, other.flip(-1), atol=1e-9)


def test_tables_are_deterministic_actions_and_absorbing_ends():
    layer = intentions.IntentionLayer({"a": [0, 2, 1], "b": [1]}, num_actions=3)
    actions = layer.action_table()
    assert actions.shape == (2, 3, 3) and (actions.sum(-1) == 1).all()
    assert actions[0].argmax(-1).tolist() == [0, 2, 1] and actions[1].argmax(-1).tolist() == [1, 1, 1]
    advance = layer._advance_table(layer.hazards())                 # (L, N, J, L)
    assert np.allclose(advance.sum(-1), 1)
    assert (advance[2, :, 0, 2] == 1).all() and (advance[0, :, 1, 0] == 1).all()   # last step absorbs
    counter = intentions.counter_table(4, 2)
    assert counter[2, 1, 0].argmax() == 0 and counter[2, 1, 1].argmax() == 3 and counter[3, 0, 0].argmax() == 3


def test_duration_hazards_imply_the_requested_mean():
    hazards = intentions.duration_hazards(30.0, 0.3)
    horizon = np.minimum(np.arange(1, 2000), len(hazards)) - 1
    h = hazards[horizon]
    pmf = h * np.concatenate([[1.0], np.cumprod(1 - h)[:-1]])
    assert abs(pmf.sum() - 1) < 1e-9
    # Discretisation on whole slices shifts the mean by under a slice.
    assert abs((pmf * np.arange(1, 2000)).sum() - 30.0) < 1.0
    assert (intentions.duration_hazards(30.0, 0.3, floor=0.02) >= 0.02).all()


@pytest.mark.stat
@pytest.mark.parametrize("progress", ["duration", "hazard"])
def test_switch_prior_is_the_law_of_the_progress_chain(progress):
    """The bank's p(tau | j) against 4000 ancestral samples of the DBN's own progress chain.

    Per bin: |frequency - p| <= 4 binomial standard errors + 1e-3 (31 bins, fixed seed).
    """
    layer = intentions.IntentionLayer({"a": [0, 1]}, num_actions=2, progress=progress, **FAST)
    frames, streams = 30, 4000
    sample = msp.simulate(stack(layer), frames, streams=streams, seed=1)
    advanced = sample["intent.s"] == 1
    switch = torch.where(advanced.any(1), advanced.long().argmax(1), torch.tensor(frames)).numpy()
    frequency = np.bincount(switch, minlength=frames + 1) / streams
    expected = intentions.SwitchTimeLayer(layer, frames).switch_prior()[0]
    assert abs(expected.sum() - 1) < 1e-12
    assert (np.abs(frequency - expected) <= 4 * np.sqrt(expected * (1 - expected) / streams) + 1e-3).all()


def _within_bound(estimates, truth):
    """Mean over streams within 4 standard errors of the streams' spread, plus 0.01 for the O(1/P) bias."""
    bound = 4 * estimates.std(0, ddof=1) / np.sqrt(estimates.shape[0]) + 0.01
    return bool((np.abs(estimates.mean(0) - truth) <= bound).all())


@pytest.mark.stat
def test_smc_matches_the_exact_switch_time_bank():
    """8 independent filters of 200 particles against the exact bank, on p(j) and p(s).

    A bank for a different progress model (segments twice as long) fails the same check.
    """
    net = intentions.build(LINE, LINE_SEQUENCES, **FAST)
    frames = 22
    clip = msp.simulate(net, frames, seed=4, clamp={"j": 1})
    exact = intentions.SwitchTimeBank(net, frames).run({"z": clip["z"]})
    result = msp.compile(net, particles=200, seed=3).run({"z": clip["z"].expand(8, -1, -1)})
    for name in ("j", "s"):
        assert _within_bound(result.marginal(name).numpy(), exact.marginal(name).numpy()), name
    slower = intentions.build(LINE, LINE_SEQUENCES, segment_duration=0.8, duration_cv=0.3)
    wrong = intentions.SwitchTimeBank(slower, frames).run({"z": clip["z"]})
    assert not _within_bound(result.marginal("s").numpy(), wrong.marginal("s").numpy())


def test_switch_time_bank_agrees_with_the_independent_imm_filter():
    """Against msp.exact(approximate=True), the IMM filter over the joint modes (j, s, i) of the hazard model.

    The IMM is approximate (it merges the Gaussians entering each mode); on this
    model its merge error measured under 1e-3, so 0.01 separates it from a real
    discrepancy: the bank of a model with twice-longer segments is off by 0.25.
    """
    net = intentions.build(LINE, LINE_SEQUENCES, progress="hazard", **FAST)
    clip = msp.simulate(net, 22, seed=1, clamp={"j": 1})
    imm = msp.exact(net, approximate=True).run({"z": clip["z"]})
    bank = intentions.SwitchTimeBank(net, 22).run({"z": clip["z"]})
    for name in ("j", "s", "i"):
        assert (imm.marginal(name) - bank.marginal(name)).abs().max() < 0.01, name
    assert abs(float(imm.log_evidence - bank.log_evidence)) < 0.01
    slower = intentions.build(LINE, LINE_SEQUENCES, progress="hazard", segment_duration=0.8, duration_cv=0.3)
    wrong = intentions.SwitchTimeBank(slower, 22).run({"z": clip["z"]})
    assert (imm.marginal("s") - wrong.marginal("s")).abs().max() > 0.05


def test_exact_refuses_the_changing_progress_and_says_why(four):
    with pytest.raises(msp.ModelError, match="'s' changes over time"):
        msp.exact(intentions.build(four, SEQUENCES))


def test_reached_progress_depends_on_the_hand_and_falls_back_to_optimal(four):
    net = intentions.build(four, SEQUENCES, progress="reached")
    assert [str(p) for p in net.parents("s")] == ["s[t-1]", "j", "x[t-1]"]
    smc = msp.compile(net, particles=32, seed=0)
    assert smc.method == "optimal"
    clip = demonstrators.sequence_reach(four, [0, 2], frames=6, seed=1)
    assert tuple(smc.run(clip.observations).marginal("j").shape) == (6, 4)
    with pytest.raises(msp.ModelError, match="progress='reached'"):
        intentions.SwitchTimeBank(net, 10)


@pytest.mark.parametrize("call, match", [
    (lambda t: intentions.build(t, {"a": [0, 7]}), "sequence 'a' names target"),
    (lambda t: intentions.build(t, {}), "non-empty mapping"),
    (lambda t: intentions.build(t, {"a": []}), "sequence 'a' is empty"),
    (lambda t: intentions.build(t, SEQUENCES, sigma_x=1.0), "unknown parameter"),
    (lambda t: intentions.build(t, SEQUENCES, progress="teleport"), "progress must be one of"),
    (lambda t: intentions.build(t, SEQUENCES, prior=[0.5, 0.5]), r"expected \(4,\)"),
    (lambda t: intentions.build(t, SEQUENCES, segment_duration=-1), "segment_duration"),
    (lambda t: intentions.SwitchTimeBank(intentions.build(t, {"a": [0, 1, 2]}), 10), "at most two steps"),
])
def test_bad_input_raises_model_error(four, call, match):
    with pytest.raises(msp.ModelError, match=match):
        call(four)


class Task(Layer):
    """A third layer on top: a static task that sets the prior of the intentions."""

    interface = "k"

    def declare(self, scope):
        scope.node("k", msp.Discrete(2), init=cpd.Table([0.25, 0.75]))


@pytest.mark.stat
def test_a_third_layer_on_top_sets_the_intention_prior():
    """p(j_0 | z_0) is the prior induced by the task (z_0 says nothing about j): 4 binomial sigmas."""
    given_task = np.array([[0.8, 0.1, 0.1], [0.1, 0.1, 0.8]])
    upper = intentions.IntentionLayer(LINE_SEQUENCES, num_actions=3, prior=given_task, **FAST)
    net = stack(Task("task"), upper, intentions.ReachingLayer(LINE, x0=(0.0,)), namespaces=["task", "", ""])
    assert [str(p) for p in net.parents("j", slice0=True)] == ["task.k"]
    particles = 2000
    result = msp.compile(net, particles=particles, seed=0).run({"z": torch.zeros(3, 1)})
    induced = np.array([0.25, 0.75]) @ given_task
    first = result.marginal("j")[0].numpy()
    assert (np.abs(first - induced) <= 4 * np.sqrt(induced * (1 - induced) / particles)).all()


def test_demo_writes_its_figure_and_summary(tmp_path):
    from motorsim_ppl.experiments import intentions_demo

    # The exact overlay (4 clips x 304 Kalman filters) is left out here to stay fast; it is drawn below.
    assert intentions_demo.run(tmp_path, particles=16, seed=0, exact=False) == 0
    assert (tmp_path / "intentions.png").stat().st_size > 10_000
    assert "decisions" in (tmp_path / "intentions.json").read_text()


def test_plot_intentions_draws_both_posteriors_with_the_exact_overlay(four):
    from motorsim_ppl.experiments import intentions_demo
    from motorsim_ppl.experiments.plots import new_figure

    clip = intentions_demo.make_clip(four, SEQUENCES, 2, seed=0)
    frames = clip.z.shape[0]
    j = np.tile([0.1, 0.1, 0.7, 0.1], (frames, 1))
    j[10:] = [0.02, 0.02, 0.94, 0.02]
    posteriors = {"j": j, "i": np.tile([0.1, 0.7, 0.1, 0.1], (frames, 1))}
    figure = new_figure()
    top, bottom = figure.subplots(2, 1)
    recognition = intentions_demo.plot_intentions(top, bottom, posteriors, clip, list(SEQUENCES), exact=posteriors)
    assert recognition.winner == 2 and recognition.frame == 14
    assert top.get_ylabel() == "p(intention j | z)" and bottom.get_ylabel() == "p(action i | z)"


def test_the_example_runs_with_tiny_arguments(capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "examples" / "intentions.py"
    spec = importlib.util.spec_from_file_location("example_intentions", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    assert example.main(["--particles", "32", "--intention", "give", "--situation"]) == 0
    printed = capsys.readouterr().out
    assert "decisions" in printed and "p(situation | z)" in printed and "'scene.c'" in printed


@pytest.mark.slow
@pytest.mark.stat
def test_acceptance_on_a_fresh_sample_of_demonstrations():
    """Issue 6's acceptance rules on 5 new demonstrations per intention (2000 particles).

    Measured on 100 clips (seed 0): 98% last decisions right, 98% of unique-first
    intentions decided before the first reach ends. Bounds here are loose for
    20 and 10 clips: at a true rate of 0.95, P(<= 15 of 20) ~ 3e-4 and
    P(<= 6 of 10) ~ 1e-4, so a pass/fail flip means a real regression.
    """
    from motorsim_ppl.experiments import intentions_demo

    report = intentions_demo.evaluate(particles=2000, clips_per_intention=5, seed=1, batch=10)
    assert report["method"] == "rao_blackwell"
    assert report["smc"]["last_correct"] >= 0.8
    assert report["smc"]["early_correct"] >= 0.7
