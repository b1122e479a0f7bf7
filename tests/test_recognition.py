"""The 0.7-for-5-frames rule: decisions, re-decisions, response times and bad input."""
import doctest

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.readout import recognition
from motorsim_ppl.readout.recognition import active_models, leaders


def rows(*spec):
    """Stack ``(row, repeat)`` pairs into a ``(T, K)`` posterior."""
    return np.concatenate([np.tile(np.asarray(row, dtype=float), (count, 1)) for row, count in spec])


def test_module_doctest():
    assert doctest.testmod(recognition, raise_on_error=False).failed == 0


def test_first_decision_frame_is_where_the_hold_completes():
    p = rows(([0.4, 0.3, 0.3], 3), ([0.1, 0.8, 0.1], 10))
    r = msp.recognize(p, threshold=0.7, hold=5)
    assert isinstance(r, msp.Recognition)
    assert (r.winner, r.frame) == (1, 7)          # leads at frames 3..7
    assert r.first.onset == 3 and r.last == r.first and not r.switched
    assert r.response_frames == 7 and r.response_ms == pytest.approx(280.0)
    assert r.leaders.tolist() == [-1] * 3 + [1] * 10


def test_strictly_above_threshold_and_fps():
    p = rows(([0.7, 0.3], 6), ([0.71, 0.29], 2))
    assert msp.recognize(p, hold=5).winner is None
    r = msp.recognize(p, hold=2, fps=50.0)
    assert r.frame == 7 and r.response_ms == pytest.approx(140.0)


def test_switch_gives_a_re_decision_and_dips_do_not():
    p = rows(([0.9, 0.1], 6), ([0.6, 0.4], 2), ([0.9, 0.1], 6), ([0.2, 0.8], 7))
    r = msp.recognize(p, hold=5)
    assert [(d.action, d.frame) for d in r.decisions] == [(0, 4), (1, 18)]
    assert r.winner == 0 and r.last.action == 1 and r.switched
    assert r.last.response_ms == pytest.approx(720.0)
    assert r.decision_at(3) is None and r.decision_at(10).action == 0 and r.decision_at(30).action == 1


def test_interrupted_run_restarts_the_count():
    p = rows(([0.9, 0.1], 4), ([0.5, 0.5], 1), ([0.9, 0.1], 4), ([0.9, 0.1], 1))
    assert msp.recognize(p, hold=5).frame == 9


def test_ties_at_the_top_have_no_leader():
    p = rows(([0.45, 0.45, 0.1], 8))
    assert leaders(p, threshold=0.4).tolist() == [-1] * 8
    assert msp.recognize(p, threshold=0.4, hold=2).winner is None
    # Below 0.5 two actions can pass the threshold: the larger one leads.
    q = rows(([0.5, 0.42, 0.08], 3))
    assert msp.recognize(q, threshold=0.4, hold=3).winner == 0


def test_nan_rows_are_undefined_frames():
    p = rows(([0.9, 0.1], 6))
    p[0] = np.nan                                  # a node absent in slice 0
    r = msp.recognize(p, hold=5)
    assert r.leaders[0] == -1 and r.frame == 5
    p[3, 1] = np.nan                               # a partial NaN row breaks the run too
    assert msp.recognize(p, hold=5).winner is None
    assert active_models(p).tolist() == [0, 2, 2, 1, 2, 2]


def test_hold_longer_than_clip_means_no_decision():
    r = msp.recognize(rows(([1.0, 0.0], 4)), hold=5)
    assert r.winner is None and r.frame is None and r.response_ms is None and r.last is None
    assert not r.decided and r.num_frames == 4


def test_torch_input_and_batches():
    p = torch.tensor(rows(([0.9, 0.1], 6)), dtype=torch.float32)
    single = msp.recognize(p)
    batch = msp.recognize(torch.stack([p, p.flip(-1)]))
    assert isinstance(batch, list) and len(batch) == 2
    assert (single.winner, batch[0].winner, batch[1].winner) == (0, 0, 1)
    assert batch[1].frame == single.frame == 4


def test_active_models_matches_smc_particle_counts():
    from motorsim_ppl.models import demonstrators, reaching

    targets = demonstrators.layout(5)
    clip = demonstrators.human_reach(targets, 2, seed=3)
    result = msp.compile(reaching.build(targets), particles=200, seed=0, proposal="bootstrap").run(clip.observations)
    counts = active_models(result.marginal("i"))
    assert counts.tolist() == result.active_models("i").tolist()


@pytest.mark.parametrize("kwargs, match", [
    (dict(threshold=1.0), "threshold"),
    (dict(threshold=-0.1), "threshold"),
    (dict(threshold=float("nan")), "threshold"),
    (dict(threshold=True), "threshold"),
    (dict(hold=0), "hold"),
    (dict(hold=2.5), "hold"),
    (dict(fps=0.0), "fps"),
])
def test_bad_rule_parameters(kwargs, match):
    with pytest.raises(msp.ModelError, match=match):
        msp.recognize(rows(([0.9, 0.1], 6)), **kwargs)


@pytest.mark.parametrize("posterior, match", [
    (np.ones(5) / 5, r"\(T, K\)"),
    (np.ones((2, 2, 2, 2)) / 2, r"\(T, K\)"),
    (np.ones((3, 0)), r"\(T, K\)"),
    (np.array([[1.5, -0.5]]), r"\[0, 1\]"),
    (np.array([[np.inf, 0.0]]), r"\[0, 1\]"),
    ("abc", "numeric"),
])
def test_bad_posteriors(posterior, match):
    with pytest.raises(msp.ModelError, match=match):
        msp.recognize(posterior)
