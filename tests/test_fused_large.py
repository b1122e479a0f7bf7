"""The planned-kernel engine's large-batch paths (issue 13: 1,000 streams x 500 particles).

From ``fused_buffers.LARGE`` values per ``(B, P)`` array on, the engine normalises, reweights,
counts distinct parents and applies a shared Gaussian block in workspaces kept from frame to
frame, and draws its normals in L2-sized chunks. These tests hold those paths to the plain
ones they replace: the same bits for the bootstrap but where the large path rounds its own way
(``ROUNDED``), float64 round-off for the Rao-Blackwellised block (its products regrouped), and
``run`` against pickled ``init``/``step`` bit for bit on each.
"""
from __future__ import annotations

import math
import pickle

import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.inference import fused_buffers
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.fused_state import distinct_parents
from motorsim_ppl.models import demonstrators, reaching

STREAMS, PARTICLES, FRAMES = 2, 33_000, 12   # 66,000 values per (B, P) array: past LARGE
METHODS = {"bootstrap": {"proposal": "bootstrap"}, "rao_blackwell": {"rao_blackwellize": True},
           "optimal_iid": {"proposal": "optimal", "qmc": False}}


# Summaries the large path rounds its own way: the weights are 2^((log_w - m) log2 e) / S (one exponential, as exp2,
# where the plain path takes exp(log_w - m) for S and exp(log_w - m - log S) for the weights), the marginals' sums
# of w + 2 are added in 8 partial sums per label, and the sum of squares is a squared 2-norm. Measured at
# 2 x 33,000 (seed 3): marginal 1.3e-9 absolute (the rounding of 33,000 additions at ~2 n_k; 5.7e-9
# Rao-Blackwellised), ESS 1.1e-13 relative (2.7e-13), log-evidence 1.2e-16 relative; the moments and the counts of
# parents are the same bits (float32 moments absorb the weights' last bits).
ROUNDED = {"marginal": dict(rtol=0.0, atol=1e-8), "ess": dict(rtol=1e-12, atol=0.0),
           "log_evidence": dict(rtol=1e-14, atol=0.0)}


def clips():
    targets = demonstrators.layout(5)
    z = torch.stack([demonstrators.human_reach(targets, g, frames=FRAMES, seed=g).z for g in (1, 3)])
    z[:, 4] = math.nan           # a frame without evidence: predict, do not resample
    z[1, 7, 0] = math.nan        # one coordinate missing in one stream
    return reaching.build(targets), z


def summary(result):
    return {"marginal": result.marginal("i"), "mean": result.mean("x"), "cov": result.cov("x"),
            "log_evidence": result.log_evidence, "ess": result.ess_trace,
            "distinct": result.extras["distinct_ancestors"]}


def plain_paths(monkeypatch):
    monkeypatch.setattr(fused_buffers, "LARGE", 1 << 62)
    monkeypatch.setattr(fused_buffers, "DRAW_CHUNK", 1 << 62)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_large_paths_agree_with_the_plain_ones(method, monkeypatch):
    net, z = clips()
    smc = msp.compile(net, particles=PARTICLES, seed=3, **METHODS[method])
    assert isinstance(smc.engine, FusedEngine) and fused_buffers.is_large(STREAMS * PARTICLES)
    large = summary(smc.run({"z": z}))
    plain_paths(monkeypatch)
    plain = summary(smc.run({"z": z}))
    assert int(plain["distinct"].min()) < PARTICLES        # some frame resampled: the counts were exercised
    for name, value in large.items():
        if name in ROUNDED:
            torch.testing.assert_close(value.nan_to_num(), plain[name].nan_to_num(), **ROUNDED[name], msg=name)
        elif method == "rao_blackwell" and value.is_floating_point():   # regrouped float64 products
            torch.testing.assert_close(value.nan_to_num(), plain[name].nan_to_num(), rtol=1e-9, atol=1e-11,
                                       msg=name)
        else:
            assert torch.equal(value.nan_to_num(), plain[name].nan_to_num()), name


