"""A linear-Gaussian block on planned kernels: the optimal proposal and Rao-Blackwellisation with one
covariance per stream (or per stream and configuration, or per particle: below).

The compile stage (``compiler/block_plan.plan_block``) writes a slice's real nodes as one block
``y = A x_prev + b[k] + e``, ``e ~ N(0, Q)`` (``A``, ``Q`` shared by every discrete
configuration ``k`` of the block's discrete parents; only the offset ``b`` depends on ``k``).
Given ``x_prev ~ N(m, P)`` per particle with ``P`` the same for every particle of a stream
(``P = 0`` for sampled values: the optimal proposal; the carried Kalman covariance:
Rao-Blackwellisation, where it stays shared because nothing but the mean depends on ``k``):

    Sigma = A P A^T + Q,  S = Sigma_oo,  K = Sigma_lo S^-1,  P' = Sigma_ll - K Sigma_ol     (per stream)
    m'    = m_l + K (z - m_o),  log p(z | k, m) = -1/2 |W (z - m_o)|^2 - log|L| - n_o/2 log 2 pi

with ``m_. = A_. m + b_.[k]``, ``L = chol(S)``, ``W = L^-1``. The covariance algebra runs once
per stream per frame in float64 NumPy (a few 6 x 6 matrices); the particles see two batched
matrix products. Missing observed coordinates get an identity row in ``S`` and zero rows
elsewhere, so they neither weigh nor update.

Where ``A`` or ``Q`` differ across the configurations (mode-indexed weights, noise per discrete
value: the block "varies"), the same algebra runs on ``(B, C)`` stacks, one set of matrices per
stream and configuration, and each particle gathers its configuration's (``apply_varying_block``):
every configuration's product ``(C, rows, E) @ (E, P)`` at once, then one gather, as the bootstrap
kernels apply mode-indexed weights. The covariance is then per configuration, so it stays a few
small matrices only where a particle's configuration is known from the stream and ``k`` alone:
with the optimal proposal (``P = 0``), or with Rao-Blackwellisation over static discrete parents
(``compiler/block_plan.plan_blocks`` keys both slices' blocks by them: the carried covariance is
``(B, C, E, E)``). The summaries' within-particle spread is then the mixture
``sum_k W_k P'_k`` (``W_k`` the weight of the particles in configuration ``k``). Rao-Blackwellised over
a parent that switches, a particle's covariance depends on its path of configurations: the block is
``per_particle``, and from the second frame the algebra runs on ``(B, P)`` stacks (``block_frame``;
the covariance ``(B, P, E, E)`` travels with the particles through resampling).

Shapes: ``B`` streams, ``P`` particles, ``E`` latent real rows of the value buffer, block
latent rows ``n_l``, observed rows ``n_o``, ``C`` configurations of the discrete parents.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from .fused_buffers import Workspace, is_large


@dataclass
class GaussianBlock:
    """One slice's block: ``A`` ``(n, E)``, ``offsets`` ``(n, C)``, ``Q`` ``(n, n)`` float64 NumPy, in block order
    (``A`` ``(C, n, E)`` and ``Q`` ``(C, n, n)`` where they differ across the configurations: ``varies``).

    ``latent`` / ``observed``: block positions of the latent and the observed coordinates;
    ``latent_rows``: the value-buffer row of each latent coordinate; ``observations``: ``(name, dim)``
    of the observed nodes in block order; ``config``: ``fn(current, previous) -> (B, P)`` index of the
    discrete parents' configuration (``None``: one configuration).
    """

    A: np.ndarray
    offsets: np.ndarray
    Q: np.ndarray
    latent: np.ndarray
    observed: np.ndarray
    latent_rows: list
    observations: list
    config: Callable | None
    size: int                     # E: latent real rows of the buffer
    carried: int = 0              # rows below this are read as [t-1]: the optimal proposal draws those
    noise_factor: np.ndarray | None = None   # (n, n) with noise_factor @ noise_factor.T = Q (derived when absent)
    # Rao-Blackwellised over a discrete parent that changes over time: the carried covariance depends on each
    # particle's path of configurations, so it is carried per particle, (B, P, E, E).
    per_particle: bool = False
    torch_form: tuple | None = None   # (A, offsets, Q) as torch tensors attached to Params being fitted
    # (latent index, observed index) pairs of an observed node's coordinates that the block also writes into the
    # node's slot (read at [t-1]: ``compiler/fused_observed.py``): the value where present (``pin``).
    pinned: np.ndarray | None = None

    def __post_init__(self):
        # Matrices that differ across the configurations ``k`` (mode-indexed weights, per-value noise) come as
        # ``A`` ``(C, n, E)``, ``Q`` and ``noise_factor`` ``(C, n, n)``: the block then "varies", and every
        # per-stream matrix below gains a configuration axis, ``(B, C, ...)``.
        self.varies = self.A.ndim == 3
        if self.noise_factor is None:
            self.noise_factor = psd_factor(self.Q if self.varies else self.Q[None])
            self.noise_factor = self.noise_factor if self.varies else self.noise_factor[0]
        self.rows_tensor = torch.tensor(self.latent_rows, dtype=torch.long)
        self.carried_rows = [r for r in self.latent_rows if r < self.carried]
        self.carried_tensor = torch.tensor(self.carried_rows, dtype=torch.long)
        self.cache = {}
        self.A_l, self.A_o = self.A[..., self.latent, :], self.A[..., self.observed, :]
        # Where the latent coordinates are the buffer's rows in some order, the block's latent rows are
        # permuted into buffer order and written straight into the buffer (``apply_shared_block``).
        self.covers_buffer = sorted(self.latent_rows) == list(range(self.size))
        self.buffer_order = torch.tensor(np.argsort(self.latent_rows), dtype=torch.long)
        self.workspace = Workspace()
        # Shared matrices take every configuration's offset as a column, (n_., C); varying ones take
        # configuration k's offset under its own matrices, (C, n_., 1).
        offsets = self.offsets.T[:, :, None] if self.varies else self.offsets
        self.b_l, self.b_o = offsets[..., self.latent, :], offsets[..., self.observed, :]

    def matrices(self, previous_cov: np.ndarray | None, present: np.ndarray, device) -> BlockFrame:
        """This frame's ``BlockFrame``, memoised on its exact inputs (the carried covariance's bytes and the
        presence mask): the recursion depends on nothing else, so clips with the same missing pattern
        share it bit for bit."""
        # Streams with one presence mask and one carried covariance share one set of matrices (batch 1).
        if present.shape[0] > 1 and (present == present[:1]).all() and (
                previous_cov is None or previous_cov.shape[0] == 1 or (previous_cov == previous_cov[:1]).all()):
            present, previous_cov = present[:1], None if previous_cov is None else previous_cov[:1]
        key = (None if previous_cov is None else previous_cov.tobytes(), present.tobytes(), present.shape)
        frame = self.cache.get(key)
        if frame is None:
            if len(self.cache) >= CACHE_SIZE:
                self.cache.clear()
            frame = self.cache[key] = self.moments(previous_cov, present, device)
        return frame

    def operands(self, configs: np.ndarray | None = None) -> tuple:
        """``(A, noise factor, A_l, A_o, b_l, b_o)`` of the algebra: the block's own, or each particle's
        configuration's, ``(B, P, ...)``, for ``configs`` ``(B, P)`` (a varying block, one covariance per particle)."""
        if configs is None:
            return self.A, self.noise_factor, self.A_l, self.A_o, self.b_l, self.b_o
        A, offsets = self.A[configs], self.offsets.T[configs][..., None]            # (B, P, n, E), (B, P, n, 1)
        return (A, self.noise_factor[configs], A[..., self.latent, :], A[..., self.observed, :],
                offsets[..., self.latent, :], offsets[..., self.observed, :])

    def moments(self, previous_cov: np.ndarray | None, present: np.ndarray, device, configs=None) -> BlockFrame:
        """The per-stream matrices of one frame (``present`` ``(B, n_o)`` bool), in square-root form.

        ``Sigma = A P A^T + Q`` is never formed: its factor ``F = [A P^1/2, Q^1/2]`` (observed rows first) is
        triangularised, ``F = L U`` with ``U`` orthogonal, so ``L_oo = chol(S)``, ``K = L_lo L_oo^-1`` and the
        posterior factor is ``L_ll`` -- no subtraction ``Sigma_ll - K Sigma_ol`` to cancel when the prior is
        broad (the algorithm of ``inference/gaussian.condition_factor``, issue 18). A varying block runs the
        same algebra on ``(B, C)`` stacks: configuration ``k``'s matrices, carried covariance and offset; with
        ``configs`` ``(B, P)``, on ``(B, P)`` stacks: each particle's configuration and carried covariance.
        """
        streams = present.shape[0]
        lat, obs = self.latent, self.observed
        n_obs = len(obs)
        A, noise_factor, A_l, A_o, b_l, b_o = self.operands(configs)
        mask = present.astype(np.float64)                                   # (B, n_o)
        mask = mask[:, None] if self.varies else mask                       # (B, [1,] n_o)
        lead = tuple(configs.shape) if configs is not None else (
            (streams, self.A.shape[0]) if self.varies else (streams,))
        parts = [np.broadcast_to(noise_factor, (*lead, *noise_factor.shape[-2:]))]
        if previous_cov is not None:
            carried = A @ psd_factor(previous_cov)                          # (B or 1, [C or P,] n, E)
            parts.append(np.broadcast_to(carried, (*lead, *carried.shape[-2:])))
        factor = np.concatenate(parts, -1)[..., np.concatenate([obs, lat]), :]   # (B, [C,] n_o + n_l, K)
        factor[..., :n_obs, :] *= mask[..., :, None]
        # A missing coordinate gets a unit column of its own: unit variance, uncorrelated, so it neither
        # weighs nor updates.
        unit = np.zeros((*lead, len(obs) + len(lat), n_obs))
        unit[..., :n_obs, :] = (1 - mask)[..., :, None] * np.eye(n_obs)
        lower = lower_triangular(np.concatenate([factor, unit], -1))        # (B, [C,] n, n)
        chol, lower_lo = floored(lower[..., :n_obs, :n_obs]), lower[..., n_obs:, :n_obs]
        lower_ll = lower[..., n_obs:, n_obs:]
        W = (np.linalg.solve(chol, np.broadcast_to(np.eye(n_obs), chol.shape)) if n_obs   # L_oo^-1, lower
             else np.zeros_like(chol))
        gain = lower_lo @ W                                                 # K (B, [C,] n_l, n_o)
        posterior = lower_ll @ np.swapaxes(lower_ll, -1, -2)
        posterior = 0.5 * (posterior + np.swapaxes(posterior, -1, -2))
        masked_A_o = A_o * mask[..., :, None]
        masked_b_o = b_o * mask[..., :, None]
        G = np.concatenate([A_l - gain @ masked_A_o, -(W @ masked_A_o)], -2)
        H = np.concatenate([b_l - gain @ masked_b_o, -(W @ masked_b_o)], -2)
        gains = np.concatenate([gain * mask[..., None, :], W * mask[..., None, :]], -2)   # missing z rows read as 0
        pinned = None
        if self.pinned is not None and len(self.pinned):
            pinned = self.pin(G, H, gains, posterior, mask, lead)
        full = np.zeros((*lead, self.size, self.size))
        rows = np.asarray(self.latent_rows)
        full[..., rows[:, None], rows[None, :]] = posterior
        constant = -np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1) - \
            0.5 * math.log(2 * math.pi) * mask.sum(-1)
        draw = None if configs is not None else self.draw_factor(full, pinned)   # (per particle: no draw)
        def tensor(array):
            return None if array is None else to_torch(array, torch.float64, device)
        arrays = None
        if streams == 1 and not self.varies and not self.per_particle:   # for ``apply_block_array``: latent rows first
            order = np.concatenate([np.argsort(self.latent_rows), np.arange(len(lat), len(lat) + n_obs)])
            arrays = BlockArrays(np.ascontiguousarray(G[0, order]), np.ascontiguousarray(H[0, order]),
                                 np.ascontiguousarray(gains[0, order]), float(constant[0]),
                                 None if draw is None else draw[0])
        constant = tensor(constant) if self.varies else tensor(constant).unsqueeze(-1)
        return BlockFrame(tensor(G), tensor(H), tensor(gains), full, tensor(full), constant, tensor(draw),
                          per_particle=configs is not None, arrays=arrays)

    def pin(self, G, H, gains, posterior, mask, lead) -> np.ndarray:
        """Make each pinned latent coordinate the observed value where it is present, in place: its row of ``G``
        and ``H`` zero, of ``gains`` the unit row that reads ``z_i`` (so the slot gets ``z_i`` exactly), its row
        and column of the posterior covariance zero (a known value). Where it is missing the rows are the
        block's posterior of the coordinate, as of any latent one. Returns the pinned-and-present mask of the
        buffer rows ``(*lead, E)`` (``draw_factor`` draws nothing there)."""
        rows = np.zeros((*lead, self.size), dtype=bool)
        for latent, observed in self.pinned:
            here = np.broadcast_to(mask[..., observed] > 0, lead)               # (*lead,)
            G[..., latent, :] = np.where(here[..., None], 0.0, G[..., latent, :])
            H[..., latent, :] = np.where(here[..., None], 0.0, H[..., latent, :])
            unit = np.zeros(gains.shape[-1])
            unit[observed] = 1.0
            gains[..., latent, :] = np.where(here[..., None], unit, gains[..., latent, :])
            posterior[..., latent, :] = np.where(here[..., None], 0.0, posterior[..., latent, :])
            posterior[..., :, latent] = np.where(here[..., None], 0.0, posterior[..., :, latent])
            rows[..., self.latent_rows[latent]] |= here
        return rows

    def draw_factor(self, full: np.ndarray, pinned: np.ndarray | None = None) -> np.ndarray | None:
        """The Cholesky factor of the carried rows' posterior covariance ``(..., d, d)`` (the optimal proposal's
        draw), ``None`` when the block carries no row. ``pinned`` ``(..., E)``: rows holding an observed value
        (zero row and column): the factor is the Cholesky factor of the others, with zero rows there."""
        if not self.carried_rows:
            return None
        carried = full[..., self.carried_rows, :][..., self.carried_rows]
        if pinned is not None:
            # A zero row and column with a unit diagonal factor into a unit row and column exactly (the others'
            # factor unchanged); the unit is then zeroed, so the draw adds nothing to a known value.
            known = pinned[..., self.carried_rows].astype(np.float64)
            carried = carried + known[..., None] * np.eye(len(self.carried_rows))
            return self.carried_factor(carried) * (1.0 - known)[..., None, :]
        return self.carried_factor(carried)

    def carried_factor(self, carried: np.ndarray) -> np.ndarray:
        """``chol(carried)``, with a relative jitter at the PD edge."""
        try:
            return np.linalg.cholesky(carried)
        except np.linalg.LinAlgError:   # at the PD edge: a relative jitter, as gaussian.sample_gaussian does
            trace = np.trace(carried, axis1=-2, axis2=-1)[..., None, None]
            return np.linalg.cholesky(carried + 1e-12 * trace * np.eye(len(self.carried_rows)))


