"""Sequential quasi-Monte Carlo (``inference/qmc.py``): its pieces, its answers, and a test that can fail.

The point-set and curve tests are exact properties (nets, bijections, adjacency).
The filter tests compare with exact answers under the same Monte Carlo bounds as
the i.i.d. filter's tests; their power is shown by an off-by-one that moves
particles with the resampling coordinate.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.errors import ModelError
from motorsim_ppl.inference import qmc, smc
from motorsim_ppl.models import demonstrators, reaching

try:
    from .test_exact_discrete import REPLICATES, T_BOUND, _random_case, _smc_errors
    from .test_reaching import FAST_CLIPS, clip_set, exact_posterior, three_sigma_bound, total_variation
except ImportError:   # tests/ is not a package
    from test_exact_discrete import REPLICATES, T_BOUND, _random_case, _smc_errors
    from test_reaching import FAST_CLIPS, clip_set, exact_posterior, three_sigma_bound, total_variation


# -- the Hilbert curve ------------------------------------------------------------------------------

@pytest.mark.parametrize("dim, bits", [(1, 5), (2, 3), (2, 6), (3, 3), (4, 2)])
def test_hilbert_curve_is_a_bijection_through_neighbouring_cells(dim, bits):
    cells = torch.tensor(list(itertools.product(range(2 ** bits), repeat=dim)))
    index = qmc._hilbert_from_grid(cells, bits)
    assert sorted(index.tolist()) == list(range(2 ** (dim * bits)))
    path = cells[torch.argsort(index)]
    assert int((path[1:] - path[:-1]).abs().sum(-1).max()) == 1   # every step moves to an adjacent cell


@pytest.mark.parametrize("dim, bits", [(2, 9), (3, 6), (2, 12)])
def test_tabulated_curve_equals_the_direct_algorithm(dim, bits):
    cells = torch.randint(0, 2 ** bits, (3, 200, dim), generator=torch.Generator().manual_seed(dim))
    number = torch.zeros_like(cells[..., 0])
    for i in range(dim):
        number = (number << bits) | cells[..., i]
    if dim * bits <= qmc.TABLE_BITS:
        assert torch.equal(qmc._hilbert_table(dim, bits)[number], qmc._hilbert_from_grid(cells, bits))
    coords = cells.double()
    coords[:, 0], coords[:, 1] = 0.0, 2 ** bits - 1.0      # span the grid so the scaling is the identity
    expected = qmc._hilbert_from_grid(coords.long(), bits)
    assert torch.equal(qmc.hilbert_index(coords, bits), expected)


def test_hilbert_index_is_per_stream_and_scale_free():
    generator = torch.Generator().manual_seed(0)
    coords = torch.randn(3, 64, 2, generator=generator, dtype=torch.float64)
    moved = coords * torch.tensor([[[2.0, 0.5]], [[1e-6, 1e-6]], [[1e3, 7.0]]]) + 5.0
    assert torch.equal(qmc.hilbert_index(coords), qmc.hilbert_index(moved))
    constant = torch.zeros(1, 8, 2, dtype=torch.float64)   # no spread: every particle in one cell
    assert torch.equal(qmc.hilbert_index(constant), torch.zeros(1, 8, dtype=torch.int64))


def test_hilbert_order_sorts_labels_first_then_along_the_curve():
    generator = torch.Generator().manual_seed(1)
    labels = torch.randint(0, 4, (2, 50), generator=generator)
    coords = torch.rand(2, 50, 2, generator=generator, dtype=torch.float64)
    order = qmc.hilbert_order(labels, coords, 2, 50)
    sorted_labels = torch.gather(labels, 1, order)
    assert bool((sorted_labels[:, 1:] >= sorted_labels[:, :-1]).all())
    curve = torch.gather(qmc.hilbert_index(coords), 1, order)
    same = sorted_labels[:, 1:] == sorted_labels[:, :-1]
    assert bool((curve[:, 1:] >= curve[:, :-1])[same].all())
    assert torch.equal(qmc.hilbert_order(None, None, 2, 5), torch.arange(5).expand(2, 5))
    # A known bound on the labels (the planned engine's product of cardinalities) gives the same permutation.
    assert torch.equal(qmc.hilbert_order(labels, coords, 2, 50, finite=True, label_bound=4), order)



def _order_cases():
    """Random label/coordinate cases for the two Hilbert orders: dims 1-4, ties, a constant stream, many labels."""
    generator = torch.Generator().manual_seed(11)
    for dim, streams, num, cards in [(1, 1, 500, 5), (2, 1, 500, 5), (2, 3, 64, 4), (2, 2, 50, None),
                                     (3, 1, 500, 5), (3, 2, 40, 7), (4, 1, 300, 3), (2, 1, 2, 2), (2, 1, 1, 5),
                                     (2, 2, 100, 1 << 50), (1, 2, 30, None)]:
        coords = torch.randn(dim, streams, num, generator=generator).float()
        coords[..., num // 2:] = coords[..., :num - num // 2].clone()   # duplicated particles: ties on the curve
        if streams > 1:
            coords[:, 1] = 0.25                                        # a stream with no spread at all
        labels = None if cards is None else torch.randint(0, min(cards, 9), (streams, num), generator=generator)
        yield labels, coords, cards


def test_the_array_hilbert_order_is_the_tensor_one():
    """``hilbert_order_array`` (NumPy, the planned engine's single stream) gives ``hilbert_order``'s permutation."""
    for labels, coords, cards in _order_cases():
        streams, num = coords.shape[1:]
        expected = qmc.hilbert_order(labels, coords.permute(1, 2, 0), streams, num, finite=True, label_bound=cards)
        array = qmc.hilbert_order_array(None if labels is None else labels.numpy(), coords.numpy(), cards)
        assert torch.equal(torch.from_numpy(array), expected), (coords.shape, cards)
        if labels is not None:
            unbounded = qmc.hilbert_order_array(labels.numpy(), coords.numpy())   # the bound read from the labels
            assert torch.equal(torch.from_numpy(unbounded), expected)



def test_the_packed_array_order_rounds_and_ties_as_the_tensor_one():
    """Edges of ``qmc.PackedOrder``'s grid: coordinates spanning [0, 1] whose x (2^b - 1) is exactly a half
    (rounded to even by both), the extremes, duplicates, and a stream with no spread."""
    generator = torch.Generator().manual_seed(12)
    for num, cards in [(500, 5), (64, None), (1000, 3), (3, 2)]:
        top = (1 << qmc._default_bits(num, 2)) - 1
        halves = (torch.arange(top, dtype=torch.float64) + 0.5) / top
        halves = halves[halves * top == torch.arange(top) + 0.5]                  # those that land on the half
        lattice = halves[torch.randint(0, len(halves), (2, 3, num), generator=generator)]
        lattice[:, :, :2] = torch.tensor([0.0, 1.0])                              # the extremes: span exactly 1
        lattice[:, 1] = lattice[:, 0].flip(-1)
        lattice[:, 2] = -3.5                                                      # no spread
        labels = None if cards is None else torch.randint(0, cards, (3, num), generator=generator)
        expected = qmc.hilbert_order(labels, lattice.permute(1, 2, 0), 3, num, finite=True, label_bound=cards)
        array = qmc.hilbert_order_array(None if labels is None else labels.numpy(), lattice.numpy(), cards)
        assert len(halves) > top // 4 and qmc._packed_order(num, 2, 3) is not None
        assert torch.equal(torch.from_numpy(array), expected), (num, cards)


@pytest.mark.parametrize("num", [1, 2, 7, 64, 500, 1000])
def test_the_first_coordinates_order_read_off_the_shift_is_their_sort(num):
    """``first_coordinate_order`` (no sort) lists ``shifted_points``' row 0 in rising order, with its values."""
    generator = torch.Generator().manual_seed(num)
    shift = qmc.digital_shift(6, 3, generator)                                # (3, 6, 1): six streams' shifts
    rows = qmc.shifted_points(shift, num)[0].numpy()                          # (6, P)
    rank, scaled, bits = qmc.first_coordinate_order(shift[0, :, 0].numpy(), num, 3)
    for stream in range(6):
        assert np.array_equal(rank[stream], np.argsort(rows[stream], kind="stable"))
        assert np.array_equal(scaled[stream] * 2.0 ** -bits, rows[stream, rank[stream]])
        assert qmc.row_shift(rows[stream])[0] == int(shift[0, stream, 0])


def test_stream_points_drawn_ahead_are_the_frames_own_draws():
    """``StreamPoints`` drawing 5 frames at once gives the bits of one ``coordinate_points`` per frame and leaves
    the generator where those five draws leave it; a frame's needles are its sorted first coordinates."""
    one, ahead = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    points = qmc.StreamPoints(500, 3)
    for frame in range(7):   # frames 0-4 from one draw of five, then 5 and 6 one at a time
        points.draw(ahead, 5 - frame if frame < 5 else 1)
        expected = qmc.coordinate_points(1, 500, 3, one)
        assert np.array_equal(points.normal_rows, torch.special.ndtri(expected[1:, 0]).numpy()), frame
        first = expected[0, 0].numpy()
        assert np.array_equal(points.rank, np.argsort(first)), frame
        assert np.array_equal(points.scaled * 2.0 ** -points.bits, first[points.rank]), frame
    assert torch.equal(one.get_state(), ahead.get_state())


def test_coordinate_points_are_the_rqmc_uniforms_coordinate_major():
    for streams, num, dim in [(1, 500, 3), (4, 64, 2), (2, 7, 5)]:
        expected = qmc.rqmc_uniforms(streams, num, dim, torch.Generator().manual_seed(num))
        points = qmc.coordinate_points(streams, num, dim, torch.Generator().manual_seed(num))
        assert points.shape == (dim, streams, num) and points.is_contiguous()
        assert torch.equal(points.permute(1, 2, 0), expected)


# -- the randomised point sets ----------------------------------------------------------------------

def test_shifted_sobol_points_keep_the_net_property():
    """Every elementary box of volume 1/64 holds exactly one of 64 points, in the first two coordinates."""
    points = qmc.rqmc_uniforms(5, 64, 3, torch.Generator().manual_seed(2))
    assert bool(((points > 0) & (points < 1)).all())
    for a in range(7):
        cells = torch.floor(points[..., 0] * 2 ** a) * 2 ** (6 - a) + torch.floor(points[..., 1] * 2 ** (6 - a))
        counts = torch.stack([torch.bincount(c.long(), minlength=64) for c in cells])
        assert bool((counts == 1).all()), a


def test_each_point_is_uniform_and_streams_are_independent():
    points = qmc.rqmc_uniforms(4000, 8, 2, torch.Generator().manual_seed(3))
    # one point across 4,000 independent shifts: mean 1/2, sd sqrt(1/12/4000) = 0.0046
    assert float((points[:, 5].mean(0) - 0.5).abs().max()) < 4 * math.sqrt(1 / 12 / 4000)
    assert not torch.equal(points[0], points[1])
    sorted_first = qmc.sorted_points(3, 100, 2, torch.Generator().manual_seed(4))[..., 0]
    assert bool((sorted_first[:, 1:] >= sorted_first[:, :-1]).all())


def test_after_sorting_each_offsprings_move_coordinates_stay_uniform_and_apart_from_its_ancestor():
    """Rank ``n`` after the sort: its move coordinates are uniform and uncorrelated with its resampling coordinate."""
    streams = 4000
    points = qmc.sorted_points(streams, 50, 3, torch.Generator().manual_seed(5))
    sd_mean, sd_corr = math.sqrt(1 / 12 / streams), 1 / math.sqrt(streams)
    for rank in (0, 17, 49):
        row = points[:, rank]
        assert float((row[:, 1:].mean(0) - 0.5).abs().max()) < 4 * sd_mean
        assert float((row[:, 1:].var(0) - 1 / 12).abs().max()) < 4 * math.sqrt((1 / 80 - 1 / 144) / streams)
        corr = torch.corrcoef(row.T)[0, 1:]
        assert float(corr.abs().max()) < 4 * sd_corr


# -- the filter ---------------------------------------------------------------------------------------

@pytest.mark.stat
def test_sqmc_is_unbiased_against_the_oracle():
    """Random discrete DBNs: every filtering cell within 6 Monte Carlo standard errors of brute force."""
    spec, net, observations = _random_case(4, frames=6)
    t_max, mean_tv, log_errors, log_t = _smc_errors(net, spec, observations, 2000, REPLICATES, seed=1, qmc=True)
    assert t_max < T_BOUND and log_t < T_BOUND
    assert mean_tv < 0.03 and np.abs(log_errors).max() < 0.15


def optimal_tv(num_targets: int, particles: int, **options) -> torch.Tensor:
    """Per-clip TV of a fresh run (not ``test_reaching.smc_posterior``'s cache: a monkeypatched engine must run)."""
    targets, z, _ = clip_set(num_targets, FAST_CLIPS)
    smc_filter = msp.compile(reaching.build(targets), particles=particles, seed=0, proposal="optimal", **options)
    return total_variation(smc_filter.run({"z": z}).marginal("i"), exact_posterior(num_targets, FAST_CLIPS))


@pytest.mark.stat
def test_optimal_proposal_runs_as_sqmc_and_meets_issue_4_at_500():
    per_clip = optimal_tv(5, 500)
    print(f"optimal (SQMC) 500, 5 targets: mean TV {float(per_clip.mean()):.4f}")
    assert float(per_clip.mean()) <= three_sigma_bound(0.03, per_clip)


def _off_by_one(sorted_points):
    """The bug ``points[..., :-1]`` for ``points[..., 1:]``: the move reuses the resampling coordinate."""
    def broken(streams, num, dim, generator=None):
        points = sorted_points(streams, num, dim, generator).clone()
        points[..., 1] = points[..., 0]
        return points
    return broken


def _coordinate_off_by_one(coordinate_points):
    """The same bug in the planned engine's coordinate-major points: the first move row is the resampling row."""
    def broken(streams, num, dim, generator=None):
        points = coordinate_points(streams, num, dim, generator).clone()
        points[1] = points[0]
        return points
    return broken


def _break_points(monkeypatch):
    """Both engines' points: the per-node engine sorts them (``sorted_points``), the planned one does not."""
    monkeypatch.setattr(smc.qmc, "sorted_points", _off_by_one(qmc.sorted_points))
    monkeypatch.setattr(smc.qmc, "coordinate_points", _coordinate_off_by_one(qmc.coordinate_points))


@pytest.mark.stat
def test_the_reaching_check_catches_a_move_tied_to_the_ancestor(monkeypatch):
    _break_points(monkeypatch)
    per_clip = optimal_tv(5, 500)
    assert float(per_clip.mean()) > three_sigma_bound(0.03, per_clip)


def test_sqmc_is_reproducible_and_resumes_from_a_pickled_state():
    import pickle

    targets = demonstrators.layout(5)
    z = demonstrators.human_reach(targets, 2, seed=5).z
    smc_filter = msp.compile(reaching.build(targets), particles=200, seed=7, proposal="optimal")
    assert smc_filter.engine.qmc
    whole = smc_filter.run({"z": z}).marginal("i")
    assert torch.equal(whole, smc_filter.run({"z": z}).marginal("i"))
    state = smc_filter.init()
    for t in range(10):
        state = smc_filter.step(state, {"z": z[t]})
    state = pickle.loads(pickle.dumps(state))
    for t in range(10, z.shape[0]):
        state = smc_filter.step(state, {"z": z[t]})
    assert torch.equal(state.marginal("i"), whole[-1])
    other = msp.compile(reaching.build(targets), particles=200, seed=8, proposal="optimal").run({"z": z})
    assert not torch.equal(other.marginal("i"), whole)



@pytest.mark.parametrize("targets", [5, 1])
def test_one_streams_array_path_gives_the_bits_of_the_tensor_path(monkeypatch, targets):
    """The planned engine's single-stream SQMC in NumPy (``fused_resampling.ARRAY_PATH``) against the same
    steps in torch: every marginal, mean and the evidence bit for bit, missing frames included (no resampling
    there, the order alone)."""
    from motorsim_ppl.inference import fused_resampling

    net = reaching.build(demonstrators.layout(targets))
    z = demonstrators.human_reach(demonstrators.layout(targets), 0, seed=3).z.clone()
    z[6:9] = float("nan")
    results = {}
    for array in (True, False):
        monkeypatch.setattr(fused_resampling, "ARRAY_PATH", array)
        results[array] = msp.compile(net, particles=300, seed=4, proposal="optimal").run({"z": z})
    assert torch.equal(results[True].marginal("i"), results[False].marginal("i"))
    assert torch.equal(results[True].mean("x"), results[False].mean("x"))
    assert torch.equal(results[True].log_evidence, results[False].log_evidence)


def test_sqmc_survives_missing_frames_without_nan():
    targets = demonstrators.layout(5)
    z = demonstrators.human_reach(targets, 1, seed=6).z.clone()
    z[5:15] = float("nan")
    z[-3:] = float("nan")
    result = msp.compile(reaching.build(targets), particles=300, proposal="optimal").run({"z": z})
    marginal = result.marginal("i")
    assert not bool(torch.isnan(marginal).any())
    assert torch.allclose(marginal.sum(-1), torch.ones(z.shape[0], dtype=marginal.dtype))
    assert torch.equal(marginal[5], marginal[14])   # no evidence, no resampling: the answer stands still


def test_qmc_defaults_and_refusals():
    net = reaching.build(demonstrators.layout(2))
    assert msp.compile(net, proposal="optimal").engine.qmc
    assert msp.compile(net, proposal="optimal").engine.ess_threshold == 1.0
    assert not msp.compile(net, proposal="optimal", qmc=False).engine.qmc
    assert msp.compile(net, proposal="optimal", qmc=False).engine.ess_threshold == 0.5
    assert not msp.compile(net, proposal="optimal", resampling="stratified").engine.qmc
    assert not msp.compile(net, rao_blackwellize=True).engine.qmc   # Rao-Blackwellised: resamples rarely, no QMC
    assert msp.compile(net).method == "exact_bank"                   # the default here: nothing to sample
    assert msp.compile(net, qmc=True).engine.qmc
    with pytest.raises(ModelError, match="resampling"):
        msp.compile(net, proposal="optimal", qmc=True, resampling="multinomial")
    with pytest.raises(ModelError, match="preserve"):
        msp.compile(net, proposal="optimal", qmc=True, preserve="i")
    assert msp.compile(net, proposal="bootstrap", backend="fused", qmc=True).engine.qmc   # "fused": a no-op alias


@pytest.mark.stat
@pytest.mark.parametrize("dim", [1, 3])
def test_sqmc_in_other_dimensions(dim):
    """The Hilbert order in 1 and 3 dims: reaching on a line and in space, issue 4's bound at 1,000 particles."""
    targets = np.random.default_rng(dim).normal(size=(4, dim)) * 0.3
    net = reaching.build(targets)
    z = torch.as_tensor(msp.simulate(net, 30, seed=dim)["z"])
    exact = msp.exact(net).run({"z": z}).marginal("i")
    result = msp.compile(net, particles=1000, proposal="optimal").run({"z": z})
    assert float(0.5 * (result.marginal("i") - exact).abs().sum(-1).mean()) < 0.015


def test_reaching_start_must_match_the_targets_dimension():
    assert reaching.build(np.zeros((2, 3))).nodes["x"] is not None          # default start: the 3-d origin
    with pytest.raises(ModelError, match=r"x0 has shape \(2,\) but the targets are 3-d"):
        reaching.build(np.zeros((2, 3)), x0=(1.0, 2.0))


def seed_averaging(seeds: int = 16, particles: int = 500):
    """``(mean single-run TV, TV of the seed-averaged posterior)`` of the optimal proposal, 5 targets, 10 clips."""
    targets, z, _ = clip_set(5, FAST_CLIPS)
    exact = exact_posterior(5, FAST_CLIPS)
    net = reaching.build(targets)
    runs = torch.stack([msp.compile(net, particles=particles, seed=seed, proposal="optimal").run({"z": z})
                        .marginal("i") for seed in range(seeds)])
    single = float(total_variation(runs, exact).mean())
    averaged = float(total_variation(runs.mean(0), exact).mean())
    return single, averaged


@pytest.mark.stat
def test_sqmc_error_is_noise_not_bias():
    """Averaging 16 independent runs shrinks pure Monte Carlo error about 4-fold; a bias would stay.

    Measured: single runs 0.0136, the 16-run average 0.0033 (0.0034 expected of noise alone).
    Asserting a 2-fold shrink leaves room for the noise in both figures.
    """
    single, averaged = seed_averaging()
    print(f"SQMC: single-run TV {single:.4f}, 16-seed average {averaged:.4f}")
    assert averaged < 0.5 * single


@pytest.mark.stat
def test_the_bias_check_catches_a_move_tied_to_the_ancestor(monkeypatch):
    _break_points(monkeypatch)
    single, averaged = seed_averaging(seeds=4)
    assert averaged > 0.5 * single