@pytest.mark.parametrize("method", sorted(METHODS))
def test_large_steps_resume_from_pickles_with_the_bits_of_a_run(method):
    net, z = clips()
    z = z[:, :6]
    smc = msp.compile(net, particles=PARTICLES, seed=4, **METHODS[method])
    whole = smc.run({"z": z})
    state = smc.init(STREAMS)
    for t in range(z.shape[1]):
        state = pickle.loads(pickle.dumps(smc.step(state, {"z": z[:, t]})))
        assert torch.equal(state.marginal("i"), whole.marginal("i")[:, t]), t
        assert torch.equal(state.mean("x").nan_to_num(), whole.mean("x")[:, t].nan_to_num()), t
    assert torch.equal(state.log_evidence, whole.log_evidence)


def test_chunked_normals_are_the_bits_of_one_call():
    """``Buffers.draw`` splits a large noise buffer into calls of ``DRAW_CHUNK`` normals: the same values."""
    one, chunked = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    size = 4 * fused_buffers.DRAW_CHUNK + 48
    whole = torch.empty(size).normal_(generator=one)
    parts = torch.empty(size)
    for chunk in parts.split(fused_buffers.DRAW_CHUNK):
        chunk.normal_(generator=chunked)
    assert torch.equal(whole, parts)


def resampled(buffers, weights, flagged, seed):
    """One resampling of ``buffers`` on ``weights``: (ancestors, log-weights after it, count of parents)."""
    log_weights = torch.log(weights)
    every = bool(flagged.all())
    ancestors = buffers.resample(log_weights, weights, flagged, every, torch.Generator().manual_seed(seed))
    count = buffers.distinct_sorted(ancestors) if buffers.large else distinct_parents(ancestors)
    return ancestors.clone(), log_weights, count.clone()


@pytest.mark.parametrize("deficit", [0.0, 1e-3])
@pytest.mark.parametrize("flags", [(True, True, True), (True, False, True)])
def test_large_resampler_agrees_with_the_plain_one(deficit, flags, monkeypatch):
    """The large resampler's shortcuts (streams that keep their particles written row by row, the clamp at the top
    skipped where no ancestor reaches ``P``, the count of parents read off the offspring histogram) give the plain
    path's ancestors, log-weights and counts. Weights summing to ``1 - deficit`` < 1 put ancestors past ``P - 1``
    (the clamp's case) in every stream; a stream flagged False keeps its particles."""
    streams, num = 3, 30_000
    generator = torch.Generator().manual_seed(5)
    weights = torch.softmax(2.0 * torch.randn(streams, num, dtype=torch.float64, generator=generator), -1)
    weights[1, ::7] = 0.0   # particles without offspring in a row, as resampled weights often have
    weights = weights / weights.sum(-1, keepdim=True) * (1.0 - deficit)
    flagged = torch.tensor(flags)
    smc = msp.compile(reaching.build(demonstrators.layout(5)), particles=num, proposal="bootstrap")
    large = fused_buffers.Buffers(smc.engine.program, streams, num)
    assert large.large
    fast = resampled(large, weights, flagged, seed=2)
    plain_paths(monkeypatch)
    plain = resampled(fused_buffers.Buffers(smc.engine.program, streams, num), weights, flagged, seed=2)
    assert (large.counted is None) == (deficit > 0)   # each way of counting parents is exercised
    for name, a, b in zip(("ancestors", "log_weights", "distinct"), fast, plain):
        assert torch.equal(a, b), name
    if deficit:
        assert int(fast[0].max()) == num - 1 and bool((fast[0] == num - 1).sum() > 1)   # the clamp did act


@pytest.mark.parametrize("method", sorted(METHODS) + ["optimal_sqmc", "novelty"])
def test_a_large_run_on_kept_buffers_has_the_bits_of_a_fresh_one(method):
    """Runs up to ``REUSED_BUFFERS_MAX`` particles hand their buffers to the next run (``take_buffers``): a second run,
    on the reset buffers of the first, gives the bits of a first run on new ones."""
    net, z = clips()
    extra = {"optimal_sqmc": {"proposal": "optimal"},
             "novelty": {"rao_blackwellize": True, "novelty": msp.inference.KLNovelty()}}
    options = extra.get(method) or METHODS[method]
    smc = msp.compile(net, particles=PARTICLES, seed=5, **options)
    first = summary(smc.run({"z": z}))
    kept = smc.engine.spare_buffers
    assert kept is not None and kept[1].large   # the run left its (large) buffers for the next one
    again = summary(smc.run({"z": z}))
    assert smc.engine.spare_buffers[1] is kept[1]
    for name, value in first.items():
        assert torch.equal(value.nan_to_num(), again[name].nan_to_num()), name
