"""DiscreteForward against brute-force enumeration, and SMC against the same oracle."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.compiler.exact import discrete_template
from motorsim_ppl.inference.exact_discrete import DiscreteForward, Factor, TwoSlice, plan_elimination

try:
    from . import oracle
except ImportError:   # tests/ is not a package
    import oracle

TOLERANCE = 1e-10      # float64 elimination vs enumeration: both sum the same terms in other orders


def _random_case(seed: int, frames: int = 8, budget: int = 1_000_000):
    rng = np.random.default_rng(seed)
    spec = oracle.random_spec(rng)
    net = oracle.build_net(spec)
    observations = oracle.random_observations(net, frames, rng, missing=0.2)
    length = oracle.fitting_frames(spec, observations, budget)
    return spec, net, {k: v[:length] for k, v in observations.items()}


def _max_error(result, reference: dict) -> float:
    worst = 0.0
    for name, expected in reference.items():
        got = result.marginal(name).numpy()
        assert np.array_equal(np.isnan(got), np.isnan(expected)), f"node {name}: NaN pattern differs"
        worst = max(worst, float(np.nanmax(np.abs(got - expected))))
    return worst


@pytest.mark.parametrize("seed", range(12))
def test_filtering_matches_brute_force(seed):
    spec, net, observations = _random_case(seed)
    reference = oracle.brute_force(spec, observations)
    result = msp.exact(net).run(observations)
    assert result.method == "discrete_forward"
    assert _max_error(result, reference["filter"]) < TOLERANCE
    assert abs(float(result.log_evidence) - reference["log_evidence"]) < TOLERANCE
    np.testing.assert_allclose(result.log_evidence_increments[0].numpy(), reference["log_increments"], atol=TOLERANCE)


@pytest.mark.parametrize("seed", range(12, 18))
def test_smoothing_matches_brute_force(seed):
    spec, net, observations = _random_case(seed)
    reference = oracle.brute_force(spec, observations)
    result = msp.exact(net).smooth(observations)
    assert _max_error(result, reference["smooth"]) < TOLERANCE
    assert abs(float(result.log_evidence) - reference["log_evidence"]) < TOLERANCE


def test_random_dbns_cover_the_semantics():
    """The random family exercises what the tests claim: absent slice-0 nodes, Persist, Sticky, lag edges."""
    families, absent, lagged = set(), 0, 0
    for seed in range(18):
        spec = _random_case(seed)[0]
        members = set(oracle.slice0_members(spec))
        absent += sum(n["name"] not in members for n in spec["nodes"])
        for node in spec["nodes"]:
            families.add(node["cpd"]["family"])
            lagged += any(p.endswith("[t-1]") for p in node["cpd"].get("parents", []))
    assert families == {"Table", "Persist", "Sticky"} and absent > 0 and lagged > 0


def _observed_parent_net():
    """An observed node that latent nodes read in its own slice and the next (kept as a variable)."""
    net = msp.DBN("observed-parent")
    net.node("h", msp.Discrete(2), init=cpd.Table([0.6, 0.4]),
             cpd=cpd.Table([[[0.7, 0.3], [0.5, 0.5], [0.4, 0.6]], [[0.1, 0.9], [0.3, 0.7], [0.2, 0.8]]],
                           given=["h[t-1]", "o[t-1]"]))
    net.node("o", msp.Discrete(3), init=cpd.Table([[0.5, 0.3, 0.2], [0.1, 0.2, 0.7]], given=["h"]),
             cpd=cpd.Table([[[0.5, 0.3, 0.2], [0.2, 0.2, 0.6]], [[0.1, 0.2, 0.7], [0.3, 0.4, 0.3]]],
                           given=["h", "g[t-1]"]), observed=True)
    net.node("g", msp.Discrete(2), init=cpd.Table([[0.9, 0.1], [0.5, 0.5], [0.2, 0.8]], given=["o"]),
             cpd=cpd.Table([[[0.8, 0.2], [0.4, 0.6], [0.3, 0.7]], [[0.6, 0.4], [0.2, 0.8], [0.1, 0.9]]],
                           given=["g[t-1]", "o"]))
    return net


def _spec_of(net) -> dict:
    """The oracle's spec of a hand-written net (Table CPDs only)."""
    nodes = []
    for name, node in net.nodes.items():
        init = None if node.init is None else {"parents": [str(p) for p in node.init.parents],
                                               "table": node.init.table.numpy()}
        law = {"family": "Table", "parents": [str(p) for p in node.cpd.parents], "table": node.cpd.table.numpy()}
        nodes.append({"name": name, "card": node.space.card, "observed": node.observed, "init": init, "cpd": law})
    order = list(net.validate().step_order)
    return {"name": net.name, "nodes": sorted(nodes, key=lambda n: order.index(n["name"]))}


