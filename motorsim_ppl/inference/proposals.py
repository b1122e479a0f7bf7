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

Both engines hand what a proposal returns to ``checked_proposal`` first: a value of the wrong shape, a
NaN, a discrete value outside its space, a ``log_q`` that is not finite, or a name that is not a latent
node raise ``ModelError`` naming the node and the frame, so a faulty proposal never turns into NaN weights.

Shapes: values ``(B, P, *E)`` (``E`` ``()`` for a discrete node, ``(D,)`` for a real one), ``log_q``
``(B, P)`` float64.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ModelError


@dataclass(frozen=True)
class ProposalTarget:
    """A latent node a proposal may propose in a slice: ``event`` ``()`` (discrete, ``card`` values) or ``(D,)``."""

    name: str
    event: tuple
    card: int | None = None


def checked_proposal(proposal, proposed, t: int, targets: dict, latent: frozenset, fixed: frozenset,
                     shape: tuple) -> dict:
    """``proposed`` ``{name: (value, log_q)}`` checked against ``targets`` (``ProposalTarget`` by name) at frame
    ``t``: ``{name: (value (B, P, *E), log_q (B, P) float64)}``, values expanded to ``shape + event``.

    A latent node outside ``targets`` (absent from this slice: ``u`` at frame 0) is ignored, as the CPDs draw
    the slice; ``fixed`` nodes (spread over their values at frame 0 by the stratified allocation) are an error,
    as is any other name, except for a Pyro guide (``ignores_other_sites``), whose other sample sites are its own.
    """
    if not isinstance(proposed, dict):
        raise ModelError(f"the proposal returned {type(proposed).__name__} at frame {t}; it must return a dict "
                         f"{{node name: (value (B, P, *E), log_q (B, P))}} ({{}} to propose nothing)")
    checked = {}
    for name, entry in proposed.items():
        if name not in targets:
            if name in fixed:
                raise ModelError(f"the proposal proposes node {name!r} at frame 0, which the stratified allocation "
                                 f"spreads over its values; compile with allocation='prior' to propose it")
            if name in latent or getattr(proposal, "ignores_other_sites", False):
                continue
            raise ModelError(f"the proposal returned node {name!r} at frame {t}, which is not a latent node; it "
                             f"can propose {sorted(targets)} at this frame")
        checked[name] = _checked_entry(targets[name], entry, t, shape)
    return checked


def _checked_entry(target: ProposalTarget, entry, t: int, shape: tuple) -> tuple:
    name, expected = target.name, tuple(shape) + target.event
    if not (isinstance(entry, (tuple, list)) and len(entry) == 2):
        raise ModelError(f"the proposal's entry for node {name!r} at frame {t} must be a pair (value, log_q)")
    value, log_q = (torch.as_tensor(x) for x in entry)
    try:   # (B, P) may broadcast (a value shared by a stream's particles); the event dims must be the node's
        if value.dim() != len(expected) or tuple(value.shape[2:]) != target.event:
            raise RuntimeError
        value = value.expand(expected)
    except RuntimeError:
        raise ModelError(f"the proposal's value for node {name!r} at frame {t} has shape {tuple(value.shape)}; "
                         f"expected (B, P, *E) = {expected}") from None
    if target.card is not None:
        if value.is_floating_point() or value.is_complex() or value.dtype == torch.bool:
            raise ModelError(f"the proposal's value for discrete node {name!r} at frame {t} has dtype "
                             f"{value.dtype}; give integers (torch.long) in 0..{target.card - 1}")
        if bool(((value < 0) | (value >= target.card)).any()):
            raise ModelError(f"the proposal's value for discrete node {name!r} at frame {t} lies outside "
                             f"0..{target.card - 1}")
    elif not value.is_floating_point():
        value = value.double()
    elif bool(torch.isnan(value).any()):
        raise ModelError(f"the proposal's value for node {name!r} at frame {t} has NaN entries")
    try:
        log_q = log_q.double().expand(tuple(shape))
    except RuntimeError:
        raise ModelError(f"the proposal's log_q for node {name!r} at frame {t} has shape {tuple(log_q.shape)}; "
                         f"expected (B, P) = {tuple(shape)}") from None
    if not bool(torch.isfinite(log_q).all()):
        raise ModelError(f"the proposal's log_q for node {name!r} at frame {t} is not finite (NaN or infinite): "
                         f"log q must be the finite log-density of the value it proposed")
    return value, log_q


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
    ignores_other_sites = True   # a guide's sample sites not named like a latent node are its own business
