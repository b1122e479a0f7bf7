"""EM for linear-Gaussian parameters: ``msp.fit(net, data, engine="em")`` on a Kalman-bank network.

E-step (``em_moments.py``): the RTS-smoothed moments ``S_m = sum p(k | z) E[a_t a_t^T]`` of
``a_t = (s_{t-1}, y_t, u_t, 1)`` per mode ``m`` of the discrete latents, at the current
parameters. Each real node ``j`` of a slice is ``y_j = sum_p W_p parent_p + b + e_j``,
``e_j ~ N(0, Sigma_j)``, so its residual is linear in ``a_t`` -- ``r_j = B_j(theta) a_t`` with
``B_j`` the node's rows of ``[-C, I - M, -W_u, -c]`` (``bank_plan``'s block) -- and the
expected complete-data log-likelihood of the learnable nodes is

    Q(theta) = sum_j sum_m [ -1/2 tr(Sigma_jm^-1 B_jm S_m B_jm^T) - n_m/2 log det Sigma_jm ]
             + sum_k (sum_b p(k | z_b)) log p(k)                               (the configurations' prior).

The M-step raises ``Q`` in closed form, one block of parameters at a time (ECM; Meng and
Rubin 1993: every conditional maximisation raises ``Q``, so ``L`` never decreases):

* **Mean parameters** (``LinearGaussian`` weights and bias, ``Attractor`` gain and targets):
  ``Q`` is quadratic in them with the noise held, so one Newton step
  ``beta <- beta - H^-1 g`` (``g, H`` by autograd) lands on the maximiser: the
  weighted least-squares regression of each child on its parents, with the fixed
  coefficients moved to the child's side and tied parameters pooled over every CPD,
  configuration and frame that uses them. A step that would leave a Param's bounds is
  shortened to stay strictly inside (``Q`` is concave along it, so it still rises); where
  two parameters multiply (an ``Attractor`` with both gain and targets learnable) the
  joint step is replaced by one Newton step per Param.
* **Noise** (``scale`` / ``cov`` / ``scale_tril``) at the new means: ``Sigma = R / n`` with
  ``R = sum B S B^T`` pooled over what shares the Param: a scalar scale is isotropic
  (``sigma^2 = tr R / (n D)``), a ``(D,)`` scale diagonal, a covariance full. The pooling is
  read off autograd: with ``Q = Q_R + Q_n`` (the trace and log-det terms),
  ``dQ_R/dsigma = sum R_e / sigma^3`` and ``dQ_n/dsigma = -sum n_e / sigma``, so
  ``sigma_new = sigma sqrt(-(dQ_R/dsigma) / (dQ_n/dsigma))`` for every element of a scale
  Param, and ``Sigma_new = (2 Sigma G_R Sigma) / (-2 tr(Sigma G_n) / D)`` with ``G = dQ/dSigma``
  for a covariance (``Sigma = L L^T`` for ``scale_tril``, ``L_new = chol(Sigma_new)``). ``Q`` is
  unimodal in each scale, so clipping to the bounds keeps the step an ascent.
* **Tables** (``init=`` tables of static discrete latents: mixture weights): the
  normalised posterior counts of the configurations (unvisited rows kept).

Any other Param (an ``Fn`` argument, a ``Sticky`` stay, a noiseless node's mean, ...) has no
closed-form update here: ``check_gaussian_em`` refuses it and names ``engine="exact"``.

Shapes: as ``em_moments.py``; ``values`` ``{param name: constrained tensor}``.
"""
from __future__ import annotations

import torch

from ..compiler.bank_plan import BankPlan, linear_block
from ..errors import ModelError
from ..graph.cpd import Table
from .data import redeclare
from .em_moments import SmoothedStatistics, filtered_joints, last_observed, pooled, second_moments, smoothed_joints

MEAN_ARGUMENTS = {"LinearGaussian": ("weights", "bias"), "Attractor": ("gain", "targets")}
NOISE_ARGUMENTS = ("scale", "cov", "scale_tril")
REFUSAL = "use engine='exact' (gradients of the exact log-evidence) for it"


