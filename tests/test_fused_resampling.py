"""The planned engine's resampler (``fused_resampling.Resampling`` of ``Buffers``) draws the systematic offspring law.

Systematic resampling (grid ``v_j = (j + U) / P`` on the weights' CDF) gives particle ``k``
either ``floor(P w_k)`` or ``floor(P w_k) + 1`` offspring, the second with probability
``f_k = P w_k - floor(P w_k)``: mean ``P w_k``, variance ``f_k (1 - f_k)`` (Douc, Cappé &
Moulines 2005), far below multinomial's ``P w_k (1 - w_k)``. Over ``R`` draws with a fixed
seed each particle's mean count must lie within 5 standard errors ``sqrt(f_k (1 - f_k) / R)``
of ``P w_k``, and the summed empirical variance within 5 of its standard errors of
``sum_k f_k (1 - f_k)`` (the errors summed, as if the counts were perfectly correlated: a
conservative bound). Both code paths run: the binary search (one stream, 500 particles)
and the O(P) counting (3 streams x 2,000 particles, above ``COUNTING_MIN_SIZE``).

Power: an off-by-one stratum in the uniform offsets and multinomial draws fail the same
checks (``test_broken_resamplers_are_caught``).
"""
from __future__ import annotations

import math

import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.inference.fused_buffers import Buffers
from motorsim_ppl.inference.resampling import COUNTING_MIN_SIZE
from motorsim_ppl.models import demonstrators, reaching

REPEATS = 3000
K_SIGMA = 5.0
SHAPES = [(1, 500), (3, 2000)]   # the search path, then the counting path


def planned_buffers(streams: int, num_particles: int) -> Buffers:
    smc = msp.compile(reaching.build(demonstrators.layout(5)), particles=num_particles, proposal="bootstrap")
    return Buffers(smc.engine.program, streams, num_particles)


def test_weights(streams: int, num_particles: int) -> torch.Tensor:
    """Uneven weights ``(B, P)``: a few particles worth tens of offspring, most worth a fraction, some zero."""
    generator = torch.Generator().manual_seed(11)
    log_weights = 2.0 * torch.randn(streams, num_particles, dtype=torch.float64, generator=generator)
    log_weights[:, 3::17] = -math.inf
    return torch.softmax(log_weights, -1)


test_weights.__test__ = False   # a helper, not a test


def offspring_counts(buffers: Buffers, weights: torch.Tensor, repeats: int, ancestors_fn=None) -> torch.Tensor:
    """Offspring counts ``(R, B, P)`` float64 of ``repeats`` draws of the planned resampler on fixed ``weights``."""
    ancestors_fn = ancestors_fn or Buffers.ancestors_of
    generator = torch.Generator().manual_seed(0)
    counts = torch.zeros(repeats, *weights.shape, dtype=torch.float64)
    ones = torch.ones(weights.shape, dtype=torch.float64)
    for r in range(repeats):
        ancestors = ancestors_fn(buffers, weights, generator)
        counts[r].scatter_add_(1, ancestors, ones)
    return counts


def systematic_law_violations(counts: torch.Tensor, weights: torch.Tensor) -> list[str]:
    """What in ``counts`` contradicts the systematic law on ``weights`` (empty when nothing does)."""
    repeats, num = counts.shape[0], weights.shape[-1]
    expected = num * weights
    fraction = expected - torch.floor(expected)
    variance = fraction * (1 - fraction)
    problems = []
    if not torch.all(counts.sum(-1) == num):
        problems.append("counts do not sum to P")
    low, high = torch.floor(expected - 1e-9), torch.ceil(expected + 1e-9)
    if not torch.all((counts >= low) & (counts <= high)):
        problems.append("a count outside {floor(P w), ceil(P w)}")
    error = (counts.mean(0) - expected).abs()
    z = error / torch.sqrt(variance / repeats).clamp_min(1e-12)
    if not torch.all(error <= K_SIGMA * torch.sqrt(variance / repeats) + 1e-9):
        problems.append(f"mean count off P w by up to {float(z.max()):.1f} standard errors")
    # Var of a Bernoulli(f) sample variance: (mu_4 - sigma^4) / R, mu_4 = f (1 - f) (1 - 3 f + 3 f^2).
    fourth = variance * (1 - 3 * fraction + 3 * fraction ** 2)
    spread = torch.sqrt((fourth - variance ** 2).clamp_min(0.0) / repeats).sum(-1)
    summed = counts.var(0).sum(-1)
    if not torch.all((summed - variance.sum(-1)).abs() <= K_SIGMA * spread + 1e-9):
        problems.append(f"summed variance {summed.tolist()} vs systematic {variance.sum(-1).tolist()}")
    return problems


