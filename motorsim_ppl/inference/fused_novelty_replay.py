"""The planned bootstrap detector's injections, recorded in a differentiated run and written again in its replay.

Where the detector fires (``fused_novelty.inject``), ``count`` particles of the stream are replaced: every particle
takes a host (systematic thinning of the weights, ``kept`` then ``count`` of them), the injected ones redraw their
actions from ``p(i | c_t)`` and their states from ``N_x = (mu, S)``, the weighted mean and spread of the states
before the injection (``between_moments``), and the weights become ``(1 - mass) / kept`` and ``mass / count``.
The per-node engine (``novelty.rejuvenate``) differentiates that as it does resampling: the hosts' values gathered
by indices held fixed, the redrawn actions integers without gradient, the new weights constants, and the states
drawn pathwise, ``mu + chol(S) eps``, so through ``N_x`` (the particles' values and weights). ``record`` keeps what
the run decided (the streams that fired, the hosts, the weights after it, the actions and states it drew);
``replay`` writes it again on the replayed values: the gather, the recorded actions, ``mu + chol(S) eps`` with
``mu``, ``S`` from the replayed values and weights and ``eps`` recovered from the run's draw (as
``fused_gradient._drawn`` recovers the optimal proposal's).

Shapes: values ``(B, P, *E)`` (the replay's layout), buffers ``(D, B, P)`` real, ``(B, P)`` discrete.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .fused_novelty import between_moments
from .gaussian import psd_factor


@dataclass(frozen=True)
class Injection:
    """One frame's injection: ``fire`` ``(B,)``, ``hosts`` ``(B, P)``, ``kept`` (particles ``kept:`` injected),
    ``log_weights`` ``(B, P)`` after it, ``states`` ``{name: (D, B, P)}`` and ``actions`` ``{name: (B, P)}``
    as drawn."""

    fire: torch.Tensor
    hosts: torch.Tensor
    kept: int
    log_weights: torch.Tensor
    states: dict
    actions: dict


def record(plan, program, track, log_weights, current: dict) -> Injection:
    """What the run's detector did at this frame (after ``novelty_step`` fired), copied from the buffers."""
    num = log_weights.shape[1]
    rows = set(plan.state_rows.tolist())
    states = {name: current[name].clone() for name, (start, stop) in program.real_slots.items()
              if isinstance(name, str) and set(range(start, stop)) <= rows}
    actions = {name: current[name].clone() for _, name, _ in plan.redraws}
    fire = torch.as_tensor(track.fired[-1]).reshape(-1).to(log_weights.device)
    return Injection(fire, track.hosts.clone(), num - plan.detector.injected_count(num), log_weights.clone(), states,
                     actions)


def replay(values: dict, log_weights: torch.Tensor, injection: Injection, gathered) -> tuple[dict, torch.Tensor]:
    """``(values, log_weights)`` after the recorded injection, attached: ``gathered(value, hosts)`` is the replay's
    gather (``fused_gradient._gathered``)."""
    fire, kept = injection.fire, injection.kept
    names = list(injection.states)
    states = torch.cat([values[n].double() for n in names], -1)                      # (B, P, D)
    mu, spread = between_moments(states.permute(2, 0, 1), torch.exp(log_weights))    # (B, D), (B, D, D)
    out = {name: gathered(value, injection.hosts) for name, value in values.items()}
    for name, value in injection.actions.items():
        out[name] = torch.where(fire.unsqueeze(-1), value, out[name])
    run = torch.cat([injection.states[n].permute(1, 2, 0).double() for n in names], -1)[:, kept:]   # (B, M, D)
    factor = psd_factor(spread).unsqueeze(1)                                          # (B, 1, D, D)
    eps = torch.linalg.pinv(factor.detach()) @ (run - mu.detach().unsqueeze(1)).unsqueeze(-1)
    drawn = mu.unsqueeze(1) + (factor @ eps).squeeze(-1)                              # (B, M, D)
    start = 0
    for name in names:
        stop = start + out[name].shape[-1]
        injected = torch.cat([out[name][:, :kept], drawn[..., start:stop].to(out[name].dtype)], 1)
        out[name] = torch.where(fire.reshape(-1, 1, 1), injected, out[name])
        start = stop
    return out, torch.where(fire.unsqueeze(-1), injection.log_weights, log_weights)
