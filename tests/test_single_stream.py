"""One stream on the CPU: the planned engine's NumPy steps (issue 13, the default path's single-stream speed).

A single CPU stream runs parts of every frame in NumPy on views of the same buffers: the Gaussian
block and its draw (``fused_block.apply_block_array``, ``Resampling.move_array``), the systematic
counting resampler, the SQMC inverse CDF in the points' order, the Hilbert order by one packed sort,
and the result's assembly (``Slabs.read``). The batched statistical tests (``test_reaching``,
``test_qmc``) run their clips as the streams of one run, where none of these applies; here every clip is
a run of its own, and each method's per-clip errors are held to the exact Kalman-bank posterior.
"""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.inference import fused, fused_resampling
from motorsim_ppl.models import reaching

try:
    from .test_reaching import FAST_CLIPS, clip_set, exact_posterior, three_sigma_bound, total_variation
except ImportError:   # run from the tests directory
    from test_reaching import FAST_CLIPS, clip_set, exact_posterior, three_sigma_bound, total_variation

METHODS = {"bootstrap": {"proposal": "bootstrap"}, "optimal": {"proposal": "optimal"},
           "optimal_iid": {"proposal": "optimal", "qmc": False}, "rao_blackwell": {"rao_blackwellize": True}}
T_BOUND = 4.0


def single_runs(method: str, particles: int = 500, seed: int = 0) -> tuple[torch.Tensor, np.ndarray]:
    """Goal marginals ``(B, T, K)`` of one run per clip (one stream each) and the clips' true goals ``(B,)``."""
    targets, z, goals = clip_set(5, FAST_CLIPS)
    smc = msp.compile(reaching.build(targets), particles=particles, seed=seed, **METHODS[method])
    assert isinstance(smc.engine, fused.FusedEngine)
    return torch.stack([smc.run({"z": z[c]}).marginal("i") for c in range(z.shape[0])]), goals


def goal_errors(posterior: torch.Tensor, goals: np.ndarray) -> torch.Tensor:
    """Per clip, the frame-averaged error of the true goal's probability against the exact posterior ``(B,)``."""
    exact = exact_posterior(5, FAST_CLIPS)
    rows = torch.arange(posterior.shape[0])
    return (posterior - exact)[rows, :, torch.as_tensor(goals)].mean(-1)


def t_statistic(errors: torch.Tensor) -> float:
    return float(errors.mean() / (errors.std() / math.sqrt(errors.numel())))


def test_one_cpu_stream_takes_the_numpy_steps(monkeypatch):
    """The block runs ``apply_block_array`` on every frame of a one-stream run, and never on a batched one."""
    calls = []
    original = fused.apply_block_array
    monkeypatch.setattr(fused, "apply_block_array", lambda *args: calls.append(1) or original(*args))
    targets, z, _ = clip_set(5, 2)
    for method in ("optimal", "rao_blackwell"):
        smc = msp.compile(reaching.build(targets), particles=100, seed=0, **METHODS[method])
        calls.clear()
        smc.run({"z": z[0]})
        assert len(calls) == z.shape[1], method
        calls.clear()
        smc.run({"z": z})
        assert not calls, method


# Bounds on the mean per-clip TV at 500 particles of one-stream runs (measured on these 10 clips: 0.222
# bootstrap, 0.0156 SQMC, 0.0279 i.i.d., 0.0002 Rao-Blackwellised): the batched tests' where they exist
# (test_qmc's issue-4 0.03 for SQMC, test_reaching's 0.015 for Rao-Blackwellisation), 0.04 for the i.i.d.
# optimal proposal (no batched bound at 500; 1.4x the measured figure), none for the bootstrap filter, which
# loses the goal on some clips at 500 particles (its errors' t-test remains).
TV_TARGETS = {"bootstrap": None, "optimal": 0.03, "optimal_iid": 0.04, "rao_blackwell": 0.015}


