"""M-step and loop of EM for linear-Gaussian parameters (the math is in ``em_gaussian.py``).

Shapes: ``values`` ``{param name: constrained tensor}`` of each Param's shape.
"""
from __future__ import annotations

import torch

from ..errors import InferenceError, ModelError
from .em import iterate
from .em_gaussian import check_gaussian_em, expectations, expected_log_likelihood, network_at

# A conditional step is kept only if Q does not fall by more than this (relative): round-off only.
ASCENT_SLACK = 1e-12


class Surrogate:
    """``Q(values)`` summed over the labelled groups, at fixed E-step statistics."""

    def __init__(self, objective, kinds: dict, statistics: list):
        self.objective, self.kinds, self.statistics = objective, kinds, statistics

    def terms(self, values: dict) -> tuple:
        total_r, total_n = 0.0, 0.0
        for (clamped, _), stats in zip(self.objective.groups, self.statistics):
            term_r, term_n = expected_log_likelihood(network_at(self.objective, values, self.kinds, clamped), stats)
            total_r, total_n = total_r + term_r, total_n + term_n
        return total_r, total_n

    def __call__(self, values: dict) -> torch.Tensor:
        term_r, term_n = self.terms(values)
        return torch.as_tensor(term_r + term_n, dtype=torch.float64)


