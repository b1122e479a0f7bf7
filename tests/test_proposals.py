"""User proposals: a deliberately poor guide is consistent, if noisier; a Pyro guide plugs in."""
import math

import numpy as np
import pyro
import pyro.distributions as dist
import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl.models import demonstrators, reaching

TARGETS = np.array([[0.3, 0.3], [-0.3, 0.3], [0.0, 0.4]])


def poor_control_proposal(t, previous, frame, generator):
    """Proposes u from a wide zero-mean Gaussian that ignores the goal entirely."""
    if t == 0:
        return {}
    x = previous["x"]
    scale = 1.0
    u = scale * torch.randn(x.shape, generator=generator)
    log_q = torch.distributions.Normal(0.0, scale).log_prob(u).sum(-1).double()
    return {"u": (u, log_q)}


class PoorPyroGuide:
    def init(self, state, obs):
        pass

    def step(self, state, obs):
        pyro.sample("u", dist.Normal(torch.zeros_like(state["x"]), 1.0).to_event(1))


def tv_to_exact(net, clip, **kwargs):
    exact = msp.exact(net).run(clip.observations).marginal("i")
    result = msp.compile(net, **kwargs).run(clip.observations)
    return float(0.5 * (result.marginal("i") - exact).abs().sum(-1).mean()), result


@pytest.mark.parametrize("proposal", [poor_control_proposal, PoorPyroGuide()], ids=["callable", "pyro_guide"])
def test_poor_guide_is_consistent(proposal):
    net = reaching.build(TARGETS)
    clip = demonstrators.human_reach(TARGETS, 1, frames=16, seed=4)
    tv_poor, result = tv_to_exact(net, clip, particles=20000, seed=0, proposal=proposal)
    tv_boot, _ = tv_to_exact(net, clip, particles=20000, seed=0, proposal="bootstrap")
    # Consistency: at 20,000 particles the poor guide's TV is small (bootstrap's is ~0.005 here);
    # it is allowed to be noisier, not wrong.
    assert tv_poor < 0.05, tv_poor
    assert math.isfinite(float(result.log_evidence))
    assert tv_boot <= tv_poor + 0.01


def test_wrong_density_is_caught():
    """Power: a proposal that misreports log_q gives a visibly wrong posterior."""
    def lying(t, previous, frame, generator):
        proposed = poor_control_proposal(t, previous, frame, generator)
        if "u" in proposed:
            u, log_q = proposed["u"]
            proposed["u"] = (u, log_q + 40.0 * u[..., 0].double())  # biased toward negative u_x
        return proposed

    net = reaching.build(TARGETS)
    clip = demonstrators.human_reach(TARGETS, 1, frames=16, seed=4)
    with pytest.warns(msp.DegeneracyWarning, match="ESS below"):   # and the diagnostics say so
        tv, _ = tv_to_exact(net, clip, particles=20000, seed=0, proposal=lying)
    assert tv > 0.05
