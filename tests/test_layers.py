"""Layers: namespacing, context wiring, errors, and exact inference on stacks (graph/layers.py)."""
import itertools

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.graph.layers import Hierarchy, Layer, stack
from motorsim_ppl.models import reaching
from motorsim_ppl.models.intentions import ReachingLayer

STAY, FLIP = 0.8, 0.2
DOWN = np.array([[0.85, 0.15], [0.25, 0.75]])      # p(lower value | upper value)
EMIT = np.array([[0.9, 0.1], [0.3, 0.7]])


class Chain(Layer):
    """A sticky binary chain whose prior (slice 0 and every redraw) is indexed by the context.

    Written here, in a test, to show a new layer type needs nothing but ``declare``.
    """

    interface = "i"

    def __init__(self, name, observed=False):
        super().__init__(name)
        self.observed = observed

    def declare(self, scope):
        given = ["context"] if scope.context else []
        prior = DOWN if scope.context else np.array([0.6, 0.4])
        transition = STAY * np.eye(2)[:, None, :] + FLIP * prior[None] if scope.context else \
            STAY * np.eye(2) + FLIP * prior
        scope.node("i", msp.Discrete(2), init=cpd.Table(prior, given=given),
                   cpd=cpd.Table(transition, given=["i[t-1]", *given]))
        if self.observed:
            scope.node("o", msp.Discrete(2), cpd=cpd.Table(EMIT, given=["i"]), observed=True)


class Silent(Layer):
    interface = None

    def declare(self, scope):
        scope.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))


def test_namespaces_let_two_layers_share_a_node_name():
    net = stack(Chain("top"), Chain("middle"), Chain("bottom", observed=True))
    assert isinstance(net, Hierarchy)
    assert sorted(net.nodes) == ["bottom.i", "bottom.o", "middle.i", "top.i"]
    assert [str(p) for p in net.parents("middle.i")] == ["middle.i[t-1]", "top.i"]
    assert [str(p) for p in net.parents("bottom.i", slice0=True)] == ["middle.i"]
    assert net.interface("top") == "top.i" and net.layer("bottom").context == "middle.i"
    assert net.layer("bottom").nodes == ("bottom.i", "bottom.o")


def test_flat_namespaces_and_spec_round_trip():
    net = stack(Chain("top"), Chain("bottom", observed=True), namespaces=["up", ""])
    assert sorted(net.nodes) == ["i", "o", "up.i"]
    spec = net.to_spec()
    assert [layer["interface"] for layer in spec["layers"]] == ["up.i", "i"]
    again = msp.DBN.from_spec(spec)
    assert again.to_spec()["nodes"] == spec["nodes"]


def test_reaching_layer_alone_is_the_reaching_model(targets):
    net = stack(ReachingLayer(targets), namespaces=[""])
    assert net.to_spec()["nodes"] == reaching.build(targets).to_spec()["nodes"]


@pytest.mark.parametrize("layers, kwargs, match", [
    ((Chain("a"), Silent("b"), Chain("c")), {}, "'b' has no interface"),
    ((Chain("a"), Chain("a")), {}, "used twice"),
    ((Chain("a"), Chain("b")), {"namespaces": ["", ""]}, "already declared by layer 'a'"),
    ((Chain("a"),), {"namespaces": ["x", "y"]}, "2 namespaces for 1 layers"),
    ((Chain("a"),), {"namespaces": ["x.y"]}, "namespace 'x.y'"),
    ((), {}, "at least one layer"),
])
def test_bad_stacks_raise_model_error(layers, kwargs, match):
    with pytest.raises(msp.ModelError, match=match):
        stack(*layers, **kwargs)


class UsesContext(Layer):
    interface = "h"

    def declare(self, scope):
        scope.node("h", msp.Discrete(2), init=cpd.Table([[0.5, 0.5], [0.5, 0.5]], given=["context"]))


class Misnamed(Layer):
    interface = "nope"

    def declare(self, scope):
        scope.node("h", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))


class Dotted(Layer):
    def declare(self, scope):
        scope.node("a.b", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))


class Reserved(Layer):
    def declare(self, scope):
        scope.node("context", msp.Discrete(2), init=cpd.Table([0.5, 0.5]))


class Reused(Layer):
    def declare(self, scope):
        table = cpd.Table([0.5, 0.5])
        scope.node("a", msp.Discrete(2), init=table)
        scope.node("b", msp.Discrete(2), init=table)


@pytest.mark.parametrize("layer, match", [
    (UsesContext("top"), "'top' uses the parent 'context' but it is the top layer"),
    (Misnamed("m"), "interface node 'nope' was not declared"),
    (Dotted("d"), "must be local"),
    (Reserved("r"), "'context' is reserved"),
    (Reused("u"), "already belongs to node 'u.a'"),
])
def test_bad_layers_raise_model_error_naming_the_layer_or_node(layer, match):
    with pytest.raises(msp.ModelError, match=match):
        stack(layer)


