"""The switch-time bank as one batched Kalman bank (models/intentions.py) and the slice-0 enumeration it needs."""
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.compiler import planning
from motorsim_ppl.compiler.exact_bank import KalmanBank
from motorsim_ppl.compiler.program_bank import ProgramBank
from motorsim_ppl.models import demonstrators, intentions, inverse

LINE = np.array([[0.3], [-0.3], [0.0]])
SEQUENCES = {"a": [0, 1], "b": [0, 2], "c": [1]}
SMALL_JERK = inverse.MinimumJerk(durations=(0.5, 0.6), onsets=(0.0, 0.04))


@pytest.mark.parametrize("controller", ["potential", "second_order", SMALL_JERK], ids=str)
def test_batched_bank_equals_the_per_configuration_filters(controller):
    """Two implementations of the same exact filter: the batched bank and never-resampled RB particles."""
    net = intentions.build(LINE, SEQUENCES, progress="hazard", segment_duration=0.4, inverse=controller)
    frames = 24
    clip = msp.simulate(net, frames, seed=3, clamp={"j": 0})
    batched = intentions.SwitchTimeBank(net, frames)
    particles = intentions.SwitchTimeBank(net, frames, kalman_bank=False)
    assert isinstance(batched.bank, KalmanBank) and isinstance(particles.bank, ProgramBank)
    one, other = batched.run({"z": clip["z"]}), particles.run({"z": clip["z"]})
    assert one.method == other.method == "switch_time_bank"
    for name in ("j", "s", "i"):
        assert (one.marginal(name) - other.marginal(name)).abs().max() < 1e-10, name
    assert abs(float(one.log_evidence - other.log_evidence)) < 1e-9
    # Power: a bank for another hazard gives other numbers on the same clip.
    slower = intentions.build(LINE, SEQUENCES, progress="hazard", segment_duration=0.8, inverse=controller)
    assert (intentions.SwitchTimeBank(slower, frames).run({"z": clip["z"]}).marginal("j")
            - other.marginal("j")).abs().max() > 1e-3


def test_positive_grid_is_the_filtered_full_grid():
    """Node-by-node enumeration keeps exactly the positive-prior rows of the full grid, in its order."""
    net = intentions.SwitchTimeBank(intentions.build(LINE, SEQUENCES, progress="hazard"), 12).net
    configs = planning.slice0_configurations(net)
    names = list(configs)
    cards = [net.nodes[n].space.card for n in names]
    grid = planning._grid(names, cards)
    log_prior = torch.zeros(math.prod(cards), dtype=torch.float64)
    for name in names:
        cpd = net.nodes[name].slice0_cpd()
        log_prior = log_prior + cpd.log_prob(grid[name], [grid[r.name] for r in cpd.parents]).double()
    keep = torch.isfinite(log_prior)
    assert int(keep.sum()) < math.prod(cards)            # deterministic counters: most of the grid is ruled out
    for name in names:
        assert torch.equal(configs[name], grid[name][keep]), name


def test_minimum_jerk_feint_observer_runs_where_the_full_grid_would_not():
    """The 5-target minimum-jerk switch-aware observer: its slice-0 grid has ~1e9 rows, 17,680 of positive prior."""
    targets, clips = demonstrators.clip_set(5, 1, True, 0, 55)
    sequences = {str(a): [a] for a in range(5)}
    sequences.update({f"{a}>{b}": [a, b] for a in range(5) for b in range(5) if a != b})
    net = intentions.build(targets, sequences, progress="hazard", segment_duration=0.6, inverse="minimum_jerk")
    bank = intentions.SwitchTimeBank(net, 55)
    assert bank.bank is not None and bank.num_configs == 5 * 16 + 20 * 55 * 16
    posterior = bank.run({"z": clips[0].z}).marginal("i")
    assert torch.isfinite(posterior).all() and torch.allclose(posterior.sum(-1), torch.ones(55, dtype=posterior.dtype))
