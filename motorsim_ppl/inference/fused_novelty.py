"""Novelty detection and rejuvenation on the planned kernels (Dindo, Zambuto & Pezzulo 2011, §2.3, eqs. 4-6).

The per-node engine calls ``NoveltyDetector.apply`` on ``Particles``. Here the compile stage
(``novelty_plan.plan_novelty``) writes down once what a detector reads -- the buffer rows of the
state nodes, the observation model ``z = H x + b + N(0, R)`` as matrices, each action's slice-0
redraw ``p(i | c_t)`` as a flat-CDF kernel -- and the planned engine calls ``novelty_step`` on its
buffers after the frame's weights are normalised, before the summaries and resampling (the
per-node engine's order). One frame:

* the belief in observation space: per particle ``H m + b`` ``(B, P, O)`` with ``m`` the state rows
  of the buffer (sampled values, or the Rao-Blackwellised Kalman means) and covariance
  ``V = H P H^T + R``, where ``P`` is the stream's shared block covariance (0 for sampled states);
* the score: the detector's own ``score(belief, memory)`` (any subclass), or for ``KLNovelty``
  itself eqs. 4-6 on the per-stream moments in float64 NumPy (``kl_score``, the same formulas as
  ``weighted_gaussian``, ``observation_gaussian`` and ``gaussian_kl``; ``tests/test_fused_novelty.py``
  holds the two to 1e-9);
* ``NoveltyDetector.verdict`` and ``conclude``: the firing rule, ``reset`` and the refractory
  memory, the same code as the per-node engine's;
* where it fires, ``inject``: the defensive mixture ``(1 - a) pi_t + a p(i | c_t) N_x`` of
  ``inference/novelty.py`` -- ``P - M`` survivors and ``M`` hosts thinned systematically, the hosts'
  actions redrawn, their states drawn from ``N_x``, weights ``(1 - a) / (P - M)`` and ``a / M``.

Rao-Blackwellised particles share one covariance ``P`` per stream, and an injected particle keeps
it: its Kalman mean is drawn from ``N(mu, S)`` with ``S = sum w (m - mu)(m - mu)^T / (1 - sum w^2)``,
the between-particle part of eq. 4, so that its state law ``N(m_j, P)`` averaged over the draw is
``N(mu, S + P) = N_x`` -- the per-node engine carries ``N_x`` itself as the particle's Gaussian. Both
are proper importance-sampling estimates of the same mixture; sampled states (bootstrap, ``P = 0``)
draw from ``N_x`` exactly as the per-node engine does. The optimal proposal is scored and injected
before its block draw, when the buffers hold the posterior means and every particle of a stream shares
the posterior covariance ``P'``: it is treated as the Rao-Blackwellised case with ``P = P'``, and the
draw after resampling (``fused_resampling.draw_block`` or SQMC's) adds the ``N(0, P')`` part.

Shapes: ``B`` streams, ``P`` particles, ``D`` state dims, ``O`` observation dims; buffers
component-major ``(E + 1, B, P)``; log-weights ``(B, P)`` float64; scores ``(B,)``.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .belief import Belief, gaussian_kl
from .gaussian import sample_gaussian


@dataclass(eq=False)
class NoveltyPlan:
    """What the compile stage hands the planned engine for a detector (no graph, only rows and matrices).

    ``state_rows`` ``(D,)``: buffer rows of the state nodes; ``observation_matrix`` ``H`` ``(O, D)``,
    ``observation_offset`` ``b`` ``(O,)``, ``observation_noise`` ``R`` ``(O, O)`` (float64 torch, with
    NumPy twins); ``observations``: ``(name, dim)`` in the binding's order; ``redraws``: ``(slot, name, fn)``
    per action, ``fn(current, previous, noise)`` writing ``current[name]`` ``(B, M)`` (a
    ``fused_plan.discrete_kernels`` sampler, or a uniform draw); ``fast``: score with ``kl_score``.
    """

    detector: object
    threshold: float
    state_rows: torch.Tensor
    observation_matrix: torch.Tensor
    observation_offset: torch.Tensor
    observation_noise: torch.Tensor
    observations: list
    redraws: list
    fast: bool = False
    rao_blackwell: bool = False
    optimal: bool = False   # the optimal proposal: the states are the block's posterior means until its draw
    # Rao-Blackwellised over a block whose matrices differ across configurations: each particle carries its own
    # covariance ``(B, P, E, E)`` (``GaussianBlock.per_particle``), the belief reads it per particle, and an
    # injected particle's Gaussian becomes ``N_x`` itself, as on the per-node engine (``place_gaussians``).
    per_particle: bool = False
    # The optimal proposal with a varying block: each particle's posterior is its configuration's, and an injected
    # particle is drawn from its Gaussian at once (``draw_injected``); the two slices' blocks, else ``None``.
    blocks: tuple | None = None
    # A detector overriding ``apply`` / ``belief`` (bootstrap; ``fused_hooks.py``): the per-node program it reads
    # and the ``FusedProgram`` whose slots view the buffers as its particles.
    hooks: bool = False
    program: object = None
    kernels: object = None
    # ``novelty=`` not a ``NoveltyDetector``: only its ``apply`` (``fused_hooks.hooked_step``); no rows, no matrices.
    duck: bool = False

    def __post_init__(self):
        self.matrix_np = self.observation_matrix.cpu().numpy()
        self.offset_np = self.observation_offset.cpu().numpy()
        self.noise_np = self.observation_noise.cpu().numpy()
        rows = self.state_rows.cpu().tolist()
        self.state_rows_np = np.asarray(rows, dtype=np.int64)
        # Contiguous rows are read as a view; z = x (reaching) skips the product.
        self.state_span = (rows[0], rows[-1] + 1) if rows and rows == list(range(rows[0], rows[-1] + 1)) else None
        self.identity = (self.matrix_np.shape[0] == self.matrix_np.shape[1]
                         and bool((self.matrix_np == np.eye(len(rows))).all()) and not self.offset_np.any())
        self.covariances = {}   # id(block covariance) -> (that array, V): the block's matrices are memoised too
        self.lists = {}         # id(V) -> (V, V[0] as lists), for ``kl_two``
        # y = T [x; 1] with T = [[H, b], [0, 1]]: moments of the states map to moments of the observation.
        self.transform = np.block([[self.matrix_np, self.offset_np[:, None]],
                                   [np.zeros((1, len(rows))), np.ones((1, 1))]])


@dataclass
class NoveltyTrack:
    """The detector's carried memory and what the frames recorded: scores and fired flags ``(B,)`` per
    frame, injection records, and the frame's hosts ``(B, P)`` (``None`` when nothing fired)."""

    memory: dict | None = None
    scores: list = field(default_factory=list)     # (B,) float64 NumPy per frame
    fired: list = field(default_factory=list)      # (B,) bool NumPy per frame
    records: list = field(default_factory=list)
    hosts: torch.Tensor | None = None
    frames: tuple | None = None   # a whole run's (observation (T, O, B), present (T, B)), from ``sequence_observed``
    # Which of ``novelty_score`` / ``novelty_fired`` a ``novelty=`` that is not a ``NoveltyDetector`` gave on some
    # frame (``fused_hooks.duck_step``; a result has the traces given, as on the per-node engine); ``None``: both.
    given: set | None = None
    # This frame's streams that collapsed (``on_collapse="continue"``; ``None``: none): their observation, which no
    # particle explains, reads as missing, as it does for the filter (``inference/collapse.py``).
    missing: torch.Tensor | None = None

    def traces(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(novelty_score, novelty_fired)`` ``(B, T)`` (a frame's entries are ``(B,)`` arrays or, for one
        stream, Python scalars)."""
        scores = np.stack([np.atleast_1d(np.asarray(s, dtype=np.float64)) for s in self.scores], 1)
        fired = np.stack([np.atleast_1d(np.asarray(f, dtype=bool)) for f in self.fired], 1)
        return torch.from_numpy(scores), torch.from_numpy(fired)


def novelty_step(plan: NoveltyPlan, buffers, t: int, data, log_weights, previous_log_weights, weights, increment,
                 generator, track: NoveltyTrack, weighted_moments=None, square_sum=None) -> bool:
    """Score frame ``t``, inject where the detector fires (in place on ``buffers`` and ``log_weights``);
    whether any stream fired (the caller then recomputes the weights and summaries).

    ``previous_log_weights`` and ``increment`` ``(B,)`` are read by detectors' ``score`` only (``None`` is
    fine for ``KLNovelty``'s own); ``weighted_moments`` ``(B, E + 1, E + 1)`` (the summaries' ``sum w v v^T``
    over the buffer rows) and ``square_sum`` ``(B,)`` (``sum w^2``), where the engine has them, spare the
    planned score its own sums over the particles.
    """
    detector, (streams, num) = plan.detector, log_weights.shape
    real = buffers.real[buffers.index[0]]
    if track.frames is not None:
        observation, present = track.frames[0][t], track.frames[1][t]
    else:
        observation, present = observed(plan, data)
    if track.missing is not None:   # (at 1e200 the score's z z^T overflowed: RuntimeWarnings, then a NaN score)
        present = present & ~track.missing.cpu().numpy()
    V = shared_cov(plan, buffers)
    if plan.fast and real.device.type == "cpu":
        score = kl_score(plan, real.numpy(), weights, observation, present, V, weighted_moments, square_sum)
        memory = dict(track.memory or {})
    else:
        belief = frame_belief(plan, state_means(plan, real).double(), log_weights, previous_log_weights,
                              observation, present, increment, V)
        score, memory = detector.checked_score(detector.score(belief, track.memory), streams)
        score = score.cpu().numpy()
    if isinstance(score, float):
        present = bool(present[0])
    score, fire, since = detector.verdict(score, present, memory, t, plan.threshold)
    fired = bool(fire) if isinstance(score, float) else bool(fire.any())
    count = detector.injected_count(num)
    track.hosts = None
    if fired:
        block = None if plan.blocks is None else plan.blocks[0 if t == 0 else 1]
        # (the optimal proposal's varying block, keyword-only: a shared block takes ``draw_states``)
        varying = {"block": block} if block is not None and block.varies else {}
        track.hosts = inject(plan, buffers, state_means(plan, real).double(), log_weights, weights,
                             torch.as_tensor(fire).reshape(-1).to(log_weights.device), count,
                             detector.injected_mass(), generator, **varying)
    track.memory, records = detector.conclude(memory, score, fire, since, t, count, fired)
    track.scores.append(score)
    track.fired.append(fire)
    track.records.extend(records)
    return fired


def state_means(plan: NoveltyPlan, real: torch.Tensor) -> torch.Tensor:
    """The state rows ``(D, B, P)`` of the value buffer ``(E + 1, B, P)`` (a view where they are contiguous)."""
    span = plan.state_span
    return real[span[0]:span[1]] if span is not None else torch.index_select(real, 0, plan.state_rows.to(real.device))


def sequence_observed(plan: NoveltyPlan, values: dict, present: dict) -> tuple[np.ndarray, np.ndarray]:
    """``observed`` for every frame of a run at once: ``(observation (T, O, B) float64, present (T, B) bool)``
    from the checked sequences ``values[name]`` ``(B, T, D)`` and their masks."""
    observation = np.concatenate([values[name].cpu().numpy().transpose(1, 2, 0) for name, _ in plan.observations], 1)
    masks = np.concatenate([present[name].cpu().numpy().reshape(*present[name].shape[:2], -1)
                            for name, _ in plan.observations], 2)
    return observation.astype(np.float64), masks.all(2).T.copy()


def observed(plan: NoveltyPlan, data) -> tuple[np.ndarray, np.ndarray]:
    """``(observation (O, B) float64, present (B,) bool)`` NumPy: the frame's observed values in the binding's
    order; a stream with any coordinate missing gets no verdict (its values are replaced downstream)."""
    values = [data.values[name].cpu().numpy()[:, :, 0] for name, _ in plan.observations]
    masks = [data.present[name] for name, _ in plan.observations]
    observation = values[0] if len(values) == 1 else np.concatenate(values, 0)
    present = masks[0] if len(masks) == 1 else np.concatenate(masks, 1)
    return observation.astype(np.float64), present.all(1)


def shared_cov(plan: NoveltyPlan, buffers) -> np.ndarray:
    """``V = H P H^T + R`` ``(B or 1, O, O)``: the particles' shared predictive covariance of the observation
    (``P`` the block's carried covariance of the states (Rao-Blackwellised), or this frame's posterior
    covariance the optimal proposal draws from after resampling; ``R`` alone for sampled states)."""
    block_cov = buffers.cov if plan.rao_blackwell else None
    if plan.optimal and getattr(buffers, "posterior", None) is not None:
        block_cov = buffers.posterior.posterior
        if plan.blocks is not None and buffers.block_configs is not None:   # each particle's configuration's
            block_cov = configuration_posterior(buffers)
    if block_cov is None:
        return plan.noise_np[None]
    cached = plan.covariances.get(id(block_cov))
    if cached is not None and cached[0] is block_cov:
        return cached[1]
    rows = plan.state_rows_np
    state_cov = block_cov[..., rows, :][..., rows]                 # (B or 1, [P,] D, D): per particle, or shared
    V = plan.matrix_np @ state_cov @ plan.matrix_np.T + plan.noise_np
    if block_cov.ndim == 4:   # per particle: a new array every frame, never repeated (and large): no memo
        return V
    if len(plan.covariances) >= 4096:
        plan.covariances.clear()
    plan.covariances[id(block_cov)] = (block_cov, V)
    return V


def kl_score(plan: NoveltyPlan, real: np.ndarray, w, observation, present, V, weighted=None,
             square_sum=None) -> np.ndarray:
    """``KLNovelty``'s score (eqs. 4-6) from per-stream moments: ``KL(N_x || N_z)`` ``(B,)`` float64 (a float
    from the one-stream path).

    With ``y = H m + b`` per particle, ``s = sum w``, ``mu = sum w y``:
    ``N_x = (mu, (sum w y y^T - (2 - s) mu mu^T) / (1 - sum w^2) + s V)`` (eq. 4) and
    ``N_z = (z, mean of (y - z)(y - z)^T + V)`` (eq. 5); a missing observation reads as the first
    particle's ``y``, as ``NoveltyDetector.belief`` does (its score is dropped anyway). The sums over the
    particles are the moment matrices of the buffer rows ``[v; 1]`` (``moment_matrices``); the rest is
    ``O x O`` algebra, in Python floats for one stream of 2-D observations seen through ``z = x`` (the
    per-call cost of array code would dominate there). ``w`` ``(B, P)``, ``weighted`` (the engine's
    ``sum w v v^T``) and ``square_sum``: tensors or arrays (one stream's ``square_sum`` may be a float).
    """
    rows, streams, num = real.shape
    size = plan.matrix_np.shape[0]
    if (streams == 1 and size == 2 and plan.identity and plan.state_span is not None and present[0]
            and real.dtype == np.float64 and weighted is not None and square_sum is not None):
        a, e = plan.state_span[0], rows - 1
        values = real[:, 0]                                                           # (E + 1, P), ones last
        Wl, Ul = weighted[0].tolist(), np.dot(values, values.T).tolist()
        score = kl_two((Wl[a][a], Wl[a][a + 1], Wl[a + 1][a + 1], Wl[a][e], Wl[a + 1][e], Wl[e][e]),
                       (Ul[a][a], Ul[a][a + 1], Ul[a + 1][a + 1], Ul[a][e], Ul[a + 1][e]), float(square_sum),
                       cached_list(plan, V), observation[:, 0].tolist(), num)
        if score is not None:
            return score
    w = numpy_of(w)
    weighted = None if weighted is None else numpy_of(weighted)
    weighted, unweighted, square_sum = moment_matrices(real, w, weighted, None if square_sum is None else
                                                       numpy_of(square_sum))
    return kl_arrays(plan, real, weighted, unweighted, square_sum, observation, present, V)


def kl_arrays(plan: NoveltyPlan, real, weighted, unweighted, square_sum, observation, present, V) -> np.ndarray:
    """``kl_score`` over ``B`` streams in NumPy: the moment matrices ``(B, E + 1, E + 1)`` mapped through
    ``T = [[H, b], [0, 1]]``, then eqs. 4-6 with a batched ``slogdet`` and ``solve``."""
    rows, streams, num = real.shape
    size = plan.matrix_np.shape[0]
    index = np.append(plan.state_rows_np, rows - 1)
    T = plan.transform
    W = T @ weighted[:, index][:, :, index] @ T.T                                     # (B, O + 1, O + 1)
    U = T @ unweighted[:, index][:, :, index] @ T.T / num
    S2, mu, total = W[:, :size, :size], W[:, :size, size], W[:, size, size]
    normaliser = np.maximum(1.0 - square_sum, 1e-12)
    cov_x = (S2 - (2.0 - total)[:, None, None] * mu[:, :, None] * mu[:, None, :]) / normaliser[:, None, None] \
        + V * total[:, None, None]
    first = (plan.matrix_np @ real[plan.state_rows_np, :, 0] + plan.offset_np[:, None]).T   # (B, O)
    z = np.where(present[:, None], observation.T, first)
    mean_y = U[:, :size, size]
    cov_z = U[:, :size, :size] - mean_y[:, :, None] * z[:, None, :] - z[:, :, None] * mean_y[:, None, :] \
        + z[:, :, None] * z[:, None, :] + V
    sign, log_det = np.linalg.slogdet(np.stack([cov_z, cov_x]))
    if not (sign > 0).all():   # at the PD edge: the torch formula and its relative jitter
        return gaussian_kl(*(torch.from_numpy(np.ascontiguousarray(a)) for a in (mu, cov_x, z, cov_z))).numpy()
    gap = z - mu
    solved = np.linalg.solve(cov_z, np.concatenate([cov_x, gap[:, :, None]], 2))
    trace = np.trace(solved[:, :, :-1], axis1=1, axis2=2)
    quadratic = (gap * solved[:, :, -1]).sum(1)
    return 0.5 * (log_det[0] - log_det[1] + trace + quadratic - size)


def numpy_of(value) -> np.ndarray:
    """A CPU tensor's NumPy view (arrays and floats as arrays)."""
    return value.numpy() if isinstance(value, torch.Tensor) else np.asarray(value, dtype=np.float64)


def moment_matrices(real: np.ndarray, w: np.ndarray, weighted=None, square_sum=None):
    """``(sum w v v^T, sum v v^T, sum w^2)`` over the particles of the buffer rows ``v`` ``(E + 1, B, P)``
    (the last row ones, so the last column holds ``sum w v`` and ``sum v``), float64: ``(B, E + 1, E + 1)`` twice
    and ``(B,)``. ``weighted`` / ``square_sum``: the engine's own, used where given (float64 buffers)."""
    rows = real.transpose(1, 0, 2)                                                   # (B, E + 1, P)
    if rows.dtype != np.float64:
        rows = rows.astype(np.float64)
    if weighted is None or weighted.dtype != np.float64:
        weighted = (rows * w[:, None, :]) @ rows.transpose(0, 2, 1)
    square_sum = (w * w).sum(1) if square_sum is None else np.asarray(square_sum, dtype=np.float64).reshape(-1)
    return weighted, rows @ rows.transpose(0, 2, 1), square_sum


def kl_two(weighted, unweighted, square_sum: float, V: list, z: list, num: int) -> float | None:
    """``kl_score`` for one stream of 2-D observations in Python floats: ``weighted`` = ``(sum w y0^2,
    sum w y0 y1, sum w y1^2, sum w y0, sum w y1, sum w)``, ``unweighted`` the same sums without ``w`` (but
    ``sum 1``); ``None`` off the positive-definite cone (the array path then jitters)."""
    s00, s01, s11, m0, m1, total = weighted
    u00, u01, u11, y0, y1 = unweighted
    (v00, v01), (_, v11) = V
    normaliser = max(1.0 - square_sum, 1e-12)
    factor = 2.0 - total
    e = (s00 - factor * m0 * m0) / normaliser + v00 * total
    f = (s01 - factor * m0 * m1) / normaliser + v01 * total
    g = (s11 - factor * m1 * m1) / normaliser + v11 * total
    z0, z1 = z
    y0, y1 = y0 / num, y1 / num
    a = u00 / num - 2 * y0 * z0 + z0 * z0 + v00
    b = u01 / num - y0 * z1 - z0 * y1 + z0 * z1 + v01
    c = u11 / num - 2 * y1 * z1 + z1 * z1 + v11
    det_z, det_x = a * c - b * b, e * g - f * f
    if not (a > 0 and det_z > 0 and e > 0 and det_x > 0):
        return None
    d0, d1 = z0 - m0, z1 - m1
    trace = (c * e - 2 * b * f + a * g) / det_z
    quadratic = (c * d0 * d0 - 2 * b * d0 * d1 + a * d1 * d1) / det_z
    return 0.5 * (math.log(det_z) - math.log(det_x) + trace + quadratic - 2.0)


def cached_list(plan: NoveltyPlan, V: np.ndarray) -> list:
    """``V[0]`` as nested lists, memoised on the array (the block's covariance repeats frame after frame)."""
    cached = plan.lists.get(id(V))
    if cached is None or cached[0] is not V:
        if len(plan.lists) >= 4096:
            plan.lists.clear()
        cached = plan.lists[id(V)] = (V, V[0].tolist())
    return cached[1]


def frame_belief(plan: NoveltyPlan, means, log_weights, previous_log_weights, observation, present, increment,
                 V) -> Belief:
    """The ``Belief`` a detector's ``score`` reads, from the buffers' state rows ``means`` ``(D, B, P)`` float64."""
    dim, streams, num = means.shape
    device = means.device
    matrix = plan.observation_matrix.to(device)
    predicted = (matrix @ means.reshape(dim, -1)).reshape(-1, streams, num) \
        + plan.observation_offset.to(device)[:, None, None]
    predicted = predicted.permute(1, 2, 0)                                           # (B, P, O)
    V = torch.from_numpy(np.ascontiguousarray(V)).to(device)
    present_tensor = torch.from_numpy(present).to(device)
    z = torch.where(present_tensor.unsqueeze(-1), torch.from_numpy(observation).to(device).t(), predicted[:, 0])
    V = V if V.dim() == 4 else V.unsqueeze(1).expand(streams, num, *V.shape[1:])   # (per particle, or shared)
    return Belief(log_weights.double(), previous_log_weights.double(), predicted, V, z, present_tensor,
                  increment.double())


def thinned(weights, count: int, generator) -> torch.Tensor:
    """``count`` systematic ancestors ``(B, count)`` on normalised ``weights`` ``(B, P)``
    (``novelty.thin``'s grid ``(j + U) / count``, on the engine's device)."""
    streams, num = weights.shape
    offset = torch.rand(streams, 1, dtype=torch.float64, generator=generator, device=weights.device)
    grid = (torch.arange(count, dtype=torch.float64, device=weights.device) + offset) / count
    cdf = weights.cumsum(1)
    # Round-off can leave cdf[-1] slightly below 1: scale the grid onto [0, cdf[-1]).
    return torch.searchsorted(cdf, grid * cdf[:, -1:], right=True).clamp_max_(num - 1)


def inject(plan: NoveltyPlan, buffers, means, log_weights, weights, fire, count: int, mass: float,
           generator, *, block=None) -> torch.Tensor:
    """Replace ``count`` particles of the streams in ``fire`` by draws from ``p(i | c_t) N_x``, in place on
    the current buffers and ``log_weights``; the host of every particle ``(B, P)``."""
    streams, num = log_weights.shape
    kept, device = num - count, log_weights.device
    hosts = torch.cat([thinned(weights, kept, generator), thinned(weights, count, generator)], 1)
    hosts = torch.where(fire.unsqueeze(-1), hosts, torch.arange(num, device=device).expand(streams, num))
    state_mean, state_spread = between_moments(means, weights)                # (B, D), (B, D, D)
    posterior = configuration_posterior(buffers) if block is not None else None   # before the gather
    # (and each particle's configuration before it: ``block_configs`` may view the discrete buffer, which the gather
    # below overwrites, and ``draw_injected`` gathers it by the hosts itself)
    configs = buffers.block_configs.clone() if block is not None else None
    real, discrete = buffers.real[buffers.index[0]], buffers.discrete[buffers.index[1]]
    real.copy_(torch.gather(real, 2, hosts.expand(real.shape[0], streams, num)))
    if discrete.shape[0]:
        discrete.copy_(torch.gather(discrete, 2, hosts.expand(discrete.shape[0], streams, num)))
    redraw_actions(plan, buffers, fire, kept, generator)
    if plan.per_particle:
        place_gaussians(plan, buffers, real, hosts, fire, kept, weights, state_mean, state_spread)
    elif block is not None:
        draw_injected(plan, buffers, block, posterior, real, hosts, fire, kept, weights, state_mean, state_spread,
                      generator, configs)
    else:
        draw_states(plan, real, fire, kept, count, state_mean, state_spread, generator)
    injected = torch.cat([torch.full((streams, kept), math.log((1 - mass) / kept), dtype=torch.float64,
                                     device=device),
                          torch.full((streams, count), math.log(mass / count), dtype=torch.float64, device=device)], 1)
    log_weights.copy_(torch.where(fire.unsqueeze(-1), injected, log_weights))
    return hosts


def draw_states(plan: NoveltyPlan, real, fire, kept: int, count: int, state_mean, state_spread, generator) -> None:
    """The injected particles' states (rows ``kept:``) drawn from ``N(mu, S)``: ``N_x`` for sampled states; the
    between-particle part of it for Rao-Blackwellised ones, whose shared covariance adds the rest."""
    streams = real.shape[1]
    draw = sample_gaussian(state_mean.unsqueeze(1).expand(streams, count, -1),
                           state_spread.unsqueeze(1).expand(streams, count, *state_spread.shape[1:]), generator)
    rows = real[:, :, kept:]
    new = torch.where(fire[None, :, None], draw.permute(2, 0, 1).to(real.dtype), rows[plan.state_rows])
    rows.index_copy_(0, plan.state_rows, new)


def place_gaussians(plan: NoveltyPlan, buffers, real, hosts, fire, kept: int, weights, state_mean,
                    state_spread) -> None:
    """Per-particle covariances (``plan.per_particle``): every particle takes its host's ``(B, P, E, E)``, and an
    injected one's Gaussian over the states becomes ``N_x = (mu, S + sum w P_states)`` (eq. 4 in state space,
    with the weights and covariances before the injection), uncorrelated with the other rows it keeps from its
    host: ``novelty._place_states``, the per-node engine's rule."""
    rows = plan.state_rows_np
    cov = buffers.cov                                                            # (B, P, E, E) NumPy
    within = np.einsum("bp,bpij->bij", weights.double().cpu().numpy(), cov[:, :, rows][:, :, :, rows])
    state_cov = state_spread.cpu().numpy() + within                              # (B, D, D)
    cov = np.take_along_axis(cov, hosts.cpu().numpy()[:, :, None, None], 1)
    for stream in np.flatnonzero(fire.cpu().numpy()):
        block = cov[stream, kept:]
        block[:, rows, :] = 0.0
        block[:, :, rows] = 0.0
        block[:, rows[:, None], rows[None, :]] = state_cov[stream]
    buffers.cov = cov
    means = real[:, :, kept:]
    new = torch.where(fire[None, :, None], state_mean.t().unsqueeze(-1).to(real.dtype), means[plan.state_rows])
    means.index_copy_(0, plan.state_rows, new)


def configuration_posterior(buffers) -> np.ndarray:
    """Each particle's posterior covariance ``(B, P, E, E)``: its configuration's (``buffers.block_configs``) of the
    varying block's ``(B or 1, C, E, E)``."""
    posterior, configs = buffers.posterior.posterior, buffers.block_configs.cpu().numpy()
    posterior = np.broadcast_to(posterior, (configs.shape[0], *posterior.shape[1:]))
    return np.take_along_axis(posterior, configs[:, :, None, None], 1)


def draw_injected(plan: NoveltyPlan, buffers, block, posterior, real, hosts, fire, kept: int, weights, state_mean,
                  state_spread, generator, configs=None) -> None:
    """The optimal proposal with a varying block: an injected particle's Gaussian is the per-node engine's
    (``novelty._place_states``): over the states ``N_x = (mu, S + sum w P'_states)``, over the block's other rows
    its host's posterior, uncorrelated with the states. It is drawn at once, every latent row of the block, and
    given a configuration ``C`` past the block's, whose posterior and draw factor are zero (``BlockFrame`` copied
    with them appended): the draw after resampling then adds nothing to it or its offspring, whose state law is
    ``N_x`` as on the per-node engine (where offspring draw apart; here they share the point).
    ``posterior`` ``(B, P, E, E)``: each particle's before the injection; ``configs`` ``(B, P)``: each particle's
    configuration before it (``buffers.block_configs`` where not given)."""
    rows = plan.state_rows_np
    within = np.einsum("bp,bpij->bij", weights.double().cpu().numpy(), posterior[:, :, rows][:, :, :, rows])
    state_cov = state_spread.cpu().numpy() + within
    hosts_np, fired_np = hosts.cpu().numpy(), np.flatnonzero(fire.cpu().numpy())
    fired = torch.as_tensor(fired_np, device=real.device)
    cov = np.take_along_axis(posterior, hosts_np[:, :, None, None], 1)[fired_np, kept:]  # (F, M, E, E)
    cov[:, :, rows, :] = 0.0
    cov[:, :, :, rows] = 0.0
    cov[:, :, rows[:, None], rows[None, :]] = state_cov[fired_np, None]
    latent = np.asarray(block.latent_rows)
    mean = real[latent][:, fired, kept:].double().permute(1, 2, 0).clone()             # (F, M, n_l)
    mean[..., _positions(latent, rows)] = \
        state_mean[fired].unsqueeze(1).to(mean.dtype)
    draw = sample_gaussian(mean, torch.from_numpy(np.ascontiguousarray(cov[:, :, latent][:, :, :, latent])),
                           generator)
    target = real[:, fired]
    target[latent, :, kept:] = draw.permute(2, 0, 1).to(real.dtype)
    real[:, fired] = target
    configs = torch.gather(buffers.block_configs if configs is None else configs, 1, hosts)
    extra = buffers.posterior.posterior.shape[1]
    configs[fired, kept:] = extra
    buffers.block_configs = configs
    buffers.posterior = with_zero_configuration(buffers.posterior)


def _positions(latent: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The positions in ``latent`` (buffer rows) of the buffer rows ``rows``."""
    where = {int(row): i for i, row in enumerate(latent)}
    return np.asarray([where[int(row)] for row in rows], dtype=np.int64)


def with_zero_configuration(frame):
    """``frame`` (a varying block's ``BlockFrame``) with one configuration appended whose posterior and draw factor
    are zero: a particle in it is a point the draw leaves alone."""
    def appended(array, module):
        zeros = module.zeros_like(array[:, :1])
        return module.concatenate([array, zeros], 1) if module is np else torch.cat([array, zeros], 1)
    return replace(frame, posterior=appended(frame.posterior, np),
                   posterior_tensor=appended(frame.posterior_tensor, torch),
                   draw_factor=None if frame.draw_factor is None else appended(frame.draw_factor, torch))


def particle_spread(buffers, weights, out: torch.Tensor) -> None:
    """The within-particle spread ``sum_p w_p P_p`` ``(B, E, E)`` into ``out``, from the per-particle covariances
    (after an injection changed them and the weights)."""
    cov = torch.from_numpy(buffers.cov).to(out.device)
    out.copy_(torch.einsum("bp,bpij->bij", weights.double(), cov))


def between_moments(means, weights) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mu (B, D), S (B, D, D))``: the weighted mean of the states ``(D, B, P)`` and their spread with eq. 4's
    ``1 - sum w^2`` normaliser (the whole ``N_x`` for sampled states; Rao-Blackwellised ones add ``P``)."""
    values = means.permute(1, 2, 0)                                                   # (B, P, D)
    mu = (weights.unsqueeze(-1) * values).sum(1)
    centred = values - mu.unsqueeze(1)
    normaliser = (1.0 - (weights * weights).sum(-1)).clamp_min(1e-12)
    return mu, (weights.unsqueeze(-1) * centred).transpose(1, 2) @ centred / normaliser[:, None, None]


def redraw_actions(plan: NoveltyPlan, buffers, fire, kept: int, generator) -> None:
    """The injected particles' actions from their slice-0 CPDs given the host's (already redrawn) parents."""
    current = {name: view[:, kept:] for name, view in buffers.current().items() if isinstance(name, str)}
    for slot, name, fn in plan.redraws:
        old = current[name]
        noise = {name: torch.rand(old.shape, dtype=torch.float64, generator=generator, device=old.device)}
        current[name] = torch.empty_like(old)
        fn(current, {}, noise)
        new = torch.where(fire.unsqueeze(-1), current[name], old)
        buffers.discrete[buffers.index[1], slot, :, kept:] = new
        current[name] = new


def uniform_redraw(name: str, card: int) -> Callable:
    """``fn(current, previous, noise)``: ``current[name] = floor(card u)`` (an action without a usable CPD)."""
    def draw(current, previous, noise):
        torch.floor(noise[name] * card, out=noise[name])
        current[name].copy_(noise[name].long().clamp_max_(card - 1))

    return draw
