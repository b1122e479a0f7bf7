"""The gradient of the planned filters' log-evidence (Rao-Blackwellised, optimal, bootstrap), by replaying a run.

``msp.fit(engine="smc")`` maximises ``log Z_hat(theta)`` with the engine's random numbers held fixed
(common random numbers) and the resampling indices held fixed (``learning/fit.py`` says what that gradient
is). On the planned kernels the run itself stays as it is -- in place on fixed buffers, its few-row
covariance algebra in NumPy -- and goes under ``torch.no_grad()``, recording per frame the discrete
configuration ``k`` of every particle's block and the ancestors of the streams that resampled
(``Recorder``). ``log Z_hat`` is then a smooth function of the block's matrices (``A``, ``b[k]``, ``Q``
from ``block_plan.plan_block``, still attached to the fitted Params) and of the initial log-weights, and
``replay`` computes it again in torch, frame by frame, for all particles at once:

    Sigma = A P A^T + Q,  S = Sigma_oo,  K = Sigma_lo S^-1,  P' = Sigma_ll - K Sigma_ol        (per stream)
    mu = A m + b[k],  r = z - mu_o,  m' = mu_l + K r,  log p(z | k, m) = -1/2 r^T S^-1 r - 1/2 log|2 pi S|
    log_w += log p;  increment = logsumexp_p log_w;  log_w -= increment;  resampled: m <- m[a], log_w = -log P

with missing coordinates given a unit row in ``S`` and a zero residual (the engine's rule). The discrete
draws are held fixed (they have no reparameterisation, as on the per-node engine), so the replay is the
per-node engine's autograd graph in law; its value is the run's evidence to round-off (the tests check it).

The optimal proposal replays the same algebra with ``P = 0`` and writes each block draw again pathwise (``replay``);
real inputs go where the engine has them (``previous_values``, ``with_input_slots``), and so does a real observed node
read at ``[t-1]``, whose slot the block pins (``pinned``); a block whose matrices differ
across configurations, or whose covariance is carried per particle, runs per particle (``moments``); the
planned detector's injections are written again on the replayed block (``replay_injected``). The bootstrap filter
has no block: ``replay_slices`` rebuilds its values from the recorded normals and discrete draws on
the CPDs themselves (``compiler/fused_replay.py``).

Shapes: ``B`` streams, ``P`` particles, ``E`` real rows of the value buffer, ``n`` block coordinates
(``n_l`` latent, ``n_o`` observed); means ``(B, P, E)``, covariances ``(B, 1, E, E)`` (one per stream) or
``(B, P, E, E)`` (one per particle), all float64.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from .collapse import replayed_normalisation, replayed_total
from .fused_block import DIAGONAL_FLOOR, GaussianBlock, observed_block_values
from .fused_hooks_replay import hook_record
from .fused_novelty_replay import replay as replay_injection
from .fused_novelty_replay import replay_block as replay_block_injection
from .fused_novelty_replay import replay_configurations, replay_gaussians
from .fused_state import frame_data


@dataclass
class Recorder:
    """What a run decided, per frame: ``configs[t]`` ``(B, P)`` (``None``: the block has one configuration),
    ``ancestors[t]`` ``(B, P)`` or ``None`` (no stream resampled) and ``resampled[t]`` ``(B,)`` bool."""

    configs: list = field(default_factory=list)
    ancestors: list = field(default_factory=list)
    resampled: list = field(default_factory=list)
    noise: list = field(default_factory=list)     # bootstrap: each real latent's normals {name: (D, B, P)}
    moved: list = field(default_factory=list)     # optimal: the rows read at [t-1] after the frame's draw (E, B, P)
    drawn: list = field(default_factory=list)     # bootstrap: each discrete latent's values {name: (B, P)}

    preserve: str | None = None                   # the preserved node (``resampling.preserving``), if any
    log_weights: list = field(default_factory=list)   # with ``preserve``: the log-weights after each frame (B, P)

    proposed: list = field(default_factory=list)  # a user proposal's {name: (value, log_q)} per frame
    # bootstrap: each real node drawn by its own CPD's ``sample`` (``fused_callable.py``: ``Fn``, a user's family),
    # {name: (the seed's uniform, the values (D, B, P))}
    called: list = field(default_factory=list)
    collapsed: list = field(default_factory=list)   # on_collapse="continue": the streams that collapsed (B,) bool
    injected: dict = field(default_factory=dict)    # bootstrap, novelty=: frame -> ``fused_novelty_replay.Injection``
    hooks: object = None   # bootstrap, a detector's own code: its calls (``fused_hooks_replay.HookRecord``)

    def draws(self, part, noise: dict, current: dict, program, proposed: dict | None = None) -> None:
        """The kernels' draws of one frame: copies, since the buffers are written again next frame."""
        self.noise.append({name: noise[name].clone() for name in part.noise_rows})
        self.drawn.append({name: current[name].clone() for name in program.discrete_slots})
        self.called.append({name: (float(noise[name].reshape(-1)[0]), current[name].clone())
                            for name in part.uniform_rows if name in program.real_slots})
        if proposed is not None:
            self.proposed.append({name: (v.clone(), q.clone()) for name, (v, q) in proposed.items()})

    def frame(self, resample, ancestors, streams: int, device) -> None:
        flags = torch.as_tensor(resample, device=device).reshape(-1).expand(streams).clone()
        self.resampled.append(flags)
        self.ancestors.append(None if ancestors is None else ancestors.clone())