@dataclass
class BlockFrame:
    """One frame's block matrices per stream: ``G`` ``(B, n_l + n_o, E)``, ``H`` ``(B, n_l + n_o, C)``,
    ``gains`` ``(B, n_l + n_o, n_o)`` (``[K; W]``: the offset is ``gains @ z``), the latent posterior
    covariance in buffer rows (NumPy and torch ``(B, E, E)``), the log-evidence constant ``(B, 1)`` and
    the Cholesky factor of the carried rows' covariance (the optimal proposal's draw)."""

    G: torch.Tensor
    H: torch.Tensor
    gains: torch.Tensor
    posterior: np.ndarray
    posterior_tensor: torch.Tensor
    constant: torch.Tensor
    draw_factor: torch.Tensor | None
    per_particle: bool = False   # every matrix ``(B, P, ...)``: each particle's configuration and covariance
    arrays: BlockArrays | None = None   # one stream's matrices as NumPy (``apply_block_array``)


@dataclass
class BlockArrays:
    """One stream's ``BlockFrame`` in NumPy float64: ``G`` ``(n, E)``, ``H`` ``(n, C)``, ``gains`` ``(n, n_o)`` with
    the latent rows in buffer order (then the observed ones), the log-evidence ``constant`` and the draw's factor."""

    G: np.ndarray
    H: np.ndarray
    gains: np.ndarray
    constant: float
    draw_factor: np.ndarray | None


