"""Declarations: validation errors that name the culprit, specs that round-trip, rendering."""
import json

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.models import reaching


def declare(*nodes):
    net = msp.DBN("bad")
    for args, kwargs in nodes:
        net.node(*args, **kwargs)
    return net


H = (("h", msp.Discrete(2)), dict(init=cpd.Table([0.5, 0.5]),
                                  cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8]], given=["h[t-1]"])))
FLAT = [[0.5, 0.5], [0.5, 0.5]]
X = (("x", msp.Real(2)), dict(init=cpd.LinearGaussian([], bias=[0.0, 0.0], scale=1.0),
                              cpd=cpd.Gaussian(0.1, given=["x[t-1]"])))

BAD = [
    # (description, declaration thunk, substrings the message must contain)
    ("unknown parent with suggestion", lambda: declare(H, (("o", msp.Discrete(2)), dict(
        cpd=cpd.Table([[0.9, 0.1], [0.2, 0.8]], given=["hh"]), observed=True))), ["'o'", "'hh'", "did you mean 'h'"]),
    ("table wrong last axis", lambda: declare((("a", msp.Discrete(3)), dict(init=cpd.Table([0.5, 0.5])))),
     ["'a'", "(*parent_cards, 3)"]),
    ("table rows do not sum to 1", lambda: declare((("a", msp.Discrete(2)), dict(init=cpd.Table([0.7, 0.7])))),
     ["'a'", "sums to 1.4", "1e-6"]),
    ("table negative", lambda: declare((("a", msp.Discrete(2)), dict(init=cpd.Table([1.5, -0.5])))),
     ["'a'", "non-negative"]),
    ("table wrong parent shape", lambda: declare(H, (("o", msp.Discrete(2)), dict(
        cpd=cpd.Table(np.full((3, 2), 0.5), given=["h"]), observed=True))), ["'o'", "expected (2, 2)"]),
    ("negative scale", lambda: declare(H, (("z", msp.Real(1)), dict(cpd=cpd.LinearGaussian(
        [], bias=[0.0], scale=-1.0, given=["h"]), observed=True))), ["'z'", "scale", ">= 0"]),
    ("NaN scale", lambda: declare(X, (("z", msp.Real(2)), dict(cpd=cpd.Gaussian(float("nan"), given=["x"]),
                                                                   observed=True))), ["'z'", "scale"]),
    ("observed without cpd", lambda: declare((("o", msp.Discrete(2)), dict(init=cpd.Table([0.5, 0.5]),
                                                                          observed=True))), ["'o'", "no cpd="]),
    ("intra-slice cycle", lambda: declare(
        (("a", msp.Discrete(2)), dict(init=cpd.Table([0.5, 0.5]), cpd=cpd.Table(FLAT, given=["b"]))),
        (("b", msp.Discrete(2)), dict(init=cpd.Table([0.5, 0.5]), cpd=cpd.Table(FLAT, given=["a"])))),
     ["cycle", "a -> b -> a"]),
    ("lag beyond one slice", lambda: declare((("a", msp.Discrete(2)), dict(
        init=cpd.Table([0.5, 0.5]), cpd=cpd.Table(FLAT, given=["a[t-2]"])))), ["'a'", "lag 0 or 1"]),
    ("slice-0 parent missing from slice 0", lambda: declare(
        (("u", msp.Real(1)), dict(cpd=cpd.Gaussian(1.0, given=["y[t-1]"]))),
        (("y", msp.Real(1)), dict(init=cpd.Gaussian(1.0, given=["u"]), cpd=cpd.Gaussian(1.0, given=["u"])))),
     ["'y'", "'u'", "slice 0"]),
    ("real parent of a Table", lambda: declare(X, (("o", msp.Discrete(2)), dict(
        cpd=cpd.Table(np.full((2, 2), 0.5), given=["x"]), observed=True))), ["'o'", "Discrete parents"]),
    ("duplicate node", lambda: declare(H, H), ["'h'", "twice"]),
    ("attractor wrong targets", lambda: declare(X, (("u", msp.Real(2)), dict(cpd=cpd.Attractor(
        np.zeros((3, 3)), given=["x[t-1]", "h"])))), ["'u'", "(num_targets, 2)"]),
    ("attractor action card mismatch", lambda: declare(X, H, (("u", msp.Real(2)), dict(cpd=cpd.Attractor(
        np.zeros((3, 2)), given=["x[t-1]", "h"])))), ["'u'", "Discrete(3)"]),
]