def test_layer_names_must_be_identifiers():
    with pytest.raises(msp.ModelError, match="layer name 'a.b'"):
        Chain("a.b")


def _brute_force_marginal(observations):
    """p(bottom.i_t | o_0:t) of the three-chain stack by enumerating every hidden path (float64)."""
    frames = len(observations)
    transition_top = STAY * np.eye(2) + FLIP * np.array([0.6, 0.4])
    transition_low = STAY * np.eye(2)[:, None, :] + FLIP * DOWN[None]          # [previous, context, value]
    out = np.zeros((frames, 2))
    for t in range(frames):
        total = np.zeros(2)
        for path in itertools.product(range(2), repeat=3 * (t + 1)):
            top, middle, bottom = path[0::3], path[1::3], path[2::3]
            p = 0.6 if top[0] == 0 else 0.4
            p *= DOWN[top[0], middle[0]] * DOWN[middle[0], bottom[0]] * EMIT[bottom[0], observations[0]]
            for s in range(1, t + 1):
                p *= transition_top[top[s - 1], top[s]] * transition_low[middle[s - 1], top[s], middle[s]]
                p *= transition_low[bottom[s - 1], middle[s], bottom[s]] * EMIT[bottom[s], observations[s]]
            total[bottom[t]] += p
        out[t] = total / total.sum()
    return out


def test_exact_inference_applies_to_a_discrete_stack():
    """Priors flow down and evidence up: the stacked network's exact filter matches enumeration."""
    net = stack(Chain("top"), Chain("middle"), Chain("bottom", observed=True))
    observations = [0, 1, 1, 0]
    result = msp.exact(net).run({"bottom.o": torch.tensor(observations)})
    expected = _brute_force_marginal(observations)
    assert np.abs(result.marginal("bottom.i").numpy() - expected).max() < 1e-10


class Task(Layer):
    """A static task that induces a prior over the reaching goals below it."""

    interface = "k"

    def declare(self, scope):
        scope.node("k", msp.Discrete(2), init=cpd.Table([0.7, 0.3]))


@pytest.mark.stat
def test_smc_on_a_static_stack_matches_its_exact_kalman_bank(targets):
    """A task layer over the reaching layer keeps every discrete node static: msp.exact is a Kalman bank.

    Tolerance: 8 independent filters (streams) of 100 particles; the mean of
    p(goal) over streams must be within 4 standard errors (from the streams'
    spread) of the exact value, plus 0.01 for the O(1/P) bias of the
    self-normalised estimate. A bank with the wrong task prior fails the check.
    """
    induced = np.full((2, targets.shape[0]), 0.05)
    induced[0, 1], induced[1, 3] = 0.8, 0.8
    induced /= induced.sum(-1, keepdims=True)

    def network(prior_of_task):
        class Prior(Task):
            def declare(self, scope):
                scope.node("k", msp.Discrete(2), init=cpd.Table(prior_of_task))
        return stack(Prior("task"), ReachingLayer(targets, action_given_context=induced, stay=None))

    net = network([0.7, 0.3])
    from motorsim_ppl.models import demonstrators

    clip = demonstrators.human_reach(targets, 3, frames=10, seed=5)
    exact = msp.exact(net)
    assert exact.method == "kalman_bank"
    observations = {"reach.z": clip.z}
    truth = exact.run(observations).marginal("task.k").numpy()
    streams = msp.compile(net, particles=100, seed=0).run({"reach.z": clip.z.expand(8, -1, -1)})
    estimates = streams.marginal("task.k").numpy()                                  # (8, T, 2)
    bound = 4 * estimates.std(0, ddof=1) / np.sqrt(8) + 0.01
    assert (np.abs(estimates.mean(0) - truth) <= bound).all()
    wrong = msp.exact(network([0.3, 0.7])).run(observations).marginal("task.k").numpy()
    assert not (np.abs(estimates.mean(0) - wrong) <= bound).all()


def test_the_guide_to_writing_a_layer_runs(capsys):
    """docs/layers.md: its code blocks run as written and print what the text says."""
    import re
    from pathlib import Path

    guide = (Path(__file__).resolve().parent.parent / "docs" / "layers.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", guide, re.S)
    assert len(blocks) == 2
    exec(compile("\n".join(blocks), "docs/layers.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "'intent.s' changes over time" in printed
    assert "['afford.g', 'grip.a', 'grip.u', 'grip.y', 'intent.d', 'intent.i', 'intent.j', 'intent.s']" in printed