CACHE_SIZE = 4096


def observed_block_array(block: GaussianBlock, data) -> tuple[np.ndarray, np.ndarray]:
    """``observed_block_values`` of one stream in NumPy: ``(present (1, n_o) bool, z (n_o,))``."""
    if not block.observations:   # (slice 0's block of a node observed from slice 1: ``observed_block_values``)
        return np.zeros((1, 0), dtype=bool), np.zeros(0)
    if len(block.observations) == 1:
        name = block.observations[0][0]
        return data.present[name], data.array(name)[:, 0, 0]
    present = np.concatenate([data.present[n] for n, _ in block.observations], 1)
    return present, np.concatenate([data.array(n)[:, 0, 0] for n, _ in block.observations])


def without_streams(present: np.ndarray, z, missing: torch.Tensor):
    """``(present, z)`` of ``observed_block_values`` / ``observed_block_array`` with the streams ``missing``
    ``(B,)`` bool observing nothing (their ``z`` zero: a missing row reads as 0)."""
    absent = missing.cpu().numpy().reshape(-1)
    present = present & ~absent[:, None]
    if isinstance(z, np.ndarray):   # one stream's (n_o,)
        return present, np.zeros_like(z) if absent[0] else z
    return present, torch.where(missing.reshape(-1, 1, 1).to(z.device), torch.zeros((), dtype=z.dtype), z)


