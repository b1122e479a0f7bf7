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

On a Gaussian block (``fused_gradient.replay_injected``) the injection is written on the replayed means instead:
Rao-Blackwellised, the blocks carried per particle under gradients (``novelty_plan.differentiated``), an injected
particle's Gaussian becomes ``N_x`` itself (``replay_gaussians``, the per-node engine's ``novelty._place_states``);
with the optimal proposal its posterior mean is drawn from ``N_x``'s between-particle part as the run drew it
(``replay_block``), the block's draw after resampling adding ``P'`` (``fused_gradient._drawn``); with a block varying
across configurations it is drawn at once from its whole Gaussian into a zero-covariance configuration
(``replay_configurations``, ``fused_novelty.draw_injected``).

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
    rows: tuple = ()   # the buffer rows of the states, in the detector's order (``NoveltyPlan.state_rows``)
    # The optimal proposal with a varying block (``fused_novelty.draw_injected``): every real slot's values after
    # the injection ``{name: (D, B, P)}`` (the injected particles' whole block was drawn) and the block's latent rows.
    values: dict | None = None
    latent: tuple = ()


def record(plan, program, track, log_weights, current: dict) -> Injection:
    """What the run's detector did at this frame (after ``novelty_step`` fired), copied from the buffers."""
    num = log_weights.shape[1]
    rows = set(plan.state_rows.tolist())
    states = {name: current[name].clone() for name, (start, stop) in program.real_slots.items()
              if isinstance(name, str) and set(range(start, stop)) <= rows}
    actions = {name: current[name].clone() for _, name, _ in plan.redraws}
    fire = torch.as_tensor(track.fired[-1]).reshape(-1).to(log_weights.device)
    values, latent = None, ()
    if plan.blocks is not None and not plan.hooks:   # (drawn at once, every latent row of the block)
        values = {name: current[name].clone() for name in program.real_slots if isinstance(name, str)}
        block = plan.blocks[0 if len(track.fired) == 1 else 1]
        latent = tuple(int(row) for row in block.latent_rows)
    return Injection(fire, track.hosts.clone(), num - plan.detector.injected_count(num), log_weights.clone(), states,
                     actions, tuple(plan.state_rows.tolist()), values, latent)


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


def replay_block(means: torch.Tensor, discrete: dict, log_weights: torch.Tensor, injection: Injection, slots: dict,
                 gathered) -> tuple[torch.Tensor, dict, torch.Tensor]:
    """The recorded injection on a Gaussian block's replayed particles (Rao-Blackwellised, or the optimal proposal
    before its draw): ``(means (B, P, E), discrete {name: (B, P)}, log_weights (B, P))`` after it, attached.

    The run (``fused_novelty.draw_states``) draws an injected particle's Kalman (or posterior) mean of the states
    from ``N(mu, S)``, the weighted mean and between-particle spread of the means before the injection; the
    stream's shared covariance (``P``, or the optimal proposal's ``P'``) stays as it is and adds the rest of
    ``N_x``. So here: every particle's means gathered by its host, the recorded actions, and the injected states
    ``mu + R eps`` with ``R`` the run's factor of ``S`` (``gaussian.psd_factor``: Cholesky) on the replayed means
    and weights, ``eps`` recovered from the run's draw. Where ``S`` is singular (every particle at one mean: no
    discrete latent tells them apart) the run's draw is ``mu`` plus round-off, and the factor is taken without its
    gradient there (the eigen-factor's derivative is undefined at repeated eigenvalues): the gradient is ``mu``'s.
    ``slots``: the program's ``real_slots`` (which buffer rows hold each recorded state)."""
    fire, kept, rows = injection.fire, injection.kept, list(injection.rows)
    mu, spread = between_moments(means[..., rows].permute(2, 0, 1), torch.exp(log_weights))   # (B, D), (B, D, D)
    means, discrete = gathered(means, injection.hosts), _discrete_after(discrete, injection, gathered)
    run = _rows_of(injection.states, slots, rows)[:, kept:]
    factor = attached_factor(spread).unsqueeze(1)                                             # (B, 1, D, D)
    eps = torch.linalg.pinv(factor.detach()) @ (run - mu.detach().unsqueeze(1)).unsqueeze(-1)
    drawn = mu.unsqueeze(1) + (factor @ eps).squeeze(-1)                                      # (B, M, D)
    injected = means.clone()
    injected[:, kept:, rows] = drawn.to(means.dtype)
    means = torch.where(fire.reshape(-1, 1, 1), injected, means)
    return means, discrete, torch.where(fire.unsqueeze(-1), injection.log_weights, log_weights)