def _kind(net, node: str, cpd, path: str, first: bool) -> str | None:
    """``"mean"``, ``"noise"`` or ``"table"`` for a Param at ``path`` of ``cpd``; ``None``: no closed form."""
    root = path.split(".")[0]
    if root in NOISE_ARGUMENTS and cpd.family in ("LinearGaussian", "Attractor", "Gaussian", "Kinematic"):
        return "noise"
    if root in MEAN_ARGUMENTS.get(cpd.family, ()):
        return "mean"
    spec = net.nodes[node]
    if isinstance(cpd, Table) and path == "probs" and first and spec.static and not spec.observed:
        return "table"
    return None


def check_gaussian_em(net, params: dict) -> dict:
    """``{param name: kind}`` for every learnable Param, or ``ModelError`` naming one without a closed form."""
    names = {id(p): n for n, p in params.items()}
    kinds: dict = {}
    for node, spec in net.nodes.items():
        for first, cpd in ((True, spec.init), (False, spec.cpd)):
            for path, param in cpd.params() if cpd is not None else ():
                name = names[id(param)]
                kind = _kind(net, node, cpd, path, first or spec.init is None)
                if kind is None:
                    raise ModelError(
                        f"msp.fit(engine='em'): Param {name!r} (node {node!r}, the {path!r} argument of a "
                        f"{cpd.family} CPD) has no closed-form EM update (EM updates LinearGaussian/Attractor "
                        f"means, Gaussian noise and the init tables of static discrete latents); {REFUSAL}")
                if kinds.setdefault(name, kind) != kind:
                    raise ModelError(f"msp.fit(engine='em'): Param {name!r} is tied between a {kinds[name]} and a "
                                     f"{kind} argument (node {node!r}, {path!r}); EM updates each kind in closed "
                                     f"form only on its own; untie it or {REFUSAL}")
    return kinds


def _free(param, value: torch.Tensor):
    """A Param whose value *is* ``value`` (no transform), so autograd differentiates the constrained value."""
    clone = param.with_unconstrained(value)
    clone.simplex, clone.positive, clone.lower, clone.upper = False, False, None, None
    return clone


def network_at(objective, values: dict, kinds: dict, clamped: dict):
    """The network with every Param at its constrained value ``values[name]`` (tables through their simplex)."""
    by_id = {}
    for name, param in objective.params.items():
        if kinds[name] == "table":
            by_id[id(param)] = param.with_unconstrained(torch.log(values[name]))
        else:
            by_id[id(param)] = _free(param, values[name])
    return redeclare(objective.net, lambda param: by_id.get(id(param), param), clamped)


def _input_keys(plan: BankPlan) -> tuple:
    keys = set()
    for slice_plan, first in ((plan.first_plan, True), (plan.step_plan, False)):
        for cpd in plan.slice_cpds(slice_plan, first).values():
            keys |= {(ref.name, ref.lag) for ref in cpd.parents if ref.name in plan.inputs}
    return tuple(sorted(keys))


def expectations(net, observations: dict) -> SmoothedStatistics:
    """E-step for one group: the bank's filter for weights and evidence, then the two-slice RTS moments."""
    from ..compiler.exact_bank import KalmanBank

    bank = KalmanBank(net, backend="torch")
    if bank.plan.discrete_inputs:
        raise ModelError(f"msp.fit(engine='em'): input node {bank.plan.discrete_inputs[0]!r} is discrete (it picks "
                         f"the maps frame by frame); the closed-form M-step does not pool over it -- use "
                         f"engine='exact' (gradients)")
    with torch.no_grad():
        _, log_joint, _, model, _ = bank.filter(observations)
        z, mask, _, inputs, _, _, frames = bank.observation_arrays(observations)
        present = torch.as_tensor(mask)
        final = torch.as_tensor(log_joint[-1])
        weights = torch.softmax(final, -1)
        joints = filtered_joints(model, z.double(), present)
        smoothed = smoothed_joints(joints, bank.plan.num_latent, bank.plan.num_observed)
        keys = _input_keys(bank.plan)
        moments = second_moments(smoothed, inputs, keys)
        _, mode, mode_values = bank.plan.trajectories(frames)
        num_modes = next(iter(mode_values.values())).shape[0] if mode_values else 1
        step, step_count, first, first_count = pooled(moments, weights, last_observed(present), mode, num_modes)
    return SmoothedStatistics(step, step_count, first, first_count, weights.sum(0), keys, mode_values,
                              float(torch.logsumexp(final, -1).sum()))


