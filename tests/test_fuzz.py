"""Property-based fuzzing: random DBNs and hostile observations give normalised
posteriors or typed errors only -- never NaN, never an untyped exception."""
import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.models import reaching

FUZZ_LOG = {"tried": 0, "nan": 0}


def random_table(rng, shape):
    table = rng.gamma(0.5, size=shape) + 1e-3
    return table / table.sum(-1, keepdims=True)


@st.composite
def discrete_dbns(draw):
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    num_hidden = draw(st.integers(1, 3))
    cards = [draw(st.integers(1, 3)) for _ in range(num_hidden)]
    net = msp.DBN("fuzz")
    for k, card in enumerate(cards):
        lag_parents = [f"h{k}[t-1]"]
        intra = [f"h{j}" for j in range(k) if rng.random() < 0.5]
        parents = lag_parents + intra
        shape = [cards[k]] + [cards[int(p[1])] for p in intra] + [card]
        init_parents = intra
        init_shape = [cards[int(p[1])] for p in intra] + [card]
        net.node(f"h{k}", msp.Discrete(card), init=cpd.Table(random_table(rng, init_shape), given=init_parents),
                 cpd=cpd.Table(random_table(rng, shape), given=parents))
    obs_parent = f"h{num_hidden - 1}"
    obs_card = draw(st.integers(2, 3))
    net.node("o", msp.Discrete(obs_card), cpd=cpd.Table(random_table(rng, (cards[-1], obs_card)),
                                                        given=[obs_parent]), observed=True)
    return net, obs_card


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(discrete_dbns(), st.lists(st.integers(-1, 2), min_size=1, max_size=8), st.integers(0, 3))
def test_random_discrete_dbns_and_observations(spec, observations, seed):
    net, card = spec
    o = torch.tensor([min(v, card - 1) for v in observations])
    FUZZ_LOG["tried"] += 1
    try:
        result = msp.compile(net, particles=64, seed=seed, on_collapse="continue").run({"o": o})
    except msp.ModelError:
        return
    marginal = result.marginal("h0")
    FUZZ_LOG["nan"] += int(torch.isnan(marginal).any()) + int(math.isnan(float(result.log_evidence)))
    assert not torch.isnan(marginal).any()
    assert torch.allclose(marginal.sum(-1), torch.ones(len(o), dtype=torch.float64), atol=1e-9)
    assert not math.isnan(float(result.log_evidence))


hostile_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                           st.sampled_from([1e30, -1e30, 1e-30, 0.0, float("nan")]))


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(hostile_values, hostile_values), min_size=1, max_size=6),
       st.sampled_from([1e-6, 1e-3, 0.3, 1e3]), st.sampled_from([torch.float32, torch.float64]),
       st.sampled_from(["bootstrap", "optimal", None]))
def test_reaching_under_hostile_observations(values, scale, dtype, proposal):
    targets = np.array([[0.3, 0.3], [-0.3, 0.3]])
    net = reaching.build(targets, sigma_o=scale, sigma_i=scale)
    z = torch.tensor(values, dtype=dtype)
    FUZZ_LOG["tried"] += 1
    try:
        with warnings.catch_warnings():   # hostile data degenerate the filter by design: judged on NaN-freedom here
            warnings.simplefilter("ignore", msp.DegeneracyWarning)
            result = msp.compile(net, particles=32, proposal=proposal, seed=0, on_collapse="continue").run({"z": z})
    except msp.ModelError as error:
        assert "'z'" in str(error)  # only infinite values are refused, naming the node
        return
    marginal = result.marginal("i")
    FUZZ_LOG["nan"] += int(torch.isnan(marginal).any())
    assert not torch.isnan(marginal).any()
    assert torch.allclose(marginal.sum(-1), torch.ones(len(values), dtype=torch.float64), atol=1e-6)
    assert not math.isnan(float(result.log_evidence))


@pytest.fixture(scope="module", autouse=True)
def report_fuzz_counts():
    yield
    print(f"\nfuzz: {FUZZ_LOG['tried']} inputs tried, {FUZZ_LOG['nan']} NaN outputs")