def attached_factor(spread: torch.Tensor) -> torch.Tensor:
    """``psd_factor(spread)`` ``(..., D, D)``, attached where Cholesky succeeds; the eigen-factor, detached,
    elsewhere (a singular spread, whose eigen-factor has no derivative at repeated eigenvalues). Also the factor
    ``fused_hooks_replay`` writes a hook's draws again with."""
    _, info = torch.linalg.cholesky_ex(spread.detach())
    regular = (info == 0)[..., None, None]
    if bool(regular.all()):
        return torch.linalg.cholesky(spread)
    eye = torch.eye(spread.shape[-1], dtype=spread.dtype).expand_as(spread)
    chol = torch.linalg.cholesky(torch.where(regular, spread, eye))
    return torch.where(regular, chol, psd_factor(spread.detach()))


def _discrete_after(discrete: dict, injection: Injection, gathered) -> dict:
    """The discrete values ``{name: (B, P)}`` gathered by the injection's hosts, the recorded actions where it fired."""
    discrete = {name: gathered(value, injection.hosts) for name, value in discrete.items()}
    for name, value in injection.actions.items():
        if name in discrete:
            discrete[name] = torch.where(injection.fire.unsqueeze(-1), value.to(discrete[name].dtype), discrete[name])
    return discrete


def _rows_of(values: dict, slots: dict, rows: list) -> torch.Tensor:
    """``(B, P, len(rows))``: the buffer rows ``rows`` of the recorded slot values ``{name: (D, B, P)}``."""
    where = {row: (name, row - start) for name, (start, stop) in slots.items() if name in values
             for row in range(start, stop)}
    return torch.stack([values[where[row][0]][where[row][1]] for row in rows], -1).double()


def _hosts_and_n_x(means: torch.Tensor, cov: torch.Tensor, discrete: dict, log_weights: torch.Tensor,
                   injection: Injection, gathered) -> tuple:
    """What both block replays of an injection share: ``(means, cov, discrete)`` gathered by the injection's hosts
    (the recorded actions written where it fired) and the injected Gaussian ``N_x = (mu, S + sum w P_states)`` placed
    on the states' rows, the other rows the host's, uncorrelated: ``centred (B, P, E)``, ``placed (B, P, E, E)``
    (the weights, means and covariances before the injection), attached."""
    rows = list(injection.rows)
    streams, num, size = means.shape
    cov = cov.expand(streams, num, size, size)
    weights = torch.exp(log_weights)
    mu, spread = between_moments(means[..., rows].permute(2, 0, 1), weights)                 # (B, D), (B, D, D)
    state_cov = spread + torch.einsum("bp,bpij->bij", weights, cov[:, :, rows][:, :, :, rows])
    means, cov = gathered(means, injection.hosts), gathered(cov, injection.hosts)
    discrete = _discrete_after(discrete, injection, gathered)
    scatter = torch.zeros(size, len(rows), dtype=cov.dtype)
    scatter[rows, torch.arange(len(rows))] = 1.0
    keep = 1.0 - scatter.sum(-1)                                                              # (E,)
    placed = cov * keep[:, None] * keep[None, :] + (scatter @ state_cov @ scatter.T).unsqueeze(1)
    centred = means * keep + (mu @ scatter.T).unsqueeze(1).to(means.dtype)
    return means, cov, discrete, centred, placed


