"""The compiled kernels (``inference/jit/``): the systematic resampler, tables written as selects, the cache key.

``systematic`` counts ``n_k = #{j : (j + U) / P < C_k}`` per particle instead of merging the grid with the
CDF; it must give the merge's ancestors ``a_j = #{k < P - 1 : C_k <= (j + U) / P}`` exactly (``C`` the serial
running sum of the weights), so the exact-answer tests of ``test_jit.py`` keep their meaning, and the
systematic offspring law (``test_fused_resampling.systematic_law_violations``, same bounds).

Power: ``systematic`` without its correction against the grid (the count from ``ceil(P C_k - U)`` alone)
differs from the merge on 13 of the 371 cases below; selects off by one configuration change the goal
marginal; without ``caching.install`` the edited callee's cached caller returns the old value.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("numba")

from test_fused_resampling import REPEATS, systematic_law_violations, test_weights  # noqa: E402

from motorsim_ppl.inference.jit import common  # noqa: E402


def merged(weights: np.ndarray, offset: float) -> tuple[np.ndarray, int]:
    """The merge of the grid with the CDF, particle by particle (the definition)."""
    num = weights.shape[0]
    ancestors, k, cdf = np.empty(num, dtype=np.int64), 0, weights[0]
    for j in range(num):
        point = (j + offset) / num
        while k < num - 1 and cdf <= point:
            k += 1
            cdf += weights[k]
        ancestors[j] = k
    return ancestors, len(set(ancestors.tolist()))


def counted(weights: np.ndarray, offset: float) -> tuple[np.ndarray, int]:
    num = weights.shape[0]
    ancestors = np.empty(num, dtype=np.int64)
    distinct = common.systematic(weights, offset, ancestors, np.empty(num + 1, dtype=np.int64), np.empty(num))
    return ancestors, distinct


def cases():
    """Weights and offsets where a count from ``ceil(P C_k - U)`` can land on the wrong side of a grid point:
    equal weights (every ``C_k`` a grid point at ``U = 0``), a few particles holding everything, zeros, one
    particle, and random ones."""
    rng = np.random.default_rng(5)
    for num in (1, 2, 3, 10, 500):
        yield np.full(num, 1.0 / num), 0.0
        yield np.full(num, 1.0 / num), 0.5
        for _ in range(40):
            weights = rng.random(num) * (rng.random(num) < 0.3)
            if weights.sum() == 0:
                weights[rng.integers(num)] = 1.0
            weights /= weights.sum()
            offset = float(rng.choice([0.0, 1.0 - 2 ** -53, rng.random()]))
            yield weights, offset
            if num > 1:   # a CDF stepping onto grid points: weights the gaps between a few of them, zeros between
                points = np.unique(rng.choice(num, size=min(num - 1, 6)))
                steps = np.diff(np.concatenate([[0.0], (points + offset) / num, [1.0]]))
                weights = np.zeros(num)
                weights[np.sort(rng.choice(num, size=steps.shape[0], replace=False))] = steps
                yield weights, offset
    exp = np.exp(rng.normal(0.0, 30.0, 500))
    yield exp / exp.sum(), 0.3


def test_counting_gives_the_merge_ancestors_and_distinct_parents():
    mismatches = 0
    for weights, offset in cases():
        ancestors, distinct = counted(weights, offset)
        expected, expected_distinct = merged(weights, offset)
        mismatches += not (np.array_equal(ancestors, expected) and distinct == expected_distinct)
    assert mismatches == 0


@pytest.mark.stat
def test_counting_has_the_systematic_offspring_law():
    weights = test_weights(1, 500)
    generator = torch.Generator().manual_seed(0)
    counts = torch.zeros(REPEATS, 1, 500, dtype=torch.float64)
    for r in range(REPEATS):
        offset = float(torch.rand((), dtype=torch.float64, generator=generator))
        ancestors, _ = counted(weights[0].numpy(), offset)
        counts[r, 0].scatter_add_(0, torch.from_numpy(ancestors), torch.ones(500, dtype=torch.float64))
    assert systematic_law_violations(counts, weights) == []
    assert torch.all(counts[:, weights == 0] == 0), "a zero-weight particle was resampled"


KERNEL = '''
from numba import njit
VALUE = {value}


@njit(cache=True)
def leaf():
    return VALUE
'''
CALLER = '''
from numba import njit
from . import leaf


@njit(cache=True)
def caller():
    return leaf.leaf() + 0.5
'''


def test_an_edit_of_a_called_module_alone_recompiles_its_cached_callers(tmp_path):
    """numba stamps a cached function with its own file only; ``caching`` adds its directory's sources, so a
    cached caller cannot keep the machine code of an edited callee (``caching.watch``, as for this package)."""
    package = tmp_path / "kernels"
    package.mkdir()
    (package / "__init__.py").write_text("from motorsim_ppl.inference.jit import caching\n"
                                         "caching.watch(__path__[0])\n")
    (package / "caller.py").write_text(CALLER)
    script = "from kernels import caller; print(caller.caller())"
    seen = []
    for value in (1.0, 2.0):
        (package / "leaf.py").write_text(KERNEL.format(value=value))
        run = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                             check=True)
        seen.append(float(run.stdout))
    assert any(path.suffix == ".nbi" for path in (package / "__pycache__").iterdir())   # it did cache
    assert seen == [1.5, 2.5], seen


def test_the_generated_module_is_named_by_the_package_sources_too(monkeypatch):
    from motorsim_ppl.inference.jit import caching, codegen

    name = codegen.module_name("source")
    assert codegen.module_name("source") == name != codegen.module_name("other source")
    monkeypatch.setitem(caching.WATCHED, caching.PACKAGE, "the digest of an edited package")
    assert codegen.module_name("source") != name


def test_tables_written_as_selects_give_the_bits_of_the_table_lookups(monkeypatch, tmp_path):
    """``codegen`` writes a table of up to ``SELECT_MAX`` configurations (reaching's goal-indexed bias) as selects
    between its literals; the generated nodes with every table looked up in the float pool instead write the
    same bits (values and log-weights, every goal value, random draws)."""
    import test_jit

    from motorsim_ppl.inference.fused_buffers import Buffers
    from motorsim_ppl.inference.jit import codegen
    from motorsim_ppl.inference.jit.bootstrap import JitViews

    monkeypatch.setenv("MOTORSIM_JIT_CACHE", str(tmp_path))
    net, _ = test_jit.reaching_clip(frames=15)
    engine = test_jit.compiled(net, particles=300).engine
    views = JitViews(Buffers(engine.program, 3, 300), engine.jit)
    rng = np.random.default_rng(0)
    views.real[:] = rng.normal(0.0, 0.3, views.real.shape)
    views.discrete[:] = rng.integers(0, 5, views.discrete.shape)
    views.noise["step"][:] = rng.normal(size=views.noise["step"].shape)
    views.packed[:] = rng.normal(0.0, 0.3, views.packed.shape)
    step, outputs, chains = engine.jit.step, [], []
    for select_max in (codegen.SELECT_MAX, 0):
        monkeypatch.setattr(codegen, "SELECT_MAX", select_max)
        source = codegen.module_source(engine.jit.first, step, engine.program.real_size)
        chains.append(" == 1 else " in source)
        codegen.kernels(engine.jit.first, step, engine.program.real_size)
        module = sys.modules[codegen.module_name(source)]
        real, discrete, log_weights = views.real.copy(), views.discrete.copy(), np.zeros((3, 300))
        for b in range(3):
            module.propagate_step(step.floats, step.allocated.reshape(-1), real, discrete, 0, 1, views.noise["step"],
                                  views.uniform["step"], views.packed, log_weights, b)
        outputs.append((real, discrete, log_weights))
    assert chains == [True, False]
    for selects, lookups in zip(*outputs):
        assert np.array_equal(selects, lookups)
    assert not np.array_equal(outputs[0][0], views.real)   # (it did write the values)


def test_the_summaries_pass_agrees_with_the_per_stream_summaries(monkeypatch, tmp_path):
    """``codegen.summaries`` sums every moment and the goal marginal (selects per value) in one pass; with
    ``SELECT_MAX = 0`` the marginal goes through ``common.add_marginal`` (four lanes) instead: the same filter
    to round-off, on the same draws."""
    import test_jit

    from motorsim_ppl.inference.jit import codegen

    monkeypatch.setenv("MOTORSIM_JIT_CACHE", str(tmp_path))
    net, observations = test_jit.reaching_clip(frames=15)
    batch = test_jit.replicated(observations, 3)
    fused = test_jit.compiled(net, particles=300, seed=4).run(batch)
    monkeypatch.setattr(codegen, "SELECT_MAX", 0)
    lanes = test_jit.compiled(net, particles=300, seed=4).run(batch)
    torch.testing.assert_close(fused.marginal("i"), lanes.marginal("i"), rtol=0, atol=1e-9)
    torch.testing.assert_close(fused.mean("x"), lanes.mean("x"), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fused.marginal("i").sum(-1), torch.ones(3, 15, dtype=torch.float64))