def test_observed_parent_is_kept_as_evidence_variable():
    net = _observed_parent_net()
    observations = {"o": np.array([2, -1, 0, 1, -1, 2, 2])}
    reference = oracle.brute_force(_spec_of(net), observations)
    result = msp.exact(net).run(observations)
    assert _max_error(result, reference["filter"]) < TOLERANCE
    assert abs(float(result.log_evidence) - reference["log_evidence"]) < TOLERANCE
    assert _max_error(msp.exact(net).smooth(observations), reference["smooth"]) < TOLERANCE


def test_batched_streams_equal_single_runs():
    spec, net, observations = _random_case(3)
    engine = msp.exact(net)
    rng = np.random.default_rng(0)
    batch = {k: np.stack([v, rng.permutation(v), np.full_like(v, -1)]) for k, v in observations.items()}
    together = engine.run(batch)
    for b in range(3):
        alone = engine.run({k: v[b] for k, v in batch.items()})
        for name in alone.marginals:
            torch.testing.assert_close(together.marginal(name)[b], alone.marginal(name), equal_nan=True,
                                       rtol=0, atol=1e-13)
        assert abs(float(together.log_evidence[b] - alone.log_evidence)) < 1e-12
    # All frames missing: no evidence at all, log-evidence exactly 0.
    assert abs(float(together.log_evidence[2])) < 1e-12


def test_result_fields_match_the_smc_result_type():
    _, net, observations = _random_case(1)
    exact = msp.exact(net).run(observations)
    smc = msp.compile(net, particles=50).run(observations)
    assert set(exact.marginals) == set(smc.marginals)
    for name in exact.marginals:
        assert exact.marginal(name).shape == smc.marginal(name).shape
    assert exact.log_evidence.shape == smc.log_evidence.shape == ()
    assert exact.ess.shape == smc.ess.shape and bool(torch.isnan(exact.ess).all())


def test_persist_is_free_and_chains_never_build_the_joint_transition():
    """intention(4) -> action(8) -> state(40): the plan's largest factor is far below (4*8*40)^2."""
    net = msp.DBN("chain")
    rng = np.random.default_rng(0)
    sizes = {"i": 4, "a": 8, "s": 40}
    net.node("i", msp.Discrete(4), init=cpd.Table(oracle._table(rng, [4])),
             cpd=cpd.Table(oracle._table(rng, [4, 4]), given=["i[t-1]"]))
    net.node("a", msp.Discrete(8), init=cpd.Table(oracle._table(rng, [4, 8]), given=["i"]),
             cpd=cpd.Table(oracle._table(rng, [8, 4, 8]), given=["a[t-1]", "i"]))
    net.node("s", msp.Discrete(40), init=cpd.Table(oracle._table(rng, [8, 40]), given=["a"]),
             cpd=cpd.Table(oracle._table(rng, [40, 8, 40]), given=["s[t-1]", "a"]))
    net.node("o", msp.Discrete(20), cpd=cpd.Table(oracle._table(rng, [40, 20]), given=["s"]), observed=True)
    engine = msp.exact(net)
    engine.run({"o": np.array([1, 2, -1, 3])})
    layout = engine.step
    largest = 0
    for steps in layout.plans.values():
        for _, scope in steps:
            largest = max(largest, math.prod(layout.sizes[v] for v in scope))
    joint = math.prod(sizes.values())
    assert largest <= joint * 40 < joint**2 / 30


def test_gradient_of_log_evidence_matches_finite_differences():
    """Tables as softmax(logits): torch.autograd.gradcheck compares autograd with central differences."""
    rng = np.random.default_rng(5)
    observations = {"o": torch.tensor([[0, 2, -1, 1, 1], [1, -1, -1, 0, 2]])}

    def log_evidence(prior_logits, move_logits, emit_logits):
        prior, move, emit = (torch.softmax(x, -1) for x in (prior_logits, move_logits, emit_logits))
        template = TwoSlice({"h": 3, "o": 3}, first=(Factor("h", (), prior), Factor("o", (("h", 0),), emit)),
                            step=(Factor("h", (("h", 1),), move), Factor("o", (("h", 0),), emit)), observed=("o",))
        return DiscreteForward(template).run(observations).log_evidence

    inputs = tuple(torch.tensor(rng.normal(size=shape), requires_grad=True) for shape in ((3,), (3, 3), (3, 3)))
    assert torch.autograd.gradcheck(log_evidence, inputs, eps=1e-6, atol=1e-8)