def replay_configurations(means: torch.Tensor, cov: torch.Tensor, discrete: dict, log_weights: torch.Tensor,
                          injection: Injection, slots: dict, gathered) -> tuple:
    """The optimal proposal's injection with a block varying across configurations (``fused_novelty.draw_injected``):
    ``(means (B, P, E), cov (B, P, E, E), discrete, log_weights)`` after it, attached. ``cov``: each particle's
    configuration's posterior ``P'`` (``fused_gradient.moments``).

    An injected particle's Gaussian is the per-node engine's, ``N_x = (mu, S + sum w P'_states)`` over the states
    (the weights and posteriors before the injection), its host's posterior over the block's other latent rows,
    uncorrelated; the run draws it at once, every latent row, and gives the particle a zero-covariance
    configuration, so the draw after resampling adds nothing to it or its offspring. Here the draw is written again
    as ``m + R eps`` (``R`` the run's factor of that covariance, ``eps`` recovered from the run's values) and the
    particle's ``P'`` set to zero (``fused_gradient._drawn`` leaves it alone)."""
    fire, kept, latent, num = injection.fire, injection.kept, list(injection.latent), means.shape[1]
    means, cov, discrete, centred, placed = _hosts_and_n_x(means, cov, discrete, log_weights, injection, gathered)
    centre = centred[:, kept:, latent]                                                        # (B, M, n_l)
    factor = attached_factor(placed[:, kept:][..., latent, :][..., latent])                   # (B, M, n_l, n_l)
    run = _rows_of(injection.values, slots, latent)[:, kept:]
    eps = torch.linalg.pinv(factor.detach()) @ (run - centre.detach()).unsqueeze(-1)
    injected = means.clone()
    injected[:, kept:, latent] = (centre + (factor @ eps).squeeze(-1)).to(means.dtype)
    chosen = fire.unsqueeze(-1) & (torch.arange(num) >= kept)                                 # (B, P)
    means = torch.where(chosen.unsqueeze(-1), injected, means)
    cov = torch.where(chosen[..., None, None], torch.zeros((), dtype=cov.dtype), cov)
    return means, cov, discrete, torch.where(fire.unsqueeze(-1), injection.log_weights, log_weights)


def replay_gaussians(means: torch.Tensor, cov: torch.Tensor, discrete: dict, log_weights: torch.Tensor,
                     injection: Injection, gathered) -> tuple[torch.Tensor, torch.Tensor, dict, torch.Tensor]:
    """The recorded injection on Rao-Blackwellised particles that carry their own covariances (``per_particle``):
    ``(means (B, P, E), cov (B, P, E, E), discrete, log_weights)`` after it, attached.

    As the run (``fused_novelty.place_gaussians``) and the per-node engine (``novelty._place_states``) write it:
    every particle takes its host's mean and covariance, and an injected one's Gaussian over the states becomes
    ``N_x = (mu, S + sum w P_states)`` -- the weighted mean and between-particle spread of the means, plus the
    weighted covariances, all before the injection -- uncorrelated with the other rows it keeps from its host. No
    draw: the gradient reaches ``N_x`` through the replayed means, covariances and weights."""
    fire, kept, num = injection.fire, injection.kept, means.shape[1]
    means, cov, discrete, centred, placed = _hosts_and_n_x(means, cov, discrete, log_weights, injection, gathered)
    injected = torch.arange(num) >= kept                                                      # (P,)
    chosen = fire.unsqueeze(-1) & injected                                                    # (B, P)
    means = torch.where(chosen.unsqueeze(-1), centred, means)
    cov = torch.where(chosen[..., None, None], placed, cov)
    return means, cov, discrete, torch.where(fire.unsqueeze(-1), injection.log_weights, log_weights)
