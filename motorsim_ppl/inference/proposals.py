"""User proposals: any callable, or a Pyro guide, proposing latents of a slice.

The built-in proposals live in the slice programs (``"bootstrap"``: the CPDs;
``"optimal"``: the linear-Gaussian block given the observation). A user
proposal is a callable::

    proposal(t, previous, frame, generator) -> {name: (value, log_q)}

``previous`` holds the previous slice's particle values ``{name: (B, P, *E)}``
(empty at ``t = 0``), ``frame`` the observations ``{name: (value (B, *E), present)}`` with
``present`` ``(B,)`` for a discrete node and ``(B, D)`` for a real one (per-coordinate missing data).
It returns, for the latent nodes it proposes, values ``(B, P, *E)`` and their
proposal log-density ``(B, P)``; the engine weights by ``p / q`` and draws the
nodes it did not propose from their CPDs. At ``t = 0`` ``previous`` is empty, so
the particle count ``P`` is not in it: give the callable a ``num_particles``
attribute (an instance of a class with ``__call__``) and ``msp.compile`` sets it
to ``P`` (``docs/guides/proposal.md``). ``PyroGuide`` adapts an object with
``init(state, obs)`` / ``step(state, obs)`` (the guides of ``pyro.infer.SMCFilter``).
"""
from __future__ import annotations

import torch


class PyroGuide:
    """A Pyro guide as a proposal: its ``pyro.sample`` sites named like latent nodes are proposed.

    The guide runs inside ``pyro.plate("particles", B * P, dim=-1)`` with
    ``state[name]`` the previous slice's values flattened to ``(B * P, *E)`` and
    ``obs`` one frame's ``{name: value}`` broadcast to ``(B * P, *E)``.
    Randomness comes from the filter's generator, so runs stay reproducible.
    """

    def __init__(self, guide):
        if not (hasattr(guide, "init") and hasattr(guide, "step")):
            raise TypeError("PyroGuide needs an object with init(state, obs) and step(state, obs)")
        self.guide = guide

    def __call__(self, t, previous, frame, generator):
        import pyro
        import pyro.poutine as poutine

        if not frame:
            return {}
        batch = next(iter(frame.values()))[0].shape[0]
        num = next(iter(previous.values())).shape[1] if previous else self.num_particles
        state = {name: value.reshape(batch * num, *value.shape[2:]) for name, value in previous.items()}
        obs = {name: value.repeat_interleave(num, 0) for name, (value, _) in frame.items()}
        seed = int(torch.randint(0, 2**62, (), generator=generator))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            with pyro.plate("particles", batch * num, dim=-1):
                method = self.guide.init if t == 0 else self.guide.step
                trace = poutine.trace(method).get_trace(state, obs)
        proposed = {}
        for name, site in trace.nodes.items():
            if site["type"] != "sample" or site["is_observed"]:
                continue
            value = site["value"]
            log_q = site["fn"].log_prob(value)
            proposed[name] = (value.reshape(batch, num, *value.shape[1:]), log_q.reshape(batch, num).double())
        return proposed

    num_particles = 1