def test_gradient_through_a_declared_table():
    move = torch.tensor([[0.7, 0.3], [0.2, 0.8]], dtype=torch.float64, requires_grad=True)

    def build(table):
        net = msp.DBN("grad")
        net.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Table(table, given=["h[t-1]"]))
        net.node("o", msp.Discrete(2), cpd=cpd.Table([[0.9, 0.1], [0.25, 0.75]], given=["h"]), observed=True)
        return net

    observations = {"o": np.array([0, 0, 1, -1, 1, 1, 0])}
    log_evidence = msp.exact(build(move)).run(observations).log_evidence
    (gradient,) = torch.autograd.grad(log_evidence, move)
    step = 1e-6
    for row in range(2):
        # Move mass within a row so every perturbed table is still a valid CPT.
        direction = torch.zeros(2, 2, dtype=torch.float64)
        direction[row] = torch.tensor([1.0, -1.0])
        plus = msp.exact(build((move + step * direction).detach())).run(observations).log_evidence
        minus = msp.exact(build((move - step * direction).detach())).run(observations).log_evidence
        numeric = float(plus - minus) / (2 * step)
        assert abs(float((gradient * direction).sum()) - numeric) < 1e-7


def test_fn_cpd_is_refused_by_name(fn_chain):
    net = fn_chain
    with pytest.raises(msp.ModelError, match="node 'h' has an Fn cpd CPD"):
        msp.exact(net)


def test_impossible_evidence_raises_or_gives_minus_infinity():
    net = msp.DBN("impossible")
    net.node("h", msp.Discrete(2), init=cpd.Table([1.0, 0.0]), cpd=cpd.Persist())
    net.node("o", msp.Discrete(2), cpd=cpd.Table([[1.0, 0.0], [0.0, 1.0]], given=["h"]), observed=True)
    with pytest.raises(msp.InferenceError, match="frame 2"):
        msp.exact(net).run({"o": np.array([0, 0, 1, 0])})
    result = msp.exact(net, on_collapse="continue").run({"o": np.array([[0, 0, 1, 0], [0, 0, 0, 0]])})
    assert float(result.log_evidence[0]) == -math.inf and float(result.log_evidence[1]) == 0.0
    assert not bool(torch.isnan(result.marginal("h")).any())


def test_bad_observations_name_the_node():
    _, net, observations = _random_case(2)
    name = next(iter(observations))
    with pytest.raises(msp.ModelError, match=repr(name)):
        msp.exact(net).run({name: np.full(4, 7)})


def test_plan_elimination_sums_every_variable_once():
    steps = plan_elimination([(0, 1), (1, 2), (2, 3)], [0, 3], {0: 1, 1: 2, 2: 3, 3: 4})
    assert steps[-1][1] == (0, 3) and len(steps) == 3


def test_template_tables_are_full_shape():
    _, net, _ = _random_case(0)
    template = discrete_template(net)
    for factor in template.first + template.step:
        if factor.table is not None:
            expected = tuple(template.cards[p] for p, _ in factor.parents) + (template.cards[factor.child],)
            assert tuple(factor.table.shape) == expected


# ---------------------------------------------------------------------------------
# SMC against the oracle (issue 2's acceptance, measured here)
# ---------------------------------------------------------------------------------
def _smc_errors(net, spec, observations, particles, replicates, seed, **compile_options):
    """Replicate streams of one sequence: per-cell t-statistics, mean TV, log-evidence errors.

    Each of the ``replicates`` streams is an independent filter, so the spread
    across streams estimates the Monte Carlo standard error of each cell
    (floored at the i.i.d. value ``sqrt(p(1-p)/P)``, a lower bound for SMC).
    """
    reference = oracle.brute_force(spec, observations)
    batch = {k: torch.tensor(np.tile(v, (replicates, 1))) for k, v in observations.items()}
    result = msp.compile(net, particles=particles, proposal="bootstrap", seed=seed, **compile_options).run(batch)
    t_max, tvs = 0.0, []
    for name, exact in reference["filter"].items():
        estimate = result.marginal(name).numpy()                       # (R, T, K)
        error = estimate.mean(0) - exact
        floor = np.sqrt(exact * (1 - exact) / particles)
        standard_error = np.maximum(estimate.std(0, ddof=1), floor) / math.sqrt(replicates)
        t_max = max(t_max, float(np.nanmax(np.abs(error) / np.maximum(standard_error, 1e-12))))
        tvs.append(0.5 * np.abs(estimate - exact).sum(-1))
    log_errors = result.log_evidence.numpy() - reference["log_evidence"]
    log_t = abs(log_errors.mean()) / (log_errors.std(ddof=1) / math.sqrt(replicates))
    return t_max, float(np.nanmean(np.concatenate(tvs, 1))), log_errors, log_t


