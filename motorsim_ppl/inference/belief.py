"""What novelty detectors look at: the belief of one frame, in the observation's space.

``bind`` reads from a compiled program which discrete nodes are re-diversified,
which real nodes are the state and which observed nodes measure it (``Binding``);
``state_moments`` and ``predicted_observations`` turn the particles into
per-particle Gaussians over the observation, and ``weighted_gaussian``,
``gaussian_kl``, ``mixture_log_density`` and ``sigma_points`` are the paper's
Gaussians and their distances (eqs. 4-6). ``inference/novelty.py`` builds the
detectors and the rejuvenation on these.

Shapes: ``B`` streams, ``P`` particles, ``D`` state dims, ``O`` observation dims.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..errors import ModelError


class Belief(NamedTuple):
    """Everything a detector may look at for one frame (float64)."""

    log_weights: torch.Tensor          # (B, P) after reweighting, normalised
    previous_log_weights: torch.Tensor  # (B, P) before reweighting
    predicted_mean: torch.Tensor       # (B, P, O) per-particle E[z_t | particle]
    predicted_cov: torch.Tensor        # (B, P, O, O) per-particle Cov[z_t | particle], noise included
    observation: torch.Tensor          # (B, O)
    present: torch.Tensor              # (B,) bool: every observed component present
    log_increment: torch.Tensor        # (B,) log p(z_t | z_0:t-1), NaN when the engine does not pass it


@dataclass(frozen=True)
class Binding:
    """What detection and rejuvenation read from a compiled program (see ``bind``)."""

    actions: tuple[str, ...]
    action_cpds: dict        # name -> slice-0 CPD (``None``: uniform redraw)
    cards: dict
    states: tuple[str, ...]
    observations: tuple      # ((name, cpd), ...): observed real nodes driven by the states


def bind(program, actions=("i",), states=("x",)) -> Binding:
    """Read the re-diversified nodes, the state nodes and the observation model from ``program``.

    The action's redraw ``p(i | c_t)`` is its slice-0 CPD (``program.first``),
    evaluated on the host particle's current parents; the observation model is
    every observed real node whose step CPD has a state node as parent.
    """
    actions, states = tuple(actions), tuple(states)
    for name in actions:
        if name not in program.discrete_cards:
            raise ModelError(f"novelty: {name!r} is not a latent discrete node of this model (have "
                             f"{sorted(program.discrete_cards)}); pass actions=[...] naming the node to re-diversify")
    for name in states:
        if name not in program.real_dims:
            raise ModelError(f"novelty: {name!r} is not a latent real node of this model (have "
                             f"{sorted(program.real_dims)}); pass states=[...] naming the state to draw around")
    action_cpds = {}
    for name in actions:
        cpd = program.first.cpds.get(name)
        usable = cpd is not None and all(ref.lag == 0 and ref.name in program.discrete_cards for ref in cpd.parents)
        action_cpds[name] = cpd if usable else None
    observations = []
    for name in program.step_plan.order:
        cpd = program.step_plan.cpds[name]
        real = hasattr(program.spaces[name], "dim")
        if name in program.step_plan.observed and real and any(ref.name in states for ref in cpd.parents):
            if not hasattr(cpd, "linear_form") and not hasattr(cpd, "distribution"):
                raise ModelError(f"novelty: observed node {name!r} has no usable observation model")
            observations.append((name, cpd))
    if not observations:
        raise ModelError(f"novelty: no observed node depends on the state nodes {list(states)}; name the state "
                         f"nodes the observations measure (states=[...])")
    order = [n for n in program.first.order if n in actions] + [n for n in actions if n not in program.first.order]
    return Binding(tuple(order), action_cpds, {n: program.discrete_cards[n] for n in actions}, states,
                   tuple(observations))


# -- per-particle moments --------------------------------------------------------------
def state_moments(particles, states) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-particle mean ``(B, P, D)`` and covariance ``(B, P, D, D)`` of the state nodes.

    Sampled particles carry points (zero covariance); Rao-Blackwellised ones a Gaussian.
    """
    if all(name in particles.values for name in states):
        mean = torch.cat([particles.values[n].double() for n in states], -1)
        return mean, torch.zeros(*mean.shape, mean.shape[-1], dtype=torch.float64)
    layout = particles.layout or {}
    if particles.gaussian is None or not all(name in layout for name in states):
        raise ModelError(f"novelty: the state nodes {list(states)} must all be sampled or all be carried by the "
                         f"Rao-Blackwellised Gaussian; name states of one kind")
    index = layout_index(layout, states)
    mean, cov = particles.gaussian
    return mean[..., index].double(), cov[..., index, :][..., :, index].double()