@pytest.mark.stat
@pytest.mark.parametrize("method", list(METHODS))
def test_one_stream_runs_match_the_exact_posterior(method):
    """Per-clip errors of the true goal's probability have mean zero within 4 standard errors (10 clips, one
    run each), and the mean TV meets the method's bound."""
    posterior, goals = single_runs(method)
    errors = goal_errors(posterior, goals)
    per_clip = total_variation(posterior, exact_posterior(5, FAST_CLIPS))
    print(f"{method} one stream, 500: t {t_statistic(errors):.2f}, mean TV {float(per_clip.mean()):.4f}")
    assert abs(t_statistic(errors)) < T_BOUND
    if TV_TARGETS[method] is not None:
        assert float(per_clip.mean()) <= three_sigma_bound(TV_TARGETS[method], per_clip)



def _move_tied_to_the_ancestor(fill):
    """The bug of ``test_qmc._off_by_one`` in ``qmc.StreamPoints``: each point's first move normal is
    ``Phi^-1`` of its own resampling coordinate (the one that picked its ancestor)."""
    def broken(self, generator, frames):
        fill(self, generator, frames)
        first = np.empty((frames, self.num))
        np.put_along_axis(first, self.ranks, self.all_scaled * 2.0 ** -self.bits, axis=1)
        self.all_normals[:, 0] = torch.special.ndtri(torch.from_numpy(first)).numpy()
    return broken


@pytest.mark.stat
def test_the_one_stream_check_catches_a_move_tied_to_the_ancestor(monkeypatch):
    """The power of ``test_one_stream_runs_match_the_exact_posterior["optimal"]`` on the one-stream SQMC points
    (``qmc.StreamPoints``, drawn frames ahead): with the move tied to the ancestor its bounds fail."""
    from motorsim_ppl.inference import qmc

    monkeypatch.setattr(qmc.StreamPoints, "fill", _move_tied_to_the_ancestor(qmc.StreamPoints.fill))
    posterior, goals = single_runs("optimal")
    errors = goal_errors(posterior, goals)
    per_clip = total_variation(posterior, exact_posterior(5, FAST_CLIPS))
    print(f"optimal one stream, move tied to the ancestor: t {t_statistic(errors):.2f}, "
          f"mean TV {float(per_clip.mean()):.4f}")
    assert abs(t_statistic(errors)) >= T_BOUND or float(per_clip.mean()) > three_sigma_bound(0.03, per_clip)


@pytest.mark.stat
@pytest.mark.parametrize("method", ["optimal", "rao_blackwell"])
def test_the_numpy_block_agrees_with_the_tensor_block(monkeypatch, method):
    """``ARRAY_BLOCK`` off (the torch block) and on (NumPy) give the same posteriors to round-off on these clips:
    their per-clip TVs to the exact answer agree within a tenth of the method's bound."""
    runs = {}
    for array in (True, False):
        monkeypatch.setattr(fused_resampling, "ARRAY_BLOCK", array)
        runs[array] = total_variation(single_runs(method)[0], exact_posterior(5, FAST_CLIPS))
    assert float((runs[True] - runs[False]).abs().max()) < 0.1 * TV_TARGETS[method]


@pytest.mark.parametrize("method", list(METHODS))
def test_one_stream_steps_resume_from_pickles_with_the_bits_of_a_run(method):
    targets, z, _ = clip_set(5, 1)
    smc = msp.compile(reaching.build(targets), particles=200, seed=3, **METHODS[method])
    whole = smc.run({"z": z[0]})
    state = smc.init()
    for t in range(z.shape[1]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"z": z[0, t]})))
        assert torch.equal(state.marginal("i"), whole.marginal("i")[t]), (method, t)
        assert torch.equal(state.mean("x").nan_to_num(), whole.mean("x")[t].nan_to_num()), (method, t)
    assert torch.equal(state.log_evidence[0], whole.log_evidence), method


