"""EM for discrete tables (Baum-Welch): ``msp.fit(net, data, engine="em")``.

For an all-discrete DBN the log-evidence ``L = log sum_paths prod_f P_f`` is a
multilinear function of the table entries, so the expected count of a family
configuration is the derivative with respect to the entry's logarithm
(Eisner 2016, "Inside-outside and forward-backward algorithms are just backprop"):

    N_f(u, x) = sum_b sum_t p(x_t = x, u_t = u | z_b) = d L / d phi_f(u, x)  at  phi = 0,

where each table is tilted as ``P_f(u, x) * exp(phi_f(u, x))``. One forward
pass with ``phi`` as a leaf and one reverse pass of autograd therefore give
exactly the forward-backward (smoothed two-slice) marginals of every family,
summed over frames and demonstrations (``tests/test_learning_em.py`` holds them
against an explicit alpha-beta recursion). The M-step is closed form:

    P_new(x | u) = N(u, x) / sum_x' N(u, x')

(a row never visited keeps its value; a structural zero has count zero and
stays zero). A Param tied across several tables sums their counts. Each EM
iteration cannot lower ``L`` (Dempster, Laird and Rubin 1977), so
``fit.history`` rises monotonically; the fit stops when one iteration gains
less than ``tolerance`` nats per frame (``stopped == "plateau"``).

Labels: the labelled node is clamped per group of demonstrations (as for the
gradient engines), so the objective is ``sum_b log p(z_b | i = y_b)``; the
clamped node's own prior table gets no counts and keeps its value.

Shapes: counts have the shape of their table, ``(*parent_cards, card)``.
"""
from __future__ import annotations

import math

import torch

from ..errors import ModelError
from ..graph.cpd import Table
from ..graph.dbn import DBN


def all_discrete(net: DBN) -> bool:
    """True when every node of a slice is discrete (Baum-Welch); else EM runs on the Kalman bank (em_gaussian.py)."""
    from ..graph.spaces import Discrete

    return all(isinstance(net.nodes[n].space, Discrete) for n in net.validate().step_order)


def check_em(net: DBN, params: dict) -> None:
    """``ModelError`` unless every learnable Param is a ``Table``'s probabilities in an all-discrete network."""
    from ..graph.spaces import Discrete

    structure = net.validate()
    real = [n for n in structure.step_order if not isinstance(net.nodes[n].space, Discrete)]
    if real:
        raise ModelError(f"msp.fit(engine='em'): EM runs Baum-Welch on all-discrete networks; node {real[0]!r} of "
                         f"DBN {net.name!r} is real-valued; use engine='exact' (gradients of the exact evidence)")
    names = {id(p): n for n, p in params.items()}
    for node in net.nodes.values():
        for cpd in (node.init, node.cpd):
            for path, param in cpd.params() if cpd is not None else ():
                if not (isinstance(cpd, Table) and path == "probs"):
                    raise ModelError(
                        f"msp.fit(engine='em'): Param {names.get(id(param), path)!r} is the {path!r} argument of a "
                        f"{cpd.family} CPD; EM updates Table probabilities in closed form only; declare it as a "
                        f"cpd.Table, make it a constant, or use engine='exact'")


def _tilted_engine(net: DBN, names_by_tensor: dict, tilts: dict):
    """The network's forward filter with each learnable table multiplied by ``exp(phi)`` (``phi`` = 0, a leaf)."""
    from ..compiler.exact import discrete_forward, discrete_template
    from ..inference.exact_discrete import DiscreteForward, Factor, TwoSlice

    structure = net.validate()
    template = discrete_template(net)
    plain = discrete_forward(net)

    def tilt(factor, cpd):
        param = dict(cpd.params()).get("probs") if isinstance(cpd, Table) else None
        name = names_by_tensor.get(id(getattr(param, "unconstrained", None)))
        if name is None or factor.table is None:
            return factor
        phi = tilts.setdefault(name, torch.zeros(factor.table.shape, dtype=torch.float64, requires_grad=True))
        return Factor(factor.child, factor.parents, factor.table.detach() * torch.exp(phi))

    first = tuple(tilt(f, net.nodes[n].slice0_cpd()) for f, n in zip(template.first, structure.slice0))
    step = tuple(tilt(f, net.nodes[n].step_cpd()) for f, n in zip(template.step, structure.step_order))
    tilted = TwoSlice(template.cards, first, step, template.observed)
    return DiscreteForward(tilted, plain.check_observations, dtype=torch.float64)


