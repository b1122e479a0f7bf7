"""Detectors that override the per-node engine hooks ``apply()`` / ``belief()``, run on the planned buffers.

A ``NoveltyDetector`` subclass may replace ``apply(program, particles, log_weights, frame, generator, state,
log_increment=)`` (the whole detect-and-rejuvenate step) or ``belief(...)`` (what its score reads), both written
against the per-node engine's ``smc.Particles``. For the bootstrap filter every particle is a point, so the
buffers say everything those hooks can read or write: ``hooked_step`` views the buffers as ``Particles``
(``{name: (B, P, *E)}``), hands the detector the per-node program it was bound to (``NoveltyPlan.program``,
for ``binding`` and ``checked_frame``), the frame's observations and a ``FilterState`` carrying the previous
weights and the detector's memory, and writes the particles and weights it returns back into the buffers.

The Rao-Blackwellised filter's hooks read and return a Gaussian per particle (``Particles.gaussian``, mean
``(B, P, N)`` and covariance ``(B, P, N, N)`` over its latent real nodes, ``Particles.layout``), and the default
rejuvenation gives an injected particle ``N_x`` as its own covariance. Under such a detector the compile stage
plans its blocks ``per_particle`` (``novelty_plan.carry_per_particle``: the covariance ``(B, P, E, E)`` is
carried and resampled with the particles), so the buffers hold a Gaussian per particle too: the view's Gaussian
is the latent real rows of the value buffer and of ``Buffers.cov``, and what the hook returns is written back
into both. With the optimal proposal the hooks see the posterior means and each particle's configuration's
``P'`` (the blocks stacked per configuration); its block is drawn after resampling with one covariance per
configuration, so a particle whose returned covariance is not its configuration's is drawn at once into a zero
configuration that draw leaves alone (``write_back_optimal``).

A ``novelty=`` that is not a ``NoveltyDetector`` (any object with ``binding`` and ``apply``: ``novelty_plan.duck_plan``)
runs the same way, taken as the per-node engine takes it (``duck_step``): it is handed every observed and input node
of the frame, its particles and weights are always written back, and its whole ``info`` is carried to the next
frame's ``state.info`` (the per-node engine hands a step the previous step's info).

Shapes: buffers ``(E + 1, B, P)`` real and ``(N, B, P)`` discrete; particle values ``(B, P, *E)``;
log-weights ``(B, P)`` float64.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .fused_novelty import configuration_posterior, with_zero_configuration
from .gaussian import sample_gaussian
from .smc import FilterState, Particles


def buffer_particles(program, buffers) -> Particles:
    """The current buffers as the per-node engine's ``Particles``: views ``(B, P, *E)`` by node; Rao-Blackwellised,
    the latent real nodes as the carried Gaussian instead (``gaussian_rows``), copies."""
    real, discrete = buffers.real[buffers.index[0]], buffers.discrete[buffers.index[1]]
    values = {name: real[a:b].permute(1, 2, 0) for name, (a, b) in program.real_slots.items()}
    values.update({name: discrete[j] for name, j in program.discrete_slots.items()})
    values.update({name: torch.zeros_like(discrete[0] if discrete.shape[0] else real[0], dtype=torch.long)
                   for name in program.constants})
    optimal = program.method == "optimal" and buffers.block_configs is not None
    if program.method != "rao_blackwell" and not optimal:
        return Particles(values)
    layout, rows = gaussian_rows(program)
    mean = real[rows].permute(1, 2, 0).double().clone()                              # (B, P, N)
    carried = configuration_posterior(buffers) if optimal else buffers.cov   # (the optimal proposal: P' by config)
    cov = torch.from_numpy(np.ascontiguousarray(carried[:, :, rows][:, :, :, rows])).to(mean.device)
    values = {name: value for name, value in values.items() if name not in layout}
    return Particles(values, (mean, cov), layout)


def gaussian_rows(program) -> tuple[dict, list]:
    """``(layout {node: slice of the Gaussian's vector}, buffer rows)`` of the latent real nodes (not inputs,
    not observed nodes' slots): those a Rao-Blackwellised particle carries as its Gaussian."""
    layout, rows = {}, []
    for name, (a, b) in program.real_slots.items():
        if name in program.real_dims:
            layout[name] = slice(len(rows), len(rows) + b - a)
            rows.extend(range(a, b))
    return layout, rows


def write_back(program, buffers, particles: Particles, hosts=None, generator=None) -> None:
    """Copy the values (and, Rao-Blackwellised, the Gaussians) a hook returned into the current buffers
    (constants stay 0); with the optimal proposal, ``write_back_optimal``."""
    real, discrete = buffers.real[buffers.index[0]], buffers.discrete[buffers.index[1]]
    if program.method == "optimal" and particles.gaussian is not None:
        write_back_optimal(program, buffers, particles, hosts, generator)
    if program.method == "rao_blackwell":
        _, rows = gaussian_rows(program)
        mean, cov = particles.gaussian
        real[rows] = mean.permute(2, 0, 1).to(real.dtype)
        buffers.cov[:, :, np.asarray(rows)[:, None], np.asarray(rows)[None, :]] = cov.double().cpu().numpy()
    for name, (a, b) in program.real_slots.items():
        if name in particles.values:
            real[a:b].copy_(particles.values[name].permute(2, 0, 1))
    for name, j in program.discrete_slots.items():
        discrete[j].copy_(particles.values[name])


def write_back_optimal(program, buffers, particles: Particles, hosts, generator) -> None:
    """The optimal proposal's Gaussians a hook returned, before the block's draw after resampling: every particle's
    mean goes into its latent rows and it takes its host's configuration (``hosts`` ``(B, P)``, the hook's
    ``novelty_ancestors``; ``None``: its own). A particle whose covariance is not that configuration's ``P'`` (an
    injected one: ``N_x``, or whatever the hook returned) is drawn from its Gaussian at once and given a
    configuration past the block's whose posterior and draw factor are zero, so the draw after resampling leaves
    it and its offspring alone (``fused_novelty.draw_injected``, the default rule's own path): each particle's law
    is the per-node engine's, which draws it after resampling."""
    real = buffers.real[buffers.index[0]]
    _, rows = gaussian_rows(program)
    configs = buffers.block_configs if hosts is None else torch.gather(buffers.block_configs, 1, hosts)
    posterior = buffers.posterior.posterior
    posterior = np.broadcast_to(posterior, (configs.shape[0], *posterior.shape[1:]))
    own = np.take_along_axis(posterior, configs.cpu().numpy()[:, :, None, None], 1)[:, :, rows][:, :, :, rows]
    mean, cov = particles.gaussian
    moved = moved_particles(cov, torch.from_numpy(np.ascontiguousarray(own)))   # (B, P)
    if bool(moved.any()):
        mean = mean.double().clone()
        mean[moved] = sample_gaussian(mean[moved], cov.double()[moved].to(mean.device), generator)
        configs = torch.where(moved.to(configs.device), posterior.shape[1], configs)
        buffers.posterior = with_zero_configuration(buffers.posterior)
    real[rows] = mean.permute(2, 0, 1).to(real.dtype)
    buffers.block_configs = configs


def moved_particles(cov: torch.Tensor, own: torch.Tensor) -> torch.Tensor:
    """``(B, P)``: the particles whose returned covariance is not their configuration's ``P'`` (``own``, float64).

    Equal up to the round-off of the dtype the hook returned it in (a float32 copy of ``P'`` is ``P'``): exact
    equality took every particle of a hook that hands back float32 covariances for moved, drawing it before
    resampling, so that its offspring shared one draw.
    """
    cov = cov.cpu()
    tolerance = 4 * torch.finfo(cov.dtype).eps * own.abs().flatten(2).amax(-1)
    return ~((cov.double() - own).abs().flatten(2).amax(-1) <= tolerance)   # (NaN: moved)


def frame_of(plan, data, missing: torch.Tensor | None = None) -> dict:
    """The frame as the per-node engine hands it to a detector's ``apply``: every observed and input node (the
    program's ``checked_frame`` asks for all of them, those that do not measure the states too), ``{name: (B, D)}``
    with NaN where missing, discrete ``(B,)`` with -1; the ``missing`` streams ``(B,)`` (a collapsed frame's) have
    every observed node missing, as on the per-node engine."""
    frame = {}
    for name, real in plan.kernels.observed_real.items():
        if not real:
            value, absent = data.values[name][:, 0], data.absent.get(name)              # (B,)
            frame[name] = value if absent is None else value.masked_fill(absent.reshape(-1), -1)
            continue
        value = data.values[name][..., 0].t()                                       # (B, D)
        present = data.present.get(name)
        if present is not None:
            value = value.masked_fill(~torch.as_tensor(present, device=value.device), math.nan)
        frame[name] = value
    if missing is not None:
        rows = missing.to(next(iter(frame.values())).device) if frame else missing
        for name, value in frame.items():   # (every node of the frame, as ``SMC._as_missing`` masks them)
            fill = math.nan if value.is_floating_point() else -1
            frame[name] = value.masked_fill(rows.reshape(-1, *([1] * (value.dim() - 1))), fill)
    return frame


def hooked_step(plan, buffers, t: int, data, log_weights, previous_log_weights, weights, increment, generator,
                track, weighted_moments=None, square_sum=None) -> bool:
    """``novelty_step`` for a detector with its own ``apply`` / ``belief``: the hook runs on the buffers viewed
    as ``Particles``; what it returns goes back into them. Whether any stream fired."""
    detector, kernels, (streams, num) = plan.detector, plan.kernels, log_weights.shape
    carried = {} if track.memory is None else dict(track.memory) if plan.duck else {"novelty_memory": track.memory}
    state = FilterState(t=t, streams=streams, num_particles=num, particles=None,
                        log_weights=previous_log_weights.clone(), log_evidence=torch.zeros(streams),
                        generator_state=None, info=carried)
    particles, new_log_weights, info = detector.apply(plan.program, buffer_particles(kernels, buffers),
                                                      log_weights.clone(), frame_of(plan, data, track.missing),
                                                      generator, state, log_increment=increment)
    if plan.duck:
        return duck_step(plan, buffers, log_weights, particles, new_log_weights, info, track, generator)
    fire = torch.as_tensor(info["novelty_fired"]).reshape(-1).expand(streams)
    fired = bool(fire.any())
    track.hosts = None
    if fired:
        track.hosts = info["novelty_ancestors"].to(log_weights.device)
        write_back(kernels, buffers, particles, track.hosts, generator)
        log_weights.copy_(new_log_weights)
    track.memory = info["novelty_memory"]
    track.scores.append(np.asarray(torch.as_tensor(info["novelty_score"]).double().reshape(-1).cpu()))
    track.fired.append(np.asarray(fire.cpu()))
    track.records.extend(info["injections"])
    return fired


def duck_step(plan, buffers, log_weights, particles, new_log_weights, info: dict, track, generator=None) -> bool:
    """What a ``novelty=`` that is not a ``NoveltyDetector`` returned, taken as the per-node engine takes it: the
    particles and weights always, its ``info`` carried whole to the next frame's ``state.info`` (a key it does not
    give reads as the per-node results fill it: no score, not fired, no injections, no hosts). ``True``: the
    caller summarises again."""
    streams = log_weights.shape[0]
    hosts = info.get("novelty_ancestors")
    track.hosts = None if hosts is None else torch.as_tensor(hosts).to(log_weights.device)
    write_back(plan.kernels, buffers, particles, track.hosts, generator)
    log_weights.copy_(new_log_weights)
    track.memory = dict(info)
    score = info.get("novelty_score", math.nan)
    track.scores.append(np.asarray(torch.as_tensor(score).double().reshape(-1).expand(streams).cpu()))
    track.fired.append(np.asarray(torch.as_tensor(info.get("novelty_fired", False)).reshape(-1).expand(streams).cpu()))
    track.records.extend(info.get("injections", []))
    track.given = (track.given or set()) | {key for key in ("novelty_score", "novelty_fired") if key in info}
    return True