@pytest.mark.parametrize("method", ["bootstrap", "optimal"])
def test_one_stream_counts_distinct_parents_as_the_steps_ancestors_show(method):
    """A one-stream run counts each resampled frame's distinct parents as it draws them; the same counts as the
    online steps' ancestors give (``P`` where a frame did not resample)."""
    targets, z, _ = clip_set(5, 1)
    smc = msp.compile(reaching.build(targets), particles=200, seed=3, **METHODS[method])
    counts = smc.run({"z": z[0]}).extras["distinct_ancestors"][0]
    state, expected = smc.init(), []
    for t in range(z.shape[1]):
        state = smc.step(state, {"z": z[0, t]})
        expected.append(int(torch.unique(state.info["ancestors"][0]).numel()))
    assert counts.tolist() == expected
    assert min(expected) < 200   # some frame resampled


@pytest.mark.parametrize("method", list(METHODS))
def test_one_stream_reads_its_frames_as_arrays_with_the_bits_of_the_tensor_views(monkeypatch, method):
    """A one-stream run reads each frame's observations as NumPy views (``FrameData.arrays``: the Gaussian density's
    ``of_array``, the NumPy block) and never makes the tensor views; without the arrays (every kernel on the
    tensor views) the run gives the same bits."""
    from motorsim_ppl.inference import fused_state

    targets, z, _ = clip_set(5, 1)
    smc = msp.compile(reaching.build(targets), particles=200, seed=3, **METHODS[method])
    made = []
    original = fused_state.FrameColumns.values_at
    monkeypatch.setattr(fused_state.FrameColumns, "values_at", lambda self, t: made.append(t) or original(self, t))
    with_arrays = smc.run({"z": z[0]})
    assert not made, method   # no frame asked for the tensor views
    monkeypatch.setattr(fused_state, "NUMPY_DTYPES", ())   # no arrays: the tensor views, frame by frame
    with_views = smc.run({"z": z[0]})
    assert len(made) == z.shape[1]
    assert torch.equal(with_arrays.marginal("i"), with_views.marginal("i")), method
    assert torch.equal(with_arrays.mean("x"), with_views.mean("x")), method
    assert torch.equal(with_arrays.log_evidence, with_views.log_evidence), method


@pytest.mark.parametrize("stay", [None, 0.9])
def test_one_stream_frames_give_the_bits_of_advance(monkeypatch, stay):
    """A one-stream bootstrap run takes ``fused_one_stream.OneStreamFrames`` (its decisions made once per run) and
    gives the bits of the same run through ``FusedEngine.advance``: every field, on a full clip, one with missing
    frames and coordinates, and one longer than the summary history (flushed on the way). ``stay``: the goal
    redrawn each frame (``Sticky``: the discrete buffer swaps too)."""
    from motorsim_ppl.inference import fused_one_stream

    targets, z, _ = clip_set(5, 1)
    holed = z[0].clone()
    holed[5:9] = math.nan
    holed[12, 0] = math.nan
    smc = msp.compile(reaching.build(targets, stay=stay), particles=200, seed=3, proposal="bootstrap")
    taken = []
    original = fused_one_stream.OneStreamFrames.run
    monkeypatch.setattr(fused_one_stream.OneStreamFrames, "run", lambda *a: taken.append(1) or original(*a))

    def runs(history_max):
        monkeypatch.setattr(fused, "HISTORY_MAX", history_max)
        return [smc.run({"z": clip}) for clip in (z[0], holed)]

    planned = runs(fused.HISTORY_MAX) + runs(7 * 200)
    assert len(taken) == 4
    monkeypatch.setattr(fused_one_stream, "applies", lambda *args: False)
    by_advance = runs(fused.HISTORY_MAX) + runs(7 * 200)
    assert len(taken) == 4
    for one, other in zip(planned, by_advance):
        for field in ("marginals", "means", "covs", "active"):
            for name, value in getattr(one, field).items():
                assert torch.equal(value.nan_to_num(), getattr(other, field)[name].nan_to_num()), (field, name)
        for field in ("log_evidence_increments", "ess_trace", "resampled_trace"):
            assert torch.equal(getattr(one, field), getattr(other, field)), field
        assert torch.equal(one.extras["distinct_ancestors"], other.extras["distinct_ancestors"])
        assert bool(one.resampled_trace.any())
