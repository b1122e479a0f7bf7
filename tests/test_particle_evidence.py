"""res.log_evidence_by(name) from a particle filter: unbiased for p(z_0:t | i = v), -inf (never NaN) when lost."""
import math
import warnings

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.inference.particle_evidence import ParticleEvidence
from motorsim_ppl.models import demonstrators, reaching

RUNS = 100


def _estimates(net, z, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return torch.stack([msp.compile(net, particles=200, seed=seed, **options).run({"z": z}).log_evidence_by("i")
                            for seed in range(RUNS)])


def test_particle_estimate_matches_the_exact_bank_within_monte_carlo_error():
    net = reaching.build(demonstrators.layout(3), sigma_o=0.05)
    z = demonstrators.model_reach(net, 1, frames=10, seed=3).z.double()
    exact = msp.exact(net).run({"z": z}).log_evidence_by("i")                    # (T, K)
    for options in ({"rao_blackwellize": True}, {"rao_blackwellize": True, "allocation": "prior"},
                    {"proposal": "bootstrap"}):
        estimate = _estimates(net, z, **options)                                 # (runs, T, K)
        assert not bool(torch.isnan(estimate).any())
        # exp(estimate) is unbiased for p(z_0:t | i = v): its ratio to the exact value averages 1. A hypothesis
        # that loses its particles in some runs has a heavy-tailed ratio (rare large values carry the mean), so
        # the check takes the (frame, value) cells every run kept, with a log-spread small enough for the
        # sample standard error to mean something.
        sd = estimate.std(0)
        checked = torch.isfinite(estimate).all(0) & (sd < 0.5)
        assert int(checked.sum()) >= 20, int(checked.sum())
        ratio = torch.exp(estimate - exact)[:, checked]
        mean, error = ratio.mean(0), ratio.std(0) / math.sqrt(RUNS)
        spread = error > 1e-9
        assert float(((mean - 1).abs()[spread] / error[spread]).max()) < 4.5, options
        assert torch.allclose(mean[~spread], torch.ones_like(mean[~spread]), atol=1e-6), options
        # The log estimate sits within its Monte Carlo error of the truth (plus the Jensen bias, about sd^2 / 2).
        bias = (estimate.mean(0) - exact).abs()[checked]
        assert bool((bias <= 4 * sd[checked] / math.sqrt(RUNS) + sd[checked] ** 2 + 1e-6).all()), options


def test_a_value_that_lost_its_particles_reads_minus_inf_with_a_warning():
    net = reaching.build(demonstrators.layout(3))
    z = demonstrators.model_reach(net, 1, frames=20, seed=3).z.double()
    result = msp.compile(net, particles=200, seed=0, rao_blackwellize=True).run({"z": z})
    with pytest.warns(RuntimeWarning, match="no particle carries i = 0 from frame .* preserve='i'"):
        estimate = result.log_evidence_by("i")
    assert not bool(torch.isnan(estimate).any())
    assert bool(torch.isneginf(estimate[-1, 0])) and bool(torch.isfinite(estimate[-1, 1:]).all())


def test_a_value_the_prior_rules_out_reads_minus_inf_without_a_warning():
    layout = demonstrators.layout(3)
    net = reaching.build(layout, action_prior=np.array([0.5, 0.5, 0.0]))
    z = demonstrators.model_reach(reaching.build(layout), 1, frames=6, seed=3).z.double()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        estimate = msp.compile(net, particles=200, seed=0, rao_blackwellize=True).run({"z": z}).log_evidence_by("i")
    assert bool(torch.isneginf(estimate[:, 2]).all()) and bool(torch.isfinite(estimate[:, :2]).all())


def test_re_injected_particles_give_no_estimate():
    evidence = ParticleEvidence({"i": torch.full((1, 3, 2), 0.5)}, torch.zeros(1, 3), {"i": torch.log(
        torch.tensor([0.5, 0.5], dtype=torch.float64))}, injected=True)
    with pytest.raises(msp.ModelError, match="re-injection .* run without novelty="):
        evidence["i"]