def layout_index(layout, names) -> list[int]:
    return [i for n in names for i in range(layout[n].start, layout[n].stop)]


def predicted_observations(binding: Binding, particles, mean, cov) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-particle moments of the observations given each particle's state: ``(B, P, O)``, ``(B, P, O, O)``.

    Linear-Gaussian observation models map exactly (``H m + b``, ``H V H^T + R``);
    others (``Fn``) use their distribution's mean and variance at the particle.
    """
    offsets, start = {}, 0
    for name in binding.states:
        part = particles.layout[name] if name not in particles.values else slice(0, particles.values[name].shape[-1])
        offsets[name] = slice(start, start + part.stop - part.start)
        start = offsets[name].stop
    means, covs = [], []
    for _, cpd in binding.observations:
        parents = [_parent_value(ref, particles, mean, offsets) for ref in cpd.parents]
        if hasattr(cpd, "linear_form"):
            observed_mean, observed_cov = _linear_observation(cpd, parents, offsets, mean, cov)
        else:
            distribution = cpd.distribution(parents)
            observed_mean, observed_cov = distribution.mean.double(), torch.diag_embed(distribution.variance.double())
        means.append(observed_mean)
        covs.append(observed_cov)
    return torch.cat(means, -1), _block_diag(covs)


def _linear_observation(cpd, parents, offsets, mean, cov):
    """``z = H x + b + N(0, R)`` read off the CPD's linear form; real parents outside the states join ``b``."""
    form = cpd.linear_form(parents)
    H = torch.zeros(*mean.shape[:-1], form.bias.shape[-1], mean.shape[-1], dtype=torch.float64)
    bias = form.bias.double().expand(*mean.shape[:-1], -1)
    for index, weight in form.weights.items():
        ref = cpd.parents[index]
        if ref.name in offsets:
            H[..., offsets[ref.name]] = weight.double()
        else:
            bias = bias + (weight.double() @ parents[index].double().unsqueeze(-1)).squeeze(-1)
    noise = torch.diag_embed(form.scale.double().expand_as(bias) ** 2)
    return bias + (H @ mean.unsqueeze(-1)).squeeze(-1), H @ cov @ H.transpose(-1, -2) + noise


def _parent_value(ref, particles, mean, offsets):
    if ref.name in offsets:
        return mean[..., offsets[ref.name]]
    if ref.name in particles.values:
        return particles.values[ref.name]
    raise ModelError(f"novelty: the observation model needs {ref.name!r}, which is neither a state node nor a "
                     f"sampled value; add it to states=[...]")


def _block_diag(covs: list[torch.Tensor]) -> torch.Tensor:
    if len(covs) == 1:
        return covs[0]
    size = sum(c.shape[-1] for c in covs)
    out = torch.zeros(*covs[0].shape[:-2], size, size, dtype=torch.float64)
    start = 0
    for c in covs:
        stop = start + c.shape[-1]
        out[..., start:stop, start:stop] = c
        start = stop
    return out