def block_frame(block: GaussianBlock, carried, present: np.ndarray, device, current, previous) -> BlockFrame:
    """This frame's matrices: per particle where the block carries a covariance per particle (``per_particle``,
    from the second frame on; never memoised, each particle's covariance is its own), else ``block.matrices``."""
    if block.per_particle and carried is not None:
        return block.moments(carried, present, device, configs=block.config(current, previous).cpu().numpy())
    return block.matrices(carried, present, device)


def carried_covariance(block: GaussianBlock, frame: BlockFrame, configs, shape) -> np.ndarray:
    """The covariance Rao-Blackwellisation carries to the next frame: ``frame.posterior``, or for a per-particle
    block at its first frame each particle's (its configuration's, for a varying block), ``(B, P, E, E)`` for
    ``shape`` ``(B, P)``."""
    if not block.per_particle or frame.per_particle:
        return frame.posterior
    posterior = frame.posterior
    if configs is None:   # one covariance per stream: every particle starts from it
        return np.ascontiguousarray(np.broadcast_to(posterior[:, None], (*shape, *posterior.shape[-2:])))
    posterior = np.broadcast_to(posterior, (shape[0], *posterior.shape[1:]))
    return np.take_along_axis(posterior, configs.cpu().numpy()[:, :, None, None], 1)


