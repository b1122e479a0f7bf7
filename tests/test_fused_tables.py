"""Discrete CPDs over ``discrete_plan.MAX_TABLE`` (2^22) entries on the planned engine (``compiler/fused_tables.py``).

A 2,100-state hidden chain (2100 x 2100 = 4.41 M transition entries) observed through a 2,100-value emission
table (as many again): the Table transition gathers each particle's row and searches it, the Sticky one keeps
or redraws, and the emission is weighed by one ``take``. The forward algorithm (``msp.exact``) is the answer.
As in ``test_one_engine.py``: ``B`` streams filter copies of one clip, each gives its summed error, and
``|mean| <= K_SIGMA * sd / sqrt(B)`` (fixed seed). A redraw that forgets to rescale its uniform (draws only from
the top ``1 - s`` of the redraw CDF) fails these checks (see the report of issue 13).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler import discrete_plan
from motorsim_ppl.inference.fused import FusedEngine

K_SIGMA = 4.0
STREAMS = 16
STATES = 2100     # STATES^2 = 4,410,000 > 2^22 = 4,194,304
BLOCK = 300       # the emission tells which block of 300 states the chain is in (likelihood ratio 5)


def big_chain(transition: str) -> msp.DBN:
    rng = np.random.default_rng(0)
    net = msp.DBN("big-chain")
    init = cpd.Table(rng.dirichlet(np.ones(STATES)))
    if transition == "sticky":
        net.node("h", msp.Discrete(STATES), init=init, cpd=cpd.Sticky(0.8))
    else:
        table = np.full((STATES, STATES), 0.05 / STATES)
        for step, mass in ((-1, 0.3), (0, 0.4), (1, 0.25)):
            table[np.arange(STATES), (np.arange(STATES) + step) % STATES] += mass
        net.node("h", msp.Discrete(STATES), init=init,
                 cpd=cpd.Table(table / table.sum(1, keepdims=True), given=["h[t-1]"]))
    blocks = np.arange(STATES) // BLOCK
    emission = 1.0 + 4.0 * (blocks[:, None] == blocks[None, :])
    net.node("o", msp.Discrete(STATES), cpd=cpd.Table(emission / emission.sum(1, keepdims=True), given=["h"]),
             observed=True)
    return net


def bias_sigmas(per_stream: torch.Tensor) -> float:
    d = per_stream.double()
    return float(d.mean().abs() / (d.std() / math.sqrt(d.numel())))


def block_mass(marginal: torch.Tensor) -> torch.Tensor:
    """``(..., K) -> (..., K / BLOCK)``: the filtering mass of each block of states."""
    return marginal.reshape(*marginal.shape[:-1], STATES // BLOCK, BLOCK).sum(-1)


@pytest.mark.parametrize("transition", ["sticky", "table"])
def test_tables_over_the_flat_limit_run_planned_and_match_the_forward_algorithm(transition):
    net = big_chain(transition)
    o = msp.simulate(net, 10, seed=1)["o"]
    exact = msp.exact(net).run({"o": o})
    smc = msp.compile(net, particles=500, seed=0, proposal="bootstrap")
    assert isinstance(smc.engine, FusedEngine) and "per-node" not in repr(smc), repr(smc)
    result = smc.run({"o": o.expand(STREAMS, -1)})
    error = block_mass(result.marginal("h")) - block_mass(exact.marginal("h"))      # (B, T, blocks)
    for block in range(STATES // BLOCK):
        assert bias_sigmas(error[..., block].sum(1)) < K_SIGMA, (block, error[..., block].sum(1))
    assert bias_sigmas(result.log_evidence - float(exact.log_evidence)) < K_SIGMA


def test_a_large_table_draws_the_values_of_its_rows():
    """Each particle's row is searched: a table putting all of row r's mass on (r + 7) mod K draws exactly that,
    a chunk of particles at a time (2^22 / 2,100 = 1,997 rows: the 16 x 500 particles take five chunks)."""
    net = msp.DBN("shift")
    shift = np.zeros((STATES, STATES))
    shift[np.arange(STATES), (np.arange(STATES) + 7) % STATES] = 1.0
    net.node("h", msp.Discrete(STATES), init=cpd.Table(np.full(STATES, 1.0 / STATES)),
             cpd=cpd.Table(shift, given=["h[t-1]"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(np.full((STATES, 2), 0.5), given=["h"]), observed=True)
    smc = msp.compile(net, particles=500, seed=0, proposal="bootstrap")
    assert isinstance(smc.engine, FusedEngine)
    state = smc.step(smc.init(streams=STREAMS), {"o": torch.zeros(STREAMS, dtype=torch.long)})
    before = state.particles.values["h"].clone()
    state = smc.step(state, {"o": torch.zeros(STREAMS, dtype=torch.long)})
    assert torch.equal(state.particles.values["h"], (torch.gather(before, 1, state.info.ancestors) + 7) % STATES)


def test_the_flat_limit_is_where_the_kernels_switch(monkeypatch):
    """Below the limit the flat CDF runs; the row search gives the same law (checked above) on a small table."""
    net = big_chain("table")
    calls = []
    original = discrete_plan.large_discrete_kernels
    monkeypatch.setattr(discrete_plan, "large_discrete_kernels", lambda *a: calls.append(a[0]) or original(*a))
    msp.compile(net, particles=10, proposal="bootstrap")
    assert sorted(set(calls)) == ["h", "o"]
    calls.clear()
    monkeypatch.setattr(discrete_plan, "MAX_TABLE", STATES * STATES)
    msp.compile(net, particles=10, proposal="bootstrap")
    assert calls == []