# -- the paper's Gaussians and their KL --------------------------------------------------
def weighted_gaussian(log_weights, mean, cov) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 4: ``mu = sum w m``, ``Sigma = sum w (m - mu)(m - mu)^T / (1 - sum w^2) + sum w V``.

    The normaliser makes the spread unbiased for the effective sample; as one
    weight tends to 1 spread and normaliser vanish together (their ratio stays
    finite), and a single surviving particle contributes only its own covariance.
    """
    weights = torch.exp(log_weights.double())
    mu = (weights.unsqueeze(-1) * mean).sum(1)
    centred = mean - mu.unsqueeze(1)
    normaliser = (1.0 - (weights * weights).sum(-1)).clamp_min(1e-12)
    # Plain batched products: a three-operand einsum pays a contraction-path search on every call.
    spread = (weights.unsqueeze(-1) * centred).transpose(1, 2) @ centred / normaliser[:, None, None]
    return mu, spread + (weights[..., None, None] * cov).sum(1)


def observation_gaussian(belief: Belief) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 5: ``N_z`` centred on the observation, covariance the particles' mean spread about it."""
    residual = belief.predicted_mean - belief.observation.unsqueeze(1)
    num = residual.shape[1]
    cov = residual.transpose(1, 2) @ residual / num + belief.predicted_cov.mean(1)
    return belief.observation, cov


def gaussian_kl(mean_p, cov_p, mean_q, cov_q) -> torch.Tensor:
    """Eq. 6: ``KL(N(mean_p, cov_p) || N(mean_q, cov_q))`` in closed form, batched ``(..., D)``."""
    chol_q = _cholesky(cov_q)
    chol_p = _cholesky(cov_p)
    dim = mean_p.shape[-1]
    solved = torch.cholesky_solve(cov_p, chol_q)
    residual = (mean_q - mean_p).unsqueeze(-1)
    quadratic = (residual * torch.cholesky_solve(residual, chol_q)).sum((-1, -2))
    log_det = 2 * (torch.log(chol_q.diagonal(dim1=-2, dim2=-1)) - torch.log(chol_p.diagonal(dim1=-2, dim2=-1)))
    return 0.5 * (log_det.sum(-1) + solved.diagonal(dim1=-2, dim2=-1).sum(-1) + quadratic - dim)


def _cholesky(cov: torch.Tensor) -> torch.Tensor:
    chol, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        # A covariance at the PD edge (one surviving point, no noise): a relative jitter rescues it.
        eye = torch.eye(cov.shape[-1], dtype=cov.dtype)
        scale = cov.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-30)[..., None, None]
        chol = torch.linalg.cholesky(cov + 1e-9 * scale * eye)
    return chol


def mixture_log_density(points, log_weights, mean, cov) -> torch.Tensor:
    """``log sum_k w_k N(point; mean_k, cov_k)`` for points ``(B, S, O)`` -> ``(B, S)``."""
    chol = _cholesky(cov)                                                       # (B, P, O, O)
    residual = points.unsqueeze(2) - mean.unsqueeze(1)                          # (B, S, P, O)
    solved = torch.linalg.solve_triangular(chol.unsqueeze(1), residual.unsqueeze(-1), upper=False).squeeze(-1)
    log_det = torch.log(chol.diagonal(dim1=-2, dim2=-1)).sum(-1)                # (B, P)
    log_normal = -0.5 * (solved * solved).sum(-1) - log_det.unsqueeze(1) - 0.5 * mean.shape[-1] * math.log(
        2 * math.pi)
    return torch.logsumexp(log_weights.double().unsqueeze(1) + log_normal, -1)


def sigma_points(mean, cov) -> tuple[torch.Tensor, torch.Tensor]:
    """Unscented sigma points of ``N(mean, cov)`` (``kappa = 1``): points ``(B, 2D+1, D)`` and weights."""
    dim = mean.shape[-1]
    root = _cholesky((dim + 1.0) * cov)
    offsets = torch.cat([root.transpose(-1, -2), -root.transpose(-1, -2)], 1)    # (B, 2D, D)
    points = torch.cat([mean.unsqueeze(1), mean.unsqueeze(1) + offsets], 1)
    weights = torch.cat([torch.tensor([1.0 / (dim + 1)]), torch.full((2 * dim,), 0.5 / (dim + 1))]).double()
    return points, weights
