"""Detectors that run their own code on a model whose Gaussian block reads no discrete node.

The model: a goal ``g`` that only a discrete cue reads, and a real ``pos`` that reads no discrete node. A detector
overriding ``apply()`` is handed the whole frame, the cue too, as on the per-node engine.
"""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import motorsim_ppl as msp
from motorsim_ppl import cpd
from motorsim_ppl.inference import novelty
from motorsim_ppl.inference.fused import FusedEngine
from motorsim_ppl.inference.smc import SMCEngine

FORCED = dict(threshold=-math.inf, fraction=0.3, refractory=4, mass=0.05, actions="g", states="pos")
PRIOR = [0.3, 0.3, 0.4]


def free(observation: str = "plain", cue: bool = True, goal: str = "sticky"):
    """``g`` (``Sticky`` or ``Persist``), a discrete ``cue`` observed given ``g`` (``cue=True``), ``pos`` a random walk
    that reads no discrete node, observed as ``obs``: ``Gaussian(given=[pos])`` (``"plain"``) or reading
    ``pos[t-1]`` too (``"lag"``: no planned form for the detector)."""
    net = msp.DBN("free-block")
    net.node("g", msp.Discrete(3), init=cpd.Table(PRIOR), cpd=cpd.Sticky(0.9) if goal == "sticky" else cpd.Persist())
    if cue:
        net.node("cue", msp.Discrete(3), observed=True,
                 cpd=cpd.Table([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]], given=["g"]))
    net.node("pos", msp.Real(1), init=cpd.LinearGaussian([], bias=[0.0], scale=0.3),
             cpd=cpd.LinearGaussian([0.9], bias=[0.1], scale=0.1, given=["pos[t-1]"]))
    if observation == "lag":
        model = cpd.LinearGaussian([1.0, 0.5], bias=[0.0], scale=0.2, given=["pos", "pos[t-1]"])
    else:
        model = cpd.Gaussian(0.2, given=["pos"])
    net.node("obs", msp.Real(1), cpd=model, observed=True)
    return net


def observations(net, streams: int, dtype=torch.float64) -> dict:
    data = msp.simulate(net, 40, streams=streams, seed=5)
    return {name: value.to(dtype) if value.is_floating_point() else value for name, value in data.items()
            if net.nodes[name].observed}


@dataclasses.dataclass
class Recording(novelty.KLNovelty):
    """Overrides ``apply()``: keeps every frame it is handed."""

    frames: list = dataclasses.field(default_factory=list)

    def apply(self, program, particles, log_weights, frame, *args, **kwargs):
        self.frames.append(dict(frame))
        return super().apply(program, particles, log_weights, frame, *args, **kwargs)


@pytest.mark.filterwarnings("ignore::motorsim_ppl.errors.DegeneracyWarning")
@pytest.mark.parametrize("method", ["bootstrap", "optimal"])
def test_a_hook_is_handed_every_observed_node_as_on_the_per_node_engine(method):
    """The cue measures no state, yet the per-node engine hands ``apply`` the whole frame, and the default belief
    checks it (``program.checked_frame``): the planned hooks once handed only the state's observations and raised
    ``no observations for observed node(s) ['cue']`` (bootstrap, optimal). The same values, missing ones as NaN /
    -1 (the per-node engine's as ``(value, present)``)."""
    options = dict(proposal="bootstrap", rao_blackwellize=False) if method == "bootstrap" else (
        dict(proposal="optimal", rao_blackwellize=False) if method == "optimal" else dict(rao_blackwellize=True))
    data = observations(free(), 2)
    data["cue"][0, 3] = -1   # a missing cue
    data["obs"][1, 4] = math.nan
    engines = []
    for compile_ in (msp.compile, msp.compile_reference):
        hook = Recording(**FORCED)
        smc = compile_(free(), particles=50, seed=0, novelty=hook, dtype=torch.float64, **options)
        smc.run(data)
        engines.append((type(smc.engine), hook.frames))
    (planned, frames), (reference, expected) = engines
    assert planned is FusedEngine and reference is SMCEngine
    assert len(frames) == len(expected) == 40
    for frame, checked in zip(frames, expected):
        assert sorted(frame) == sorted(checked) == ["cue", "obs"]
        for name, (value, present) in checked.items():   # (the per-node engine hands the checked frame)
            want = value.masked_fill(~present, -1 if name == "cue" else math.nan)
            assert torch.equal(frame[name].nan_to_num(7.0), want.nan_to_num(7.0)), name