def _residual_maps(plan: BankPlan, keys: tuple, frames_modes: dict) -> tuple:
    """``(B_step (M, N, A), G_step (M, N, N), B_first (K, N_0, A), G_first (K, N_0, N_0))`` (differentiable)."""
    dtype, device, n = plan.dtype, plan.device, plan.num_latent
    order = torch.as_tensor(plan.order)
    step_plan, first_plan = plan.step_plan, plan.first_plan
    count = next(iter(frames_modes.values())).shape[0] if frames_modes else 1
    M, C, c, G, weights = linear_block(step_plan, plan.slice_cpds(step_plan, False), frames_modes, count,
                                        plan.latent_layout, n, dtype, device, plan.inputs)
    eye = torch.eye(M.shape[-1], dtype=dtype)
    step = torch.cat([-C, (eye - M)[..., order], *_input_blocks(weights, keys, plan, count, M.shape[1]),
                      -c.unsqueeze(-1)], -1)
    M0, _, c0, G0, weights0 = linear_block(first_plan, plan.slice_cpds(first_plan, True), plan.configurations,
                                            plan.num_configs, {}, 0, dtype, device, plan.inputs)
    eye0 = torch.eye(M0.shape[-1], dtype=dtype)
    first = torch.cat([torch.zeros(plan.num_configs, M0.shape[1], n, dtype=dtype),
                       (eye0 - M0) @ plan.first_embed.T,
                       *_input_blocks(weights0, keys, plan, plan.num_configs, M0.shape[1]), -c0.unsqueeze(-1)], -1)
    return step, G, first, G0


def _input_blocks(weights: dict, keys: tuple, plan: BankPlan, count: int, rows: int) -> list:
    return [-weights[key] if key in weights else
            torch.zeros(count, rows, plan.inputs[key[0]], dtype=plan.dtype) for key in keys]


def _node_terms(node: str, residual, factor, moments, counts) -> tuple:
    """``(Q_R, Q_n)`` of one node's rows: ``-1/2 sum_m tr(Sigma^-1 B S B^T)`` and ``-sum_m n_m/2 log det Sigma``."""
    visited = counts > 0
    if not bool(visited.any()):
        return 0.0, 0.0
    residual, factor, moments, counts = residual[visited], factor[visited], moments[visited], counts[visited]
    cov = factor @ factor.transpose(-1, -2)
    lower, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        raise ModelError(f"msp.fit(engine='em'): node {node!r} has learnable parameters but no noise (a zero "
                         f"scale), so EM's posterior pins it and cannot move them; give it a positive scale or "
                         f"{REFUSAL}")
    spread = residual @ moments @ residual.transpose(-1, -2)
    trace = torch.cholesky_solve(spread, lower).diagonal(dim1=-2, dim2=-1).sum()
    log_det = (counts * torch.log(lower.diagonal(dim1=-2, dim2=-1)).sum(-1)).sum()
    return -0.5 * trace, -log_det


def expected_log_likelihood(net, stats: SmoothedStatistics) -> tuple:
    """``(Q_R, Q_n)`` of the real nodes with learnable parameters, in the network ``net`` (differentiable)."""
    plan = BankPlan(net, dtype=torch.float64)
    step, noise, first, noise0 = _residual_maps(plan, stats.input_keys, stats.mode_values)
    total_r, total_n = 0.0, 0.0
    for plan_slice, maps, factors, moments, counts, is_first in (
            (plan.step_plan, step, noise, stats.step, stats.step_count, False),
            (plan.first_plan, first, noise0, stats.first, stats.first_count, True)):
        for name in plan_slice.block:
            spec = net.nodes[name]
            cpd = spec.slice0_cpd() if is_first else spec.step_cpd()
            if not cpd.params():
                continue
            rows = plan_slice.layout[name]
            term_r, term_n = _node_terms(name, maps[:, rows], factors[:, rows, rows], moments, counts)
            total_r, total_n = total_r + term_r, total_n + term_n
    return total_r, total_n


__all__ = ["check_gaussian_em", "expectations", "expected_log_likelihood", "network_at"]