def observed_block_values(block: GaussianBlock, data) -> tuple[np.ndarray, torch.Tensor]:
    """``(present (B, n_o) bool NumPy, z (B, n_o, 1) float64)`` of the block's observed nodes in this frame."""
    if not block.observations:   # an observed node with no slice-0 CPD (it reads a [t-1] parent): slice 0's block
        streams = data.columns.constants.shape[0]
        return np.zeros((streams, 0), dtype=bool), torch.zeros(streams, 0, 1, dtype=torch.float64,
                                                                device=data.columns.constants.device)
    if len(block.observations) == 1:
        name = block.observations[0][0]
        return data.present[name], data.values[name].permute(1, 0, 2).double()   # on the engine's device
    present = np.concatenate([data.present[n] for n, _ in block.observations], 1)
    z = torch.cat([data.values[n].permute(1, 0, 2) for n, _ in block.observations], 1).double()
    return present, z


def apply_block(block: GaussianBlock, frame: BlockFrame, z, current_real, previous_real, current, previous, dtype,
                log_weights) -> None:
    """Write the block's latent means into ``current_real`` and add ``log p(z | particle)`` up to the per-stream
    constant, ``-1/2 |W (z - m_o)|^2``, into ``log_weights`` ``(B, P)``. ``previous_real`` ``(E, B, P)`` float64
    (``None`` at frame 0)."""
    if frame.per_particle:
        return apply_particle_block(block, frame, z, current_real, previous_real, dtype, log_weights)
    if block.varies:
        return apply_varying_block(block, frame, z, current_real, previous_real, current, previous, dtype,
                                   log_weights)
    rows = frame.G.shape[1]
    streams, num = current_real.shape[1:]
    latent = len(block.latent_rows)
    previous_real, G = carried_part(block, frame, previous_real)
    if frame.G.shape[0] == 1 and block.covers_buffer and dtype == torch.float64 and is_large(streams * num):
        return apply_shared_block(block, frame, G, z, current_real, previous_real, current, previous, log_weights)
    if frame.G.shape[0] == 1:   # one set of matrices for every stream: component-major, no per-stream products
        if block.config is None:
            out = frame.H[0].expand(rows, streams * num).clone()
        else:
            out = torch.index_select(frame.H[0], 1, block.config(current, previous).reshape(-1))
        grid = out.view(rows, streams, num)
        grid.add_((frame.gains[0] @ z[..., 0].t()).unsqueeze(-1))
        if previous_real is not None:
            out.addmm_(G[0], previous_real.reshape(previous_real.shape[0], -1))
        current_real.index_copy_(0, block.rows_tensor, grid[:latent].to(dtype))
        log_weights.add_(grid[latent:].square().sum(0), alpha=-0.5)
        return None
    if block.config is None:
        out = frame.H.expand(streams, rows, num).clone()
    else:
        index = block.config(current, previous)
        out = torch.gather(frame.H, 2, index.unsqueeze(1).expand(streams, rows, num))
    out = out.add_(torch.bmm(frame.gains, z))
    if previous_real is not None:
        out = out.baddbmm_(G, previous_real.transpose(0, 1))
    current_real.index_copy_(0, block.rows_tensor, out[:, :latent].transpose(0, 1).to(dtype))
    log_weights.add_(out[:, latent:].square().sum(1), alpha=-0.5)
    return None