def expected_counts(objective, theta: dict) -> tuple[float, dict]:
    """E-step: ``(L, {param name: expected counts})`` at ``theta`` (the labelled groups clamped)."""
    names_by_tensor = {id(t): n for n, t in theta.items()}
    tilts: dict = {}
    total = torch.zeros((), dtype=torch.float64)
    for clamped, index in objective.groups:
        engine = _tilted_engine(objective.network(theta, clamped), names_by_tensor, tilts)
        total = total + torch.as_tensor(engine.run(objective.demos.subset(index)).log_evidence).sum()
    if tilts:
        total.backward()
    return float(total.detach()), {n: phi.grad for n, phi in tilts.items()}


def maximise(objective, theta: dict, counts: dict) -> dict:
    """M-step: each table's rows set to its normalised expected counts (unvisited rows kept)."""
    updated = {}
    for name, value in theta.items():
        if name not in counts or counts[name] is None:
            updated[name] = value
            continue
        old = objective.params[name].transform(value)
        count = counts[name].clamp_min(0.0)   # float round-off can leave -1e-17 on a structural zero
        rows = count.sum(-1, keepdim=True)
        table = torch.where(rows > 0, count / rows.clamp_min(1e-300), old)
        updated[name] = torch.log(table)
    return updated


def iterate(e_step, m_step, state, steps: int, tolerance: float, frames: int, progress, *, theta_of=lambda s: s,
            failures: tuple = ()) -> tuple[list, dict, int, str]:
    """The EM loop both kinds of EM share; ``(history, best theta, best step, stopped)``.

    ``e_step(state) -> (log-evidence, statistics)``; ``m_step(state, statistics) -> state``; ``theta_of(state)``:
    the unconstrained parameters kept as the best seen. Stops on a plateau (a rise under ``tolerance`` nats per
    frame), on a non-finite log-evidence, or when the E-step raises one of ``failures`` after the first
    iteration (at the first, the error is the model's fault and is raised).
    """
    history, best, stopped = [], (-math.inf, theta_of(state), 0), "steps"
    for step in range(steps):
        try:
            value, statistics = e_step(state)
        except failures as error:
            if step == 0:
                raise
            return history, best[1], best[2], f"the E-step at iteration {step} failed ({error})"
        if not math.isfinite(value):
            return history, best[1], best[2], f"the log-evidence at step {step} is {value}"
        history.append(value)
        if value > best[0]:
            best = (value, theta_of(state), step)
        if progress is not None:
            progress.update(1)
            progress.set_postfix(log_evidence_per_frame=f"{value / frames:.4f}")
        if step > 0 and history[-1] - history[-2] < tolerance * frames:
            stopped = "plateau"
            break
        state = m_step(state, statistics)
    return history, best[1], best[2], stopped


def run_em(objective, steps: int, tolerance: float, frames: int, progress) -> tuple[list, dict, int, str]:
    """Baum-Welch on the tables; ``(history, best theta, best step, stopped)`` (``iterate``)."""
    return iterate(lambda theta: expected_counts(objective, theta),
                   lambda theta, counts: maximise(objective, theta, counts),
                   objective.initial(), steps, tolerance, frames, progress)


__all__ = ["check_em", "expected_counts", "iterate", "maximise", "run_em"]