def _shortened(param, value: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """``value + alpha step``, the largest ``alpha <= 1`` keeping ``param``'s strict bounds (99.9% of the way)."""
    alpha = torch.ones((), dtype=torch.float64)
    for bound, sign in ((param.lower, -1.0), (param.upper, 1.0)):
        if bound is None:
            continue
        toward = step * sign > 0
        if bool(toward.any()):
            room = (bound - value[toward]).abs() / step[toward].abs()
            alpha = torch.minimum(alpha, 0.999 * room.min())
    return value + alpha * step


def _newton(surrogate: Surrogate, values: dict, names: list) -> dict | None:
    """One Newton step on the mean Params ``names`` jointly (``None`` when ``-H`` is not positive-definite)."""
    shapes = [values[n].shape for n in names]
    sizes = [values[n].numel() for n in names]
    flat = torch.cat([values[n].reshape(-1) for n in names]).detach()

    def unflat(x):
        parts = torch.split(x, sizes)
        return {**values, **{n: p.reshape(s) for n, p, s in zip(names, parts, shapes)}}

    point = flat.clone().requires_grad_()
    gradient = torch.autograd.grad(surrogate(unflat(point)), point, create_graph=True)[0]
    hessian = torch.stack([torch.autograd.grad(g, point, retain_graph=True)[0] for g in gradient])
    lower, info = torch.linalg.cholesky_ex(-0.5 * (hessian + hessian.T).detach())
    if bool(info > 0):
        return None
    step = torch.cholesky_solve(gradient.detach().unsqueeze(-1), lower).squeeze(-1)
    stepped, start = dict(values), 0
    for name, size, shape in zip(names, sizes, shapes):
        part = step[start:start + size].reshape(shape)
        stepped[name] = _shortened(surrogate.objective.params[name], values[name], part)
        start += size
    return stepped


def _rises(surrogate: Surrogate, before: float, values: dict) -> bool:
    return float(surrogate(values).detach()) >= before - ASCENT_SLACK * abs(before)


def mean_step(surrogate: Surrogate, values: dict, names: list) -> dict:
    """Maximise Q over the mean Params: jointly (exact where Q is quadratic in them), else one Param at a time."""
    if not names:
        return values
    with torch.no_grad():
        before = float(surrogate(values))
    joint = _newton(surrogate, values, names)
    if joint is not None and _rises(surrogate, before, joint):
        return joint
    for name in names:                   # bilinear (gain and targets): conditional maximisation per Param
        single = _newton(surrogate, values, [name])
        if single is not None and _rises(surrogate, before, single):
            values = single
            before = float(surrogate(values).detach())
    return values


def _clipped(param, old: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """``new`` moved inside ``param``'s strict bounds, towards ``old`` (Q is unimodal in a scale)."""
    if param.lower is not None:
        new = torch.where(new <= param.lower, param.lower + 1e-3 * (old - param.lower), new)
    if param.upper is not None:
        new = torch.where(new >= param.upper, param.upper - 1e-3 * (param.upper - old), new)
    return new


def noise_step(surrogate: Surrogate, values: dict, names: list) -> dict:
    """Closed-form noise update for every noise Param, from the gradients of Q's two terms (module docstring)."""
    if not names:
        return values
    leaves = {n: values[n].detach().clone().requires_grad_() for n in names}
    term_r, term_n = surrogate.terms({**values, **leaves})
    grads_r = torch.autograd.grad(term_r, list(leaves.values()), retain_graph=True, allow_unused=True)
    grads_n = torch.autograd.grad(term_n, list(leaves.values()), allow_unused=True)
    updated = dict(values)
    for (name, leaf), grad_r, grad_n in zip(leaves.items(), grads_r, grads_n):
        if grad_r is None or grad_n is None:
            continue
        old = leaf.detach()
        path = _noise_path(surrogate, name)
        new = (_scale_update(old, grad_r, grad_n) if path == "scale" else
               _covariance_update(old, grad_r, grad_n, path == "scale_tril"))
        updated[name] = _clipped(surrogate.objective.params[name], old, new) if path == "scale" else new
    return updated


def _noise_path(surrogate: Surrogate, name: str) -> str:
    param = surrogate.objective.params[name]
    for spec in surrogate.objective.net.nodes.values():
        for cpd in (spec.init, spec.cpd):
            for path, found in cpd.params() if cpd is not None else ():
                if found is param:
                    return path.split(".")[0]
    raise KeyError(name)


def _scale_update(old, grad_r, grad_n):
    """``sigma sqrt(sum R_e / sum n_e) / sigma``: ``dQ_R/dsigma = sum R/sigma^3``, ``dQ_n/dsigma = -sum n/sigma``."""
    used = grad_n < 0
    ratio = torch.where(used, grad_r / torch.where(used, -grad_n, 1.0), 1.0)
    return old * torch.sqrt(ratio.clamp_min(0.0))


def _covariance_update(old, grad_r, grad_n, tril: bool):
    """``Sigma = R / n`` per leading index.

    From ``dQ_R/dSigma = Sigma^-1 R Sigma^-1 / 2`` and ``dQ_n/dSigma = -n Sigma^-1 / 2`` (symmetrised gradients).
    """
    if tril:
        cov = old @ old.transpose(-1, -2)
        # Q depends on L only through Sigma = L L^T: dQ/dL = 2 sym(dQ/dSigma) L.
        grad_r, grad_n = (0.5 * g @ torch.linalg.inv(old) for g in (grad_r, grad_n))
    else:
        cov = old
    grad_r, grad_n = (0.5 * (g + g.transpose(-1, -2)) for g in (grad_r, grad_n))
    dim = cov.shape[-1]
    counts = -2.0 * (cov @ grad_n).diagonal(dim1=-2, dim2=-1).sum(-1) / dim
    spread = 2.0 * cov @ grad_r @ cov
    used = (counts > 0)[..., None, None]
    new = torch.where(used, spread / torch.where(counts > 0, counts, 1.0)[..., None, None], cov)
    new = 0.5 * (new + new.transpose(-1, -2))
    return torch.linalg.cholesky(new) if tril else new


def table_step(surrogate: Surrogate, values: dict, names: list) -> dict:
    """Mixture weights: each init table of a static discrete latent set to its normalised posterior counts."""
    if not names:
        return values
    from ..compiler.bank_plan import BankPlan

    counts = {n: torch.zeros_like(values[n]) for n in names}
    by_id = {id(surrogate.objective.params[n]): n for n in names}
    for (clamped, _), stats in zip(surrogate.objective.groups, surrogate.statistics):
        net = network_at(surrogate.objective, values, surrogate.kinds, clamped)
        configurations = BankPlan(net, dtype=torch.float64).configurations
        for node, spec in surrogate.objective.net.nodes.items():
            for _, param in spec.init.params() if spec.init is not None and node not in clamped else ():
                if id(param) in by_id:
                    index = tuple(configurations[r.name].long() for r in spec.init.parents)
                    index = (*index, configurations[node].long())
                    counts[by_id[id(param)]].index_put_(index, stats.config_weight, accumulate=True)
    updated = dict(values)
    for name, count in counts.items():
        rows = count.sum(-1, keepdim=True)
        updated[name] = torch.where(rows > 0, count / rows.clamp_min(1e-300), values[name])
    return updated


def maximise(surrogate: Surrogate, values: dict) -> dict:
    """One ECM M-step: means, then noise at the new means, then tables."""
    by_kind = {kind: [n for n, k in surrogate.kinds.items() if k == kind] for kind in ("mean", "noise", "table")}
    values = mean_step(surrogate, values, by_kind["mean"])
    values = noise_step(surrogate, values, by_kind["noise"])
    return {n: v.detach() for n, v in table_step(surrogate, values, by_kind["table"]).items()}


def unconstrained(objective, values: dict) -> dict:
    """``theta`` of each constrained value (the Params' inverse transforms; tables: ``log p``)."""
    theta = {}
    for name, param in objective.params.items():
        theta[name] = torch.log(values[name]) if param.simplex else param.inverse(values[name])
    return theta


def evidence_at(objective, values: dict, kinds: dict) -> torch.Tensor:
    """The exact total log-evidence at constrained ``values`` (the Kalman bank on torch: differentiable)."""
    from ..compiler.exact_bank import KalmanBank

    return sum(KalmanBank(network_at(objective, values, kinds, clamped), backend="torch").run(
        objective.demos.subset(index)).log_evidence.sum() for clamped, index in objective.groups)


def evidence_hessian(objective) -> torch.Tensor:
    """``d^2 L / d value^2`` ``(P, P)`` of the exact log-evidence at the objective's Params (constrained values,
    flattened in ``learnable`` order): the curvature that turns a log-evidence gap into a parameter tolerance."""
    kinds = check_gaussian_em(objective.net, objective.params)
    values = {n: p.value.detach() for n, p in objective.params.items()}
    names, sizes = list(values), [v.numel() for v in values.values()]

    def evidence(flat):
        parts = {n: part.reshape(values[n].shape) for n, part in zip(names, torch.split(flat, sizes))}
        return evidence_at(objective, parts, kinds)

    return torch.autograd.functional.hessian(evidence, torch.cat([v.reshape(-1) for v in values.values()]))


def _statistics(objective, values: dict, kinds: dict) -> list:
    return [expectations(network_at(objective, values, kinds, clamped), objective.demos.subset(index))
            for clamped, index in objective.groups]


def run_gaussian_em(objective, steps: int, tolerance: float, frames: int, progress) -> tuple[list, dict, int, str]:
    """Iterate E and M steps; ``(history, best theta, best step, stopped)`` as ``em.run_em``.

    A failure after the first iteration (a covariance driven singular, a value out of range) ends the fit as
    diverged with the best parameters seen; at the first one it is the model's fault and is raised.
    """
    kinds = check_gaussian_em(objective.net, objective.params)
    theta = objective.initial()

    def e_step(state):
        statistics = _statistics(objective, state[1], kinds)
        return sum(s.log_evidence for s in statistics), statistics

    def m_step(state, statistics):
        values = maximise(Surrogate(objective, kinds, statistics), state[1])
        return unconstrained(objective, values), values

    # The state carries both forms: the M-step works on constrained values, the fit keeps unconstrained theta.
    state = (theta, {n: p.transform(theta[n]).detach() for n, p in objective.params.items()})
    return iterate(e_step, m_step, state, steps, tolerance, frames, progress, theta_of=lambda s: s[0],
                   failures=(ModelError, InferenceError, torch.linalg.LinAlgError))


__all__ = ["Surrogate", "evidence_at", "evidence_hessian", "maximise", "run_gaussian_em", "unconstrained"]