def apply_block_array(block: GaussianBlock, arrays: BlockArrays, z: np.ndarray, current_real: np.ndarray,
                      previous_real: np.ndarray | None, config: np.ndarray | None, log_weights: np.ndarray) -> None:
    """``apply_block`` for one stream on the CPU, in NumPy on views of the buffers: the offsets ``H[k] + gains z``
    as one ``(n, C)`` table, taken by configuration, plus ``G x_prev``; the latent rows written into
    ``current_real`` ``(E, P)`` (its dtype), ``-1/2 |W (z - m_o)|^2`` added to ``log_weights`` ``(P,)``. Seven
    array operations where the tensor path makes some twenty torch calls (the same products, rounded apart
    by a few ulps: another order of float64 sums).

    Shapes: ``z`` ``(n_o,)`` float64, ``previous_real`` ``(E, P)`` or ``None``, ``config`` ``(P,)`` int64 or ``None``.
    """
    with np.errstate(over="ignore", invalid="ignore"):   # (as the tensor path: inf / NaN without a warning)
        _apply_arrays(block, arrays, z, current_real, previous_real, config, log_weights)


def _apply_arrays(block, arrays, z, current_real, previous_real, config, log_weights) -> None:
    num = current_real.shape[-1]
    table = arrays.gains @ z
    table = arrays.H + table[:, None]                                          # (n, C)
    out = table.take(config, axis=1) if config is not None else np.repeat(table, num, axis=1)
    carried = block.carried if previous_real is not None else 0
    if carried:
        out += arrays.G[:, :carried] @ previous_real[:carried]
    latent = len(block.latent_rows)
    if block.covers_buffer:
        np.copyto(current_real, out[:latent], casting="same_kind")
    else:
        current_real[np.sort(block.latent_rows)] = out[:latent]
    residual = out[latent:]
    squares = np.einsum("ij,ij->j", residual, residual)
    squares *= -0.5
    log_weights += squares


