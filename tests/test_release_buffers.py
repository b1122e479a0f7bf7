"""``smc.release_buffers()``: the memory the planned engine keeps between runs, handed back.

A run of up to ``fused.REUSED_BUFFERS_MAX`` particles in all leaves its buffers to the next run of as many streams
(``FusedEngine.take_buffers``): ~150 bytes a particle, 69-89 MB at 1,000 x 500 on the reaching model (bootstrap,
optimal, Rao-Blackwellised; ``release_buffers`` returns the figure). Checked here, for every planned method, one
stream (the NumPy path, which also keeps its ``SummaryHistory``) and several, and the numba kernels: release frees
the buffers (the engine holds no reference to them: they are gone once released), returns at least the bytes of the
value buffers, then 0; the next run gives the bits of the run before and of a fresh compile. A release that returns
the figure and keeps the buffers fails every case.
"""
from __future__ import annotations

import weakref

import pytest
import torch
from test_learning import TARGETS, reaching_clips

import motorsim_ppl as msp
from motorsim_ppl.models import reaching

METHODS = {"bootstrap": {"proposal": "bootstrap"}, "optimal": {"proposal": "optimal"},
           "rao_blackwell": {"rao_blackwellize": True}, "numba": {"proposal": "bootstrap", "kernels": "numba"}}
PARTICLES = 64


def assert_same_bits(a, b) -> None:
    """The two results' evidence, ESS, marginals and means equal to the last bit (NaN where both are: a mean of a
    node with no particle in a configuration)."""
    pairs = [(a.log_evidence, b.log_evidence), (a.ess_trace, b.ess_trace)]
    pairs += [(a.marginals[n], b.marginals[n]) for n in b.marginals] + [(a.means[n], b.means[n]) for n in b.means]
    for x, y in pairs:
        torch.testing.assert_close(x, y, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("streams", [1, 6])
@pytest.mark.parametrize("method", METHODS)
def test_release_frees_the_kept_buffers_and_the_next_run_is_the_same(method, streams):
    if method == "numba":
        pytest.importorskip("numba")
    z = reaching_clips(1, frames=10)[0][0]
    observations = {"z": z if streams == 1 else z.expand(streams, *z.shape)}
    net = reaching.build(TARGETS, stay=0.95)
    smc = msp.compile(net, particles=PARTICLES, seed=4, **METHODS[method])
    assert smc.release_buffers() == 0   # nothing kept before a run
    first = smc.run(observations)
    kept = weakref.ref(smc.engine.spare_buffers[1])
    real = kept().real   # (2, E + 1, B, P): the value buffers, a lower bound on what is kept
    lower = real.numel() * real.element_size()
    del real
    freed = smc.release_buffers()
    assert freed >= lower, (freed, lower)
    assert kept() is None and smc.engine.spare_buffers is None
    assert smc.release_buffers() == 0
    second = smc.run(observations)
    assert_same_bits(second, first)
    assert_same_bits(second, msp.compile(net, particles=PARTICLES, seed=4, **METHODS[method]).run(observations))


def test_engines_that_keep_no_buffers_release_nothing():
    net = reaching.build(TARGETS)
    z = reaching_clips(1, frames=5)[0][0]
    for smc in (msp.compile(net, particles=PARTICLES), msp.compile_reference(net, particles=PARTICLES)):
        smc.run({"z": z})
        assert smc.release_buffers() == 0, repr(smc)