@pytest.mark.stat
@pytest.mark.parametrize("streams, num_particles", SHAPES)
def test_planned_resampler_has_the_systematic_offspring_law(streams, num_particles):
    buffers, weights = planned_buffers(streams, num_particles), test_weights(streams, num_particles)
    assert (streams * num_particles >= COUNTING_MIN_SIZE) == (streams > 1)   # both paths are exercised
    counts = offspring_counts(buffers, weights, REPEATS)
    assert systematic_law_violations(counts, weights) == []
    assert torch.all(counts[:, weights == 0] == 0), "a zero-weight particle was resampled"


def off_by_one_stratum(buffers, weights, generator):
    """The grid ``(j + 1 + U) / P``: each offset one stratum too high (the last stratum falls off the CDF)."""
    streams, num = weights.shape
    offsets = torch.rand(streams, 1, dtype=torch.float64, generator=generator)
    grid = (torch.arange(num, dtype=torch.float64) + 1 + offsets) / num
    return torch.searchsorted(torch.cumsum(weights, 1), grid, right=True).clamp_max_(num - 1)


def multinomial_draws(buffers, weights, generator):
    """Independent draws: unbiased, with multinomial variance."""
    return torch.multinomial(weights, weights.shape[1], replacement=True, generator=generator)


@pytest.mark.stat
@pytest.mark.parametrize("broken", [off_by_one_stratum, multinomial_draws])
def test_broken_resamplers_are_caught(broken):
    """Power: the same checks reject a resampler with an off-by-one offset and one with multinomial draws."""
    buffers, weights = planned_buffers(1, 500), test_weights(1, 500)
    assert systematic_law_violations(offspring_counts(buffers, weights, REPEATS, broken), weights) != []


def test_resampling_moves_the_goal_with_the_state_and_only_in_flagged_streams():
    """The carried real rows and the goal row take the same ancestors; unflagged streams keep theirs."""
    streams, num = 3, 50
    buffers = planned_buffers(streams, num)
    index = torch.arange(num, dtype=torch.float64).expand(streams, num)
    real_rows, discrete_rows = buffers.program.carried_rows
    buffers.real[0, :real_rows] = index.to(buffers.real.dtype)
    buffers.discrete[0, :discrete_rows] = index.long()
    weights = test_weights(streams, num)
    log_weights = torch.log(weights)
    flagged = torch.tensor([True, False, True])
    ancestors = buffers.resample(log_weights, weights, flagged, False, torch.Generator().manual_seed(3)).clone()
    assert torch.equal(ancestors[1], torch.arange(num))
    assert not torch.equal(ancestors[0], torch.arange(num))
    real, discrete = buffers.real[buffers.index[0], :real_rows], buffers.discrete[buffers.index[1], :discrete_rows]
    assert torch.equal(real, ancestors.to(real.dtype).expand_as(real))
    assert torch.equal(discrete, ancestors.expand_as(discrete))
    assert torch.all(log_weights[flagged] == -math.log(num))
    assert torch.equal(log_weights[1], torch.log(weights[1]))


def test_single_stream_normalisation_is_logsumexp_and_log_softmax_in_place_is_safe():
    """The one-stream path (``log_softmax`` in place, ``log Z`` from its peak) against ``logsumexp`` on a copy."""
    buffers = planned_buffers(1, 500)
    generator = torch.Generator().manual_seed(4)
    for spread in (0.0, 1.0, 30.0, 300.0):
        log_weights = spread * torch.randn(1, 500, dtype=torch.float64, generator=generator) - 7.0
        reference = log_weights.clone()
        log_normaliser, weights = buffers.normalise(log_weights)
        expected = torch.logsumexp(reference, 1)
        assert abs(log_normaliser - float(expected)) <= 1e-13 * max(1.0, abs(float(expected)))
        assert torch.equal(log_weights, torch.log_softmax(reference, 1))   # in place = out of place
        assert torch.allclose(weights, torch.exp(reference - expected), rtol=1e-12, atol=0)
    collapsed = torch.full((1, 500), -math.inf, dtype=torch.float64)
    assert not math.isfinite(buffers.normalise(collapsed)[0])