# Student t with R - 1 = 15 dof: P(|t| > 6) = 2.4e-5 per cell; with <= 60 cells per
# case the false-alarm rate is below 2e-3 (the seeds are fixed, so this is a one-off risk).
T_BOUND, REPLICATES = 6.0, 16


@pytest.mark.stat
def test_smc_is_unbiased_against_the_oracle():
    spec, net, observations = _random_case(4, frames=6)
    t_max, mean_tv, log_errors, log_t = _smc_errors(net, spec, observations, 2000, REPLICATES, seed=1)
    assert t_max < T_BOUND and log_t < T_BOUND
    assert mean_tv < 0.03 and np.abs(log_errors).max() < 0.15


class ForgetfulResampling:
    """A deliberately broken sampler: resampling that ignores the weights (uniform ancestors)."""

    def __call__(self, log_weights, generator):
        return torch.randint(0, log_weights.shape[1], log_weights.shape, generator=generator)


@pytest.mark.stat
def test_the_oracle_check_catches_a_broken_sampler():
    spec, net, observations = _random_case(4, frames=6)
    t_max, _, _, _ = _smc_errors(net, spec, observations, 2000, REPLICATES, seed=1,
                                 resampling=ForgetfulResampling(), ess_threshold=1.0)
    assert t_max > T_BOUND


@pytest.mark.slow
@pytest.mark.stat
@pytest.mark.parametrize("seed", range(10))
def test_smc_acceptance_on_random_dbns(seed):
    spec, net, observations = _random_case(seed)
    t_max, mean_tv, log_errors, log_t = _smc_errors(net, spec, observations, 20000, 8, seed=seed)
    assert mean_tv < 0.03 and np.abs(log_errors).max() < 0.15
    assert log_t < T_BOUND


def test_log_evidence_by_a_static_node_equals_enumeration():
    """p(o_0:t | c = v) by summing every hidden path, with a context c that also sets h's first value."""
    rng = np.random.default_rng(5)
    prior_c = np.array([0.3, 0.7])
    first_h = rng.dirichlet(np.ones(3), size=2)                 # p(h_0 | c)
    move = rng.dirichlet(np.ones(3), size=(3, 2))                # p(h_t | h_{t-1}, c)
    emit = rng.dirichlet(np.ones(2), size=3)                     # p(o | h)
    net = msp.DBN("context")
    net.node("c", msp.Discrete(2), init=cpd.Table(prior_c))
    net.node("h", msp.Discrete(3), init=cpd.Table(first_h, given=["c"]), cpd=cpd.Table(move, given=["h[t-1]", "c"]))
    net.node("o", msp.Discrete(2), cpd=cpd.Table(emit, given=["h"]), observed=True)
    o = np.array([1, 0, -1, 1, 1])
    result = msp.exact(net).run({"o": o})
    expected = np.zeros((len(o), 2))
    for c in range(2):
        for t in range(len(o)):
            total = 0.0
            for path in np.ndindex(*([3] * (t + 1))):
                p = first_h[c, path[0]] * (emit[path[0], o[0]] if o[0] >= 0 else 1.0)
                for s in range(1, t + 1):
                    p *= move[path[s - 1], c, path[s]] * (emit[path[s], o[s]] if o[s] >= 0 else 1.0)
                total += p
            expected[t, c] = math.log(total)
    np.testing.assert_allclose(result.log_evidence_by("c").numpy(), expected, rtol=0, atol=1e-12)
    joint = result.log_evidence_by("c") + torch.log(torch.tensor(prior_c))
    torch.testing.assert_close(torch.softmax(joint, -1), result.marginal("c"), rtol=0, atol=1e-12)
    # h changes over time: its evidence is conditional on the frame's own value (tests/test_evidence_by_dynamic.py)
    assert torch.isfinite(result.log_evidence_by("h")).all()
