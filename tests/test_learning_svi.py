"""msp.fit(engine="svi"): Pyro SVI with an autoguide for models with Fn CPDs (learnable Fn params)."""
import math

import numpy as np
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.models import demonstrators, reaching


def drift(x, a):
    """A nonlinear transition no exact engine covers: x' = x + 0.2 a sin(x) + noise."""
    return torch.distributions.Independent(torch.distributions.Normal(x + 0.2 * a * torch.sin(x), 0.05), 1)


def fn_model(a, scale):
    net = msp.DBN("fn_drift")
    net.node("x", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=1.0),
             cpd=cpd.Fn(drift, given=["x[t-1]"], params={"a": a}))
    net.node("z", msp.Real(1), cpd=cpd.Gaussian(scale, given=["x"]), observed=True)
    return net


def test_fn_params_are_learnable_and_reach_the_callable():
    net = fn_model(msp.Param(0.5), msp.Param(0.3, positive=True))
    assert list(msp.learning.learnable(net)) == ["x.params.a", "z.scale"]
    assert float(net.nodes["x"].cpd.distribution([torch.tensor([[math.pi / 2]])]).mean) == pytest.approx(
        math.pi / 2 + 0.1)
    with pytest.raises(msp.ModelError, match="Fn params must be a dict"):
        cpd.Fn(drift, given=["x[t-1]"], params=[0.5])


def test_svi_moves_an_fn_model_towards_its_data():
    observed = msp.simulate(fn_model(1.5, 0.1), 15, streams=6, seed=1)["z"]
    fit = msp.fit(fn_model(msp.Param(0.5), msp.Param(0.3, positive=True)), {"z": observed}, engine="svi",
                  steps=40, lr=0.05, particles=100)
    assert fit.engine == "svi" and len(fit.history) == 40 and bool(torch.isfinite(fit.history).all())
    assert float(fit.params["z.scale"]) < 0.3 and float(fit.params["x.params.a"]) > 0.5
    assert float(fit.history[-10:].mean()) > float(fit.history[:10].mean())


@pytest.mark.slow
def test_svi_recovers_an_fn_models_parameters():
    observed = msp.simulate(fn_model(1.5, 0.1), 25, streams=16, seed=0)["z"]
    fit = msp.fit(fn_model(msp.Param(0.5), msp.Param(0.3, positive=True)), {"z": observed}, engine="svi",
                  steps=600, lr=0.05)
    assert fit.stopped == "plateau"
    assert float(fit.params["x.params.a"]) == pytest.approx(1.5, rel=0.10)
    assert float(fit.params["z.scale"]) == pytest.approx(0.1, rel=0.10)


def test_svi_with_labels_clamps_the_action():
    layout = demonstrators.layout(2)
    clips = [demonstrators.model_reach(reaching.build(layout, gain=1.6), k % 2, frames=8, seed=k) for k in range(4)]
    z = torch.stack([c.z for c in clips]).double()
    net = reaching.build(layout, gain=msp.Param(1.0), sigma_i=msp.Param(0.3, positive=True))
    with pytest.raises(msp.ModelError, match="discrete latent 'i' cannot be reparameterised .* labels=\\{'i'"):
        msp.fit(net, {"z": z}, engine="svi", steps=2)
    fit = msp.fit(net, {"z": z}, labels={"i": [c.final_goal for c in clips]}, engine="svi", steps=5, particles=50)
    assert len(fit.history) == 5 and bool(torch.isfinite(fit.history).all())


def test_svi_fitted_network_runs_under_smc():
    observed = msp.simulate(fn_model(1.5, 0.1), 10, streams=3, seed=2)["z"]
    fit = msp.fit(fn_model(msp.Param(0.5), msp.Param(0.3, positive=True)), {"z": observed}, engine="svi", steps=3,
                  particles=50)
    result = msp.compile(fit.net, particles=64, seed=0).run({"z": observed[0]})
    assert np.isfinite(float(result.log_evidence))