def apply_varying_block(block: GaussianBlock, frame: BlockFrame, z, current_real, previous_real, current, previous,
                        dtype, log_weights) -> torch.Tensor:
    """``apply_block`` for a block whose matrices differ across the configurations: every configuration's
    ``H_k + gains_k z + G_k x_prev`` ``(B, C, rows, P)`` at once, each particle's gathered by its configuration
    ``k``; its log-evidence constant ``(B, C)`` is gathered into the log-weights too (it differs across the
    particles of a stream). Returns the configurations ``(B, P)`` (the draw and the summary gather by them)."""
    streams, num = current_real.shape[1:]
    configs, rows = frame.G.shape[1:3]
    latent = len(block.latent_rows)
    previous_real, G = carried_part(block, frame, previous_real)
    index = block.config(current, previous)                                      # (B, P)
    every = frame.H + frame.gains @ z.unsqueeze(1)                               # (B, C, rows, 1)
    if previous_real is not None:
        every = every + G @ previous_real.transpose(0, 1).unsqueeze(1)           # (B, C, rows, P)
    every = every.expand(streams, configs, rows, num)
    out = torch.gather(every, 1, index[:, None, None, :].expand(streams, 1, rows, num))[:, 0]   # (B, rows, P)
    current_real.index_copy_(0, block.rows_tensor, out[:, :latent].transpose(0, 1).to(dtype))
    log_weights.add_(out[:, latent:].square().sum(1), alpha=-0.5)
    log_weights.add_(torch.gather(frame.constant.expand(streams, configs), 1, index))
    return index


def apply_particle_block(block: GaussianBlock, frame: BlockFrame, z, current_real, previous_real, dtype,
                         log_weights) -> None:
    """``apply_block`` with matrices per particle ``(B, P, ...)``: ``H_p + gains_p z + G_p x_prev,p`` by one
    batched product, the constant ``(B, P)`` into the log-weights."""
    latent = len(block.latent_rows)
    previous_real, G = carried_part(block, frame, previous_real)
    out = (frame.H + frame.gains @ z.unsqueeze(1))[..., 0]                      # (B, P, rows)
    if previous_real is not None:
        out = out + (G @ previous_real.permute(1, 2, 0).unsqueeze(-1))[..., 0]
    current_real.index_copy_(0, block.rows_tensor, out[..., :latent].permute(2, 0, 1).to(dtype))
    log_weights.add_(out[..., latent:].square().sum(-1), alpha=-0.5)
    log_weights.add_(frame.constant)


def mixture_covariance(frame: BlockFrame, configs: torch.Tensor, weights: torch.Tensor, out: torch.Tensor) -> None:
    """The within-particle spread of a varying block, ``sum_k W_k P'_k`` ``(B, E, E)`` into ``out``: ``W_k`` the
    normalised weight ``(B, C)`` of the particles in configuration ``k`` (``configs`` ``(B, P)``)."""
    posterior = frame.posterior_tensor                                           # (B or 1, C, E, E)
    if frame.per_particle:                                                       # (B, P, E, E): sum_p w_p P_p
        out.copy_(torch.einsum("bp,bpij->bij", weights.double(), posterior))
        return
    mass = torch.zeros(weights.shape[0], posterior.shape[1], dtype=torch.float64, device=weights.device)
    mass.scatter_add_(1, configs, weights.double())
    streams, configs_count, size = out.shape[0], posterior.shape[1], posterior.shape[-1]
    flat = posterior.reshape(posterior.shape[0], configs_count, size * size).expand(streams, -1, -1)
    out.copy_(torch.bmm(mass.unsqueeze(1), flat).view(streams, size, size))


def carried_part(block: GaussianBlock, frame: BlockFrame, previous_real):
    """``(previous_real[:carried], G[..., :carried])``, or ``(None, G)`` when the block reads nothing at ``[t-1]``.

    Only the buffer's leading ``block.carried`` rows are read as ``[t-1]`` (``plan_block`` fills ``A``'s
    columns from lagged parents alone), so ``G``'s other columns are exactly zero and dropping them from the
    product is exact: for the reaching model the block reads ``x[t-1]`` (2 rows), not ``u[t-1]``, and the
    ``(rows, 2) @ (2, B P)`` product reads half of what ``(rows, 4) @ (4, B P)`` did (and MKL's K = 2 kernel
    is 3-4x faster than its K = 4 one at 1,000 x 500). The rows past ``carried`` are also not resampled.
    """
    if previous_real is None or block.carried >= previous_real.shape[0]:
        return previous_real, frame.G
    if block.carried == 0:
        return None, frame.G
    return previous_real[:block.carried], frame.G[..., :block.carried]