class Moments(NamedTuple):
    """One frame's block algebra, differentiable in the block's matrices and the carried covariance.

    Leading dimensions ``(B, 1)`` where a stream's particles share the matrices and the covariance, ``(B, P)`` where
    each particle has its own (a block varying across configurations, or a covariance carried per particle). ``A_l``
    / ``A_o`` are the block's own ``(n_., E)`` where they are shared by every particle."""

    A_l: torch.Tensor       # (n_l, E) or (B, P, n_l, E): the latent rows' weights on the [t-1] values
    A_o: torch.Tensor       # (n_o, E) or (B, P, n_o, E): the observed rows'
    b_l: torch.Tensor       # (B, P, n_l): each particle's configuration's offset
    b_o: torch.Tensor       # (B, P, n_o)
    gain: torch.Tensor      # K (B, 1 | P, n_l, n_o)
    inverse: torch.Tensor   # S^-1 (B, 1 | P, n_o, n_o)
    log_det: torch.Tensor   # log|2 pi S| of the present coordinates (B, 1 | P)
    cov: torch.Tensor       # P' in buffer rows (B, 1 | P, E, E)


def moments(block: GaussianBlock, configs, previous_cov: torch.Tensor | None, present: np.ndarray,
            shape: tuple) -> Moments:
    """``Sigma = A P A^T + Q`` conditioned on the present observed coordinates (``present`` ``(B, n_o)``): the
    engine's algebra (``GaussianBlock.moments``, there in square-root form) per stream, configuration or particle.
    ``configs`` ``(B, P)`` each particle's configuration (``None``: one); ``previous_cov`` the carried covariance
    ``(B, 1 | P, E, E)`` (``None``: ``P = 0``, the optimal proposal's sampled previous slice, or frame 0). Where the
    block varies, each particle takes its configuration's ``A`` and ``Q``; the engine computes those per
    configuration, and per particle they are the same numbers."""
    # A slice whose block reads no fitted Param (slice 0 of the reaching model: the gain acts from frame 1) has none.
    A, offsets, Q = block.torch_form or tuple(torch.from_numpy(m) for m in (block.A, block.offsets, block.Q))
    index = torch.zeros(shape, dtype=torch.long) if configs is None else configs
    if A.dim() == 3:   # varying: (C, n, E), (C, n, n) -> each particle's (B, P, n, E), (B, P, n, n)
        A, Q = A[index], Q[index]
    sigma = Q if previous_cov is None else A @ previous_cov @ A.transpose(-1, -2) + Q
    sigma = sigma.expand(shape[0], 1, *sigma.shape) if sigma.dim() == 2 else sigma
    latent, observed = torch.as_tensor(block.latent), torch.as_tensor(block.observed)
    mask = torch.as_tensor(present, dtype=torch.float64).unsqueeze(1)                 # (B, 1, n_o)
    both = mask.unsqueeze(-1) * mask.unsqueeze(-2)
    S = sigma[..., observed, :][..., observed] * both + torch.diag_embed(1.0 - mask)   # missing: a unit row
    lo = sigma[..., latent, :][..., observed] * mask.unsqueeze(-2)
    chol = _observation_factor(S)
    inverse = torch.cholesky_inverse(chol)
    gain = lo @ inverse
    posterior = sigma[..., latent, :][..., latent] - gain @ lo.transpose(-1, -2)
    posterior = 0.5 * (posterior + posterior.transpose(-1, -2))
    log_det = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1) + math.log(2 * math.pi) * mask.sum(-1)
    # Each particle's configuration's offsets (B, P, n_.), taken from the small (n_., C) tables.
    b_l, b_o = offsets[latent].T[index], offsets[observed].T[index]
    return Moments(A[..., latent, :], A[..., observed, :], b_l, b_o, gain, inverse, log_det, _placed(posterior, block))