@pytest.mark.parametrize("description, thunk, fragments", BAD, ids=[b[0] for b in BAD])
def test_bad_declarations_name_the_culprit(description, thunk, fragments):
    with pytest.raises(msp.ModelError) as info:
        net = thunk()
        msp.compile(net, particles=10)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, f"{description}: {fragment!r} not in {message!r}"


def test_model_error_is_a_value_error():
    assert issubclass(msp.ModelError, ValueError)


def test_graph_holds_intra_and_inter_slice_edges(targets):
    net = reaching.build(targets)
    net.validate()
    assert net.graph.has_edge("x", "u") and (("cpd", 1) in net.graph.edges["x", "u"]["lags"])
    assert ("cpd", 0) in net.graph.edges["u", "x"]["lags"]
    structure = net.validate()
    assert structure.slice0 == ("c", "i", "x", "z")
    assert structure.step_order == ("c", "i", "u", "x", "z")


def every_family_net():
    net = msp.DBN("all")
    net.node("c", msp.Discrete(2), init=cpd.Table([0.3, 0.7]))
    net.node("i", msp.Discrete(3), init=cpd.Table([[0.2, 0.3, 0.5], [0.6, 0.2, 0.2]], given=["c"]),
             cpd=cpd.Sticky(0.9))
    net.node("k", msp.Discrete(2), init=cpd.Table([0.5, 0.5]), cpd=cpd.Persist())
    net.node("u", msp.Real(2), cpd=cpd.Attractor(np.eye(3, 2), gain=[1.0, 2.0, 0.5], scale=0.3,
                                                 given=["x[t-1]", "i"]))
    net.node("x", msp.Real(2), init=cpd.LinearGaussian([], bias=[0.0, 0.1], scale=0.02),
             cpd=cpd.Kinematic(0.04, 0.005, given=["x[t-1]", "u"]))
    net.node("y", msp.Real(2), cpd=cpd.LinearGaussian([np.array([[1.0, 0.5], [0.0, 1.0]])],
                                                     bias=[[0.0, 0.0], [0.1, 0.1]], scale=[0.1, 0.2],
                                                     given=["x", "k"]))
    net.node("z", msp.Real(2), cpd=cpd.Gaussian(0.01, given=["y"]), observed=True)
    return net


def test_spec_round_trips_every_family(tmp_path):
    net = every_family_net()
    path = net.save(tmp_path / "net.json")
    again = msp.DBN.load(path)
    assert json.dumps(again.to_spec(), sort_keys=True) == json.dumps(net.to_spec(), sort_keys=True)
    z = torch.randn(6, 2) * 0.1
    first = msp.compile(net, particles=50, seed=3).run({"z": z})
    second = msp.compile(again, particles=50, seed=3).run({"z": z})
    assert torch.equal(first.marginal("i"), second.marginal("i"))


def test_fn_cpd_has_no_file_form():
    net = msp.DBN("fn")
    net.node("a", msp.Real(1), init=cpd.Fn(lambda: torch.distributions.Normal(torch.zeros(1), 1.0)))
    with pytest.raises(msp.ModelError, match="'a'.*Fn"):
        net.to_spec()


def test_dot_and_png(tmp_path, targets):
    net = reaching.build(targets)
    dot = net.to_dot()
    assert '"x_0" -> "u_1"' in dot and '"u_1" -> "x_1"' in dot and '"x_1" -> "z_1"' in dot
    path = tmp_path / "graph.png"
    net.draw(path)
    assert path.read_bytes()[:4] == b"\x89PNG"
