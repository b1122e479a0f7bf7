"""Resampling schemes are unbiased: E[offspring_p] = P w_p (k-sigma over repeats)."""
import math

import pytest
import torch

from motorsim_ppl.inference import resampling

SCHEMES = sorted(resampling.SCHEMES)


def offspring(scheme, log_weights, repeats, seed=0):
    generator = torch.Generator().manual_seed(seed)
    batch = log_weights.expand(repeats, -1).contiguous()
    ancestors = resampling.SCHEMES[scheme](batch, generator)
    counts = torch.zeros_like(batch, dtype=torch.float64).scatter_add_(1, ancestors, torch.ones_like(batch))
    return counts


@pytest.mark.parametrize("scheme", SCHEMES)
def test_offspring_counts_are_unbiased(scheme):
    weights = torch.tensor([0.5, 0.25, 0.125, 0.0625, 0.03125, 0.03125, 0.0, 0.0], dtype=torch.float64)
    num, repeats = weights.numel(), 20000
    counts = offspring(scheme, torch.log(weights).unsqueeze(0), repeats)
    mean = counts.mean(0)
    # Multinomial variance P w (1 - w) bounds every scheme's; 5 sigma over 8 cells x 4 schemes.
    sigma = torch.sqrt(num * weights * (1 - weights) / repeats).clamp_min(1e-12)
    assert torch.all((mean - num * weights).abs() <= 5 * sigma + 1e-12), (scheme, mean, num * weights)
    assert torch.all(counts.sum(1) == num)
    assert torch.all(counts[:, weights == 0] == 0), "a zero-weight particle was resampled"


@pytest.mark.parametrize("scheme", SCHEMES)
def test_broken_scheme_is_caught(scheme):
    """Power: a scheme that ignores the weights fails the same bound."""
    weights = torch.tensor([0.7, 0.1, 0.1, 0.1], dtype=torch.float64)
    counts = offspring("multinomial", torch.zeros(1, 4, dtype=torch.float64), 20000)
    sigma = torch.sqrt(4 * weights * (1 - weights) / 20000)
    assert not torch.all((counts.mean(0) - 4 * weights).abs() <= 5 * sigma)


def test_low_variance_schemes_beat_multinomial():
    weights = torch.softmax(torch.randn(1, 50, generator=torch.Generator().manual_seed(1), dtype=torch.float64), -1)
    variances = {s: offspring(s, torch.log(weights), 4000).var(0).sum().item() for s in SCHEMES}
    for scheme in ("systematic", "stratified", "residual"):
        assert variances[scheme] < variances["multinomial"]


def test_cumulative_sum_round_off_is_safe():
    # Tiny weights whose float64 cumsum falls short of 1 must not index past the end.
    log_weights = torch.full((3, 100000), -math.log(100000), dtype=torch.float64)
    for scheme in SCHEMES:
        ancestors = resampling.SCHEMES[scheme](log_weights, torch.Generator().manual_seed(0))
        assert int(ancestors.max()) < 100000 and int(ancestors.min()) >= 0


def test_effective_sample_size():
    log_weights = torch.log(torch.tensor([[0.25, 0.25, 0.25, 0.25], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64))
    assert torch.allclose(resampling.effective_sample_size(log_weights), torch.tensor([4.0, 1.0], dtype=torch.float64))


def test_counting_systematic_equals_the_search_path():
    """The O(P) counting path must give exactly the ancestors of the CDF search."""
    generator = torch.Generator().manual_seed(5)
    for trial in range(30):
        batch, num = 8, 600
        logits = torch.randn(batch, num, generator=generator, dtype=torch.float64) * (trial % 5)
        logits[:, ::7] = -math.inf          # zeros
        logits[:, 10:20] = logits[:, 10:11]  # ties
        offset = torch.rand(batch, 1, generator=generator, dtype=torch.float64)
        counted = resampling._systematic_by_counting(logits, offset)
        grid = (torch.arange(num, dtype=torch.float64) + offset) / num
        searched = resampling.inverse_cdf(logits, grid)
        assert counted is not None and torch.equal(counted, searched)


def test_preserving_keeps_every_live_label_when_lifting_small_ones_overshoots():
    """Masses 0.76, 0.2387, 8e-4, 1.06e-4 over 200 particles: floors 152 + 47 + 0 + 0, lifted to 201 > P. Every label
    above the threshold keeps an offspring, and the offspring's weights still sum to each label's mass."""
    masses = torch.tensor([0.76, 0.2387, 8e-4, 1.06e-4], dtype=torch.float64)
    masses = masses / masses.sum()
    labels = torch.arange(4).repeat_interleave(50).unsqueeze(0)                 # 50 particles per label
    log_weights = torch.log(masses[labels] / 50)
    ancestors, new = resampling.preserving(log_weights, labels, 4, 1e-4, torch.Generator().manual_seed(0))
    kept = labels.gather(1, ancestors)
    assert set(kept[0].tolist()) == {0, 1, 2, 3}
    by_label = torch.zeros(1, 4, dtype=torch.float64).scatter_add_(1, kept, new.exp())
    torch.testing.assert_close(by_label[0], masses, rtol=1e-12, atol=0)