def _observation_factor(S: torch.Tensor) -> torch.Tensor:
    """``chol(S)`` as the run factors it: an observed coordinate that nothing random reaches (a zero row and column
    of ``S``) gets the width ``fused_block.DIAGONAL_FLOOR`` instead of a singular factorisation."""
    floor = DIAGONAL_FLOOR ** 2
    diagonal = torch.diagonal(S, dim1=-2, dim2=-1)
    if bool((diagonal < floor).any()):
        S = S + torch.diag_embed(torch.clamp(floor - diagonal.detach(), min=0.0))
    return torch.linalg.cholesky(S)


def _scatter(block: GaussianBlock) -> torch.Tensor:
    """``(E, n_l)``: column ``j`` the unit vector of block latent coordinate ``j``'s buffer row."""
    rows = torch.as_tensor(block.latent_rows)
    scatter = torch.zeros(block.size, len(rows), dtype=torch.float64)
    scatter[rows, torch.arange(len(rows))] = 1.0
    return scatter


def _placed(posterior: torch.Tensor, block: GaussianBlock) -> torch.Tensor:
    """``(..., n_l, n_l)`` into the latent rows of a zero ``(..., E, E)`` (out of place: it stays differentiable)."""
    scatter = _scatter(block)
    return scatter @ posterior @ scatter.T