def apply_shared_block(block: GaussianBlock, frame: BlockFrame, G, z, current_real, previous_real, current,
                       previous, log_weights) -> None:
    """``apply_block`` for matrices shared by every stream and a float64 buffer whose rows the block's latent
    coordinates cover: the offsets ``H[k] + gains z`` as one ``(rows, B, C)`` table, gathered by configuration
    straight into the buffer (latent rows, in buffer order) and a workspace (observed rows), then one in-place
    ``addmm`` each; no ``(rows, B P)`` intermediate, no copy back. Each whitened residual row ``r`` goes
    into the log-weights as ``log_w += -1/2 r^2`` (one ``addcmul_`` a row: no squared copy, no sum over a short
    leading dimension, no ``|r|^2`` buffer to add afterwards)."""
    latent = len(block.latent_rows)
    streams, num = current_real.shape[1:]
    order = block.buffer_order.to(current_real.device)
    table = frame.H[0].unsqueeze(1) + (frame.gains[0] @ z[..., 0].t()).unsqueeze(-1)     # (rows, B, C)
    rows = table.shape[0]
    residual, _ = block.workspace.get((rows - latent, streams, num), current_real.dtype, current_real.device)
    index = None if block.config is None else block.config(current, previous)
    for offsets, out, weights in ((table[:latent].index_select(0, order), current_real,
                                   G[0, :latent].index_select(0, order)),
                                  (table[latent:], residual, G[0, latent:])):
        if index is None:
            out.copy_(offsets.expand_as(out))
        else:
            torch.gather(offsets, 2, index.expand(out.shape[0], streams, num), out=out)
        if previous_real is not None:
            out.view(out.shape[0], -1).addmm_(weights, previous_real.reshape(previous_real.shape[0], -1))
    for values in residual:
        log_weights.addcmul_(values, values, value=-0.5)


def psd_factor(cov: np.ndarray) -> np.ndarray:
    """A square root ``F`` of PSD matrices ``(..., n, n)``, ``F F^T = cov``: Cholesky, or an eigen-factor (zero
    eigenvalues clipped) where the matrix is singular (unused buffer rows, deterministic nodes)."""
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        values, vectors = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
        return vectors * np.sqrt(np.clip(values, 0.0, None))[..., None, :]


# The floor on |diag chol(S)| of ``inference/gaussian.py`` (``_DIAGONAL_FLOOR``): an observed coordinate that nothing
# random reaches (zero noise, and a carried covariance that is zero in that direction) gets a finite, vanishing
# width, as on the per-node engine, instead of a singular solve.
DIAGONAL_FLOOR = 1e-150


def floored(chol: np.ndarray) -> np.ndarray:
    """``chol`` ``(..., n, n)`` with its diagonal raised to at least ``DIAGONAL_FLOOR`` (a copy only where needed)."""
    diagonal = np.diagonal(chol, axis1=-2, axis2=-1)
    if not (diagonal < DIAGONAL_FLOOR).any():
        return chol
    raised = np.maximum(diagonal, DIAGONAL_FLOOR) - diagonal
    return chol + raised[..., :, None] * np.eye(chol.shape[-1])


def lower_triangular(factor: np.ndarray) -> np.ndarray:
    """``L`` ``(..., n, n)`` lower-triangular with a non-negative diagonal and ``L L^T = factor factor^T``, from a
    QR of ``factor^T`` (``factor`` ``(..., n, K)``, ``K >= n``): backward stable, no normal equations."""
    upper = np.linalg.qr(np.swapaxes(factor, -1, -2), mode="r")           # (B, n, n)
    sign = np.where(np.diagonal(upper, axis1=-2, axis2=-1) < 0, -1.0, 1.0)
    return np.swapaxes(upper * sign[..., :, None], -1, -2)


def to_torch(array: np.ndarray, dtype, device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array)).to(dtype=dtype, device=device)