def _times(matrix: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """``matrix @ v`` for every particle's ``v`` in ``vectors`` ``(B, P, m)``: ``matrix`` ``(k, m)`` shared by all,
    ``(B, 1, k, m)`` one per stream (one batched product each) or ``(B, P, k, m)`` one per particle."""
    if matrix.dim() == 2:
        return vectors @ matrix.T
    if matrix.shape[1] == 1:   # (squeeze, not [:, 0]: its backward is a view, a select's fills a zero tensor)
        return vectors @ matrix.squeeze(1).transpose(-1, -2)
    return (matrix @ vectors.unsqueeze(-1)).squeeze(-1)


@dataclass
class Replayed:
    """The replayed particles between frames, as the engine's buffers hold them: ``log_weights`` ``(B, P)``, the
    real values ``means`` ``(B, P, E)`` (``None`` before frame 0: Kalman means, or the optimal proposal's draws),
    the covariance ``cov`` ``(B, 1 | P, E, E)`` (Rao-Blackwellisation carries it), the values ``discrete``
    ``{name: (B, P)}`` of the discrete nodes the observed ones read."""

    log_weights: torch.Tensor
    means: torch.Tensor | None = None
    cov: torch.Tensor | None = None
    discrete: dict = field(default_factory=dict)


def replay(program, recorder: Recorder, frames, streams: int, num_particles: int, sequence=None) -> torch.Tensor:
    """The run's log-evidence increments ``(B, T)`` float64, differentiable in the planned block's matrices and
    the initial log-weights (``program.initial_log_weights``): the Rao-Blackwellised filter, or the optimal
    proposal (``program.method``). Each frame as the engine runs it: the block weighs and updates the particles
    (``weigh_block``), the observed discrete nodes outside it add their densities (``discrete_densities``), the
    weights are normalised, the particles follow the run's ancestors (``follow_ancestors``), and the optimal proposal
    draws the block's rows read at ``[t-1]`` (``_drawn``). ``sequence``: the checked ``(values, present)``."""
    optimal = program.method == "optimal"
    shape = (streams, num_particles)
    particles = Replayed(program.initial_log_weights.expand(*shape))
    increments = []
    for t, data in enumerate(frames):
        block = (program.first if t == 0 else program.step).block
        before = particles.means   # the buffer's values at [t-1]: the carried draws, the inputs' slots
        collapsed = recorder.collapsed[t] if recorder.collapsed else None
        means, cov, log_likelihood, known = weigh_block(program, block, data, recorder.configs[t], particles,
                                                        shape, collapsed)
        if program.replay is not None:
            particles.discrete, densities = discrete_densities(program, t, recorder, sequence, particles.discrete,
                                                               before, shape)
            log_likelihood = log_likelihood + densities
        previous_log_weights = particles.log_weights
        log_weights, normaliser = replayed_normalisation(particles.log_weights, log_likelihood, collapsed)
        increments.append(normaliser + data.constant)
        particles.log_weights, particles.means, particles.cov = log_weights, means, cov
        if recorder.hooks is not None:   # the detector's own apply, called again (``fused_hooks_replay``)
            recorder.hooks.replay_gaussians(t, particles, previous_log_weights, increments[-1])
        if t in recorder.injected:   # the detector fired: its injection written again (``fused_novelty_replay``)
            replay_injected(program, particles, recorder.injected[t])
        follow_ancestors(particles, recorder, t)
        if optimal and block.carried_rows:
            particles.means = _drawn(block, particles.means, particles.cov, recorder.moved[t], known)
    return torch.stack(increments, 1)


def replay_injected(program, particles: Replayed, injection) -> None:
    """The planned detector's injection at this frame, in place on the replayed particles: Rao-Blackwellised the
    injected particles' Gaussians become ``N_x`` (``replay_gaussians``, the blocks carried per particle), with the
    optimal proposal their posterior means are drawn from ``N_x``'s between-particle part (``replay_block``)."""
    if program.method == "rao_blackwell":
        particles.means, particles.cov, particles.discrete, particles.log_weights = replay_gaussians(
            particles.means, particles.cov, particles.discrete, particles.log_weights, injection, _gathered)
    elif injection.values is not None:   # a varying block: drawn at once into a zero configuration
        particles.means, particles.cov, particles.discrete, particles.log_weights = replay_configurations(
            particles.means, particles.cov, particles.discrete, particles.log_weights, injection, program.real_slots,
            _gathered)
    else:
        particles.means, particles.discrete, particles.log_weights = replay_block_injection(
            particles.means, particles.discrete, particles.log_weights, injection, program.real_slots, _gathered)


def weigh_block(program, block: GaussianBlock, data, configs, particles: Replayed, shape: tuple,
                collapsed: torch.Tensor | None = None):
    """One frame of the block for every particle: ``(means (B, P, E), cov, log p(z | particle) (B, P), known)``.

    Given the ``[t-1]`` values ``x`` (``previous_values``: the carried rows, this frame's real inputs), each
    particle's configuration ``k``: ``mu = A x + b[k]``, ``r = z - mu_o`` (zero where missing), ``m' = mu_l + K r``,
    ``log p = -1/2 r^T S^-1 r - 1/2 log|2 pi S|``. The optimal proposal's previous values are sampled (``P = 0``);
    Rao-Blackwellisation carries the covariance. A pinned observed node takes its value (``pinned``: ``known``, its
    rows), and the inputs their slots (``with_input_slots``), as in the engine's buffer. A stream that ``collapsed``
    ``(B,)`` in the run observes nothing here, as the run's block took it (the frame counts as missing)."""
    present, z = observed_block_values(block, data)                                # (B, n_o), (B, n_o, 1)
    if collapsed is not None:
        present = present & ~collapsed.cpu().numpy()[:, None]
    z = torch.where(torch.as_tensor(present).unsqueeze(-1), z, torch.zeros((), dtype=torch.float64))
    carried = particles.cov if program.method == "rao_blackwell" else None
    algebra = moments(block, configs, carried, present, shape)
    mu_l, mu_o = algebra.b_l, algebra.b_o                                          # (B, P, n_l), (B, P, n_o)
    previous = previous_values(program, particles.means, data, *shape)
    if previous is not None:
        mu_l, mu_o = mu_l + _times(algebra.A_l, previous), mu_o + _times(algebra.A_o, previous)
    residual = (z.transpose(1, 2) - mu_o) * torch.as_tensor(present, dtype=torch.float64).unsqueeze(1)
    latent_means = mu_l + _times(algebra.gain, residual)
    log_likelihood = -0.5 * (_times(algebra.inverse, residual) * residual).sum(-1) - 0.5 * algebra.log_det
    latent_means, cov, known = pinned(block, present, z, latent_means, algebra.cov)
    means = with_input_slots(program, latent_means @ _scatter(block).T, data)
    return means, cov, log_likelihood, known


def discrete_densities(program, t: int, recorder: Recorder, sequence, discrete: dict, before, shape: tuple):
    """``(discrete values {name: (B, P)}, log p (B, P))`` of the observed discrete nodes outside the block at frame
    ``t`` (``program.replay``, ``compiler/fused_replay.BootstrapReplay(discrete_only=True)``): at the run's discrete
    values, and at the real values the engine's buffer held at ``[t-1]`` (``real_values``: ``before``)."""
    observation = {n: (v[:, t], sequence[1][n][:, t]) for n, v in sequence[0].items()}
    return program.replay.frame(t, {**discrete, **real_values(program, before)}, recorder.drawn[t], {}, observation,
                                shape)


def follow_ancestors(particles: Replayed, recorder: Recorder, t: int) -> None:
    """Frame ``t``'s resampling as the run took it, in place: each stream's values, covariances and discrete values
    gathered by the recorded ancestors (the identity where a stream kept its particles, or SQMC's Hilbert order), the
    weights reset (``after_resampling``). Nothing where no stream resampled."""
    flags, ancestors = recorder.resampled[t], recorder.ancestors[t]
    if ancestors is None:
        return
    particles.means, particles.cov = _gathered(particles.means, ancestors), _gathered(particles.cov, ancestors)
    particles.discrete = {name: _gathered(value, ancestors) for name, value in particles.discrete.items()}
    particles.log_weights = after_resampling(particles.log_weights, ancestors, flags, recorder, t)


def pinned(block: GaussianBlock, present: np.ndarray, z: torch.Tensor, latent_means: torch.Tensor,
           cov: torch.Tensor):
    """``GaussianBlock.pin`` in the replay: a pinned coordinate (an observed node read at ``[t-1]``, whose slot the
    block writes: ``compiler/fused_observed.py``) present this frame takes its observed value ``z`` ``(B, n_o, 1)``
    (data: no gradient) and a zero row and column of the posterior covariance ``cov`` ``(B, 1 | P, E, E)``; where
    it is missing it stays the block's posterior, as a latent coordinate. Returns ``(latent_means (B, P, n_l), cov,
    known)``, ``known`` the pinned-and-present buffer rows ``(B, E)`` bool (``None``: the block pins nothing)."""
    if block.pinned is None or not len(block.pinned):
        return latent_means, cov, None
    streams = present.shape[0]
    here = torch.zeros(streams, len(block.latent_rows), dtype=torch.bool)
    values = torch.zeros(streams, len(block.latent_rows), dtype=torch.float64)
    known = torch.zeros(streams, block.size, dtype=torch.bool)
    for latent, observed in block.pinned:
        here[:, latent] = torch.as_tensor(present[:, observed])
        values[:, latent] = z[:, observed, 0]
        known[:, block.latent_rows[latent]] = here[:, latent]
    latent_means = torch.where(here.unsqueeze(1), values.unsqueeze(1), latent_means)
    keep = (~known).double()[:, None, :]                                                # (B, 1, E)
    return latent_means, cov * keep.unsqueeze(-1) * keep.unsqueeze(-2), known


def _drawn(block: GaussianBlock, means: torch.Tensor, cov: torch.Tensor, run: torch.Tensor,
           known: torch.Tensor | None = None) -> torch.Tensor:
    """The optimal proposal's draw ``m'[a] + chol(P'_cc) eps`` of the carried rows (those read at ``[t-1]``), ``eps``
    recovered from the run's values ``run`` ``(E, B, P)`` as ``chol(P'_cc)^-1 (x_run - m'[a])`` (the same for the
    i.i.d. draw and SQMC's ``Phi^-1`` points): the run's draw to round-off, attached to the block's matrices. The
    per-node engine draws the block from the factor of its whole posterior, whose leading rows (the buffer's first)
    are this factor. ``known`` ``(B, E)``: pinned rows holding an observed value (zero row and column of ``cov``),
    factored as ``GaussianBlock.draw_factor`` factors them (a unit there, then its column zeroed: the draw adds
    nothing)."""
    rows = block.carried_rows
    carried = cov[..., rows, :][..., rows]                                              # (B, 1 | P, d, d)
    fixed = None if known is None else known[:, rows].double()                            # (B, d)
    if fixed is not None:
        carried = carried + torch.diag_embed(fixed.unsqueeze(1))
    # A particle in the injection's zero configuration (``fused_novelty.draw_injected``): a point the draw leaves alone.
    point = (carried.detach() == 0).flatten(-2).all(-1)                                  # (B, 1 | P)
    if bool(point.any()):
        carried = carried + torch.diag_embed(point.double().unsqueeze(-1).expand(*point.shape, len(rows)))
    else:
        point = None
    factor, info = torch.linalg.cholesky_ex(carried)
    if bool((info != 0).any()):   # at the PD edge (a zero-noise row): the run's relative jitter (carried_factor)
        trace = torch.diagonal(carried, dim1=-2, dim2=-1).sum(-1)[..., None, None]
        factor = torch.linalg.cholesky(carried + 1e-12 * trace * torch.eye(len(rows), dtype=carried.dtype))
    centre = means[..., rows]
    drawn = run[rows].permute(1, 2, 0).double()                                         # (B, P, d)
    eps = torch.linalg.solve_triangular(factor.detach(), (drawn - centre.detach()).unsqueeze(-1), upper=False)
    if fixed is not None:
        factor = factor * (1.0 - fixed)[:, None, None, :]
    if point is not None:
        factor = factor * (~point).double()[..., None, None]
    drawn = centre + (factor @ eps).squeeze(-1)
    if rows == list(range(len(rows))):   # (the usual layout: the carried rows lead the buffer)
        return torch.cat([drawn, means[..., len(rows):]], -1)
    means = means.clone()
    means[..., rows] = drawn
    return means


def previous_values(program, means: torch.Tensor | None, data, streams: int, num: int) -> torch.Tensor | None:
    """The ``[t-1]`` values the block reads ``(B, P, E)``: the carried means (``None`` at frame 0), with this
    frame's real inputs in the rows ``FusedEngine.with_inputs`` writes them into (zeros elsewhere at frame 0)."""
    if not program.block_inputs:
        return means
    values = torch.zeros(streams, num, program.real_size, dtype=torch.float64) if means is None else means.clone()
    for name, start, stop in program.block_inputs:
        values[..., start:stop] = data.values[name].permute(1, 2, 0).double()    # (D, B, 1) -> (B, 1, D)
    return values


def real_values(program, means: torch.Tensor | None) -> dict:
    """``{name: (B, P, D)}``: each real slot's rows of ``means`` ``(B, P, E)`` (``{}`` before frame 0), the values an
    observed discrete node reads at ``[t-1]`` (``compiler/fused_replay.BootstrapReplay``): with the optimal
    proposal the block's draws, written again pathwise, as the engine's buffer holds them."""
    if means is None:
        return {}
    return {name: means[..., start:stop] for name, (start, stop) in program.real_slots.items() if isinstance(name, str)}


def with_input_slots(program, means: torch.Tensor, data) -> torch.Tensor:
    """``means`` with each real input's slot holding this frame's value, as the engine's buffer does (a block that
    reads the input at ``[t-1]`` reads it there next frame)."""
    slots = [(program.real_slots[n], n) for n in program.inputs
             if program.observed_real.get(n) and n in program.real_slots]
    if not slots:
        return means
    means = means.clone()
    for (start, stop), name in slots:
        means[..., start:stop] = data.values[name].permute(1, 2, 0).double()
    return means


def replay_slices(slices, initial_log_weights, recorder: Recorder, values: dict, present: dict, streams: int,
                  num_particles: int) -> torch.Tensor:
    """The bootstrap run's log-evidence increments ``(B, T)`` float64 replayed from its records, differentiable in
    the CPDs' Params: ``slices.frame`` (``compiler/fused_replay.BootstrapReplay``) rebuilds each frame's values
    from the recorded normals and discrete values and gives ``log p(z_t | particle)``; the weights are normalised
    and, where a stream resampled, the values gathered by the recorded ancestors and the weights reset to
    ``1 / P`` (the per-node engine's estimator: no gradient through the ancestors). A stream that did not
    resample takes its (identity, or SQMC's Hilbert-ordered) ancestors with its weights."""
    log_weights = initial_log_weights.expand(streams, num_particles)
    shape, previous, increments = (streams, num_particles), {}, []
    for t in range(len(recorder.resampled)):
        frame = {name: (value[:, t], present[name][:, t]) for name, value in values.items()}
        current, log_likelihood = slices.frame(t, previous, recorder.drawn[t], recorder.noise[t], frame, shape,
                                               recorder.proposed[t] if recorder.proposed else None,
                                               recorder.called[t])
        before = log_weights
        log_weights, normaliser = replayed_normalisation(log_weights, log_likelihood,
                                                         recorder.collapsed[t] if recorder.collapsed else None)
        increments.append(normaliser)
        if t in recorder.injected:   # the detector fired: its injection written again (``fused_novelty_replay``)
            current, log_weights = replay_injection(current, log_weights, recorder.injected[t], _gathered)
        if recorder.hooks is not None:   # the detector's own apply, called again (``fused_hooks_replay``)
            current, log_weights = recorder.hooks.replay(t, current, log_weights, before, normaliser)
        flags, ancestors = recorder.resampled[t], recorder.ancestors[t]
        if ancestors is not None:
            current = {name: _gathered(value, ancestors) for name, value in current.items()}
            log_weights = after_resampling(log_weights, ancestors, flags, recorder, t)
        previous = current
    return torch.stack(increments, 1)


def after_resampling(log_weights: torch.Tensor, ancestors: torch.Tensor, flags: torch.Tensor, recorder: Recorder,
                     t: int) -> torch.Tensor:
    """The log-weights after frame ``t``'s resampling ``(B, P)``: ``-log P`` where a stream resampled (or, with
    ``preserve``, ``preserved_log_weights``), a stream's own weights taken by its ancestors elsewhere (the identity,
    or SQMC's Hilbert order)."""
    num = log_weights.shape[1]
    fresh = torch.full_like(log_weights, -math.log(num))
    if recorder.preserve is not None:
        fresh = preserved_log_weights(log_weights, ancestors, recorder.drawn[t][recorder.preserve],
                                      recorder.log_weights[t])
    return torch.where(flags.unsqueeze(-1), fresh, torch.gather(log_weights, 1, ancestors))


def preserved_log_weights(log_weights: torch.Tensor, ancestors: torch.Tensor, labels: torch.Tensor,
                          run: torch.Tensor) -> torch.Tensor:
    """``resampling.preserving``'s offspring weights, ``m_k / c_k`` of each offspring's label ``k`` normalised, as the
    per-node engine differentiates them: through the label masses ``m_k`` (the counts ``c_k``, integers, have no
    gradient). ``c_k`` is the number of offspring of label ``k`` (systematic within labels gives each its count);
    a stream where that is not the run's weights (``run`` ``(B, P)``: preserving's uniform fallback, when the live
    labels outnumber the particles) takes the run's, without gradient."""
    labels = labels.long()
    cards = int(labels.max()) + 1
    streams = labels.shape[0]
    mass = torch.zeros(streams, cards, dtype=torch.float64).scatter_add(1, labels, torch.softmax(log_weights, -1))
    offspring = torch.gather(labels, 1, ancestors)
    counts = torch.zeros(streams, cards, dtype=torch.float64).scatter_add_(
        1, offspring, torch.ones(offspring.shape, dtype=torch.float64))
    log_new = torch.log(torch.gather(mass, 1, offspring)) - torch.log(torch.gather(counts, 1, offspring))
    log_new = log_new - torch.logsumexp(log_new, -1, keepdim=True)
    tolerance = 1e-9 if run.dtype == torch.float64 else 1e-5   # a float32 run's weights round at ~1e-7
    run = run.double()
    same = ((log_new.detach() - run).abs() <= tolerance * (1.0 + run.abs())).all(-1, keepdim=True)
    return torch.where(same, log_new, run)


def _gathered(value: torch.Tensor, ancestors: torch.Tensor) -> torch.Tensor:
    """``value[b, ancestors[b, p]]`` for ``(B, P, *E)`` values; one shared by the particles (an input, a stream's
    covariance ``(B, 1, E, E)``) as it is."""
    if value.shape[1] == 1 or value.stride(1) == 0:
        return value
    index = ancestors.reshape(*ancestors.shape, *([1] * (value.dim() - 2))).expand(*ancestors.shape, *value.shape[2:])
    return torch.gather(value, 1, index)


def run_with_gradient(engine, observations: dict, progress: bool = False):
    """``engine.run`` under ``torch.no_grad()``, recording its decisions, then its log-evidence replayed with the
    gradient of the fitted Params (``replay``); the rest of the ``FilterResult`` (marginals, means, ESS) as run."""
    engine.recorder = Recorder(preserve=engine.preserve, hooks=hook_record(engine))
    try:
        with torch.no_grad():
            result = engine.run(observations, progress)
        recorder = engine.recorder
    finally:
        engine.recorder = None
    values, present, streams, _, _ = engine.program.sequence_fn(observations)
    if recorder.hooks is not None:
        recorder.hooks.start()
    if engine.program.method == "bootstrap":
        increments = replay_slices(engine.program.replay, engine.program.initial_log_weights, recorder, values,
                                   present, streams, engine.num_particles)
    else:
        increments = replay(engine.program, recorder, frame_data(engine.program, values, present), streams,
                            engine.num_particles, (values, present))
    result.log_evidence_increments, result.log_evidence_total = increments, replayed_total(increments)
    return result
