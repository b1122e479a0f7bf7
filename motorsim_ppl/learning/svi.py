"""Pyro SVI for models no exact engine covers: ``msp.fit(net, data, engine="svi")``.

The network's CPDs (``Fn`` callables included) are run as one Pyro model over
whole demonstrations: a plate over the ``B`` demonstrations and, frame by
frame, a ``pyro.sample`` site per node (``{node}_{group}_{t}``), with the
CPD's distribution from ``interop/pyro.py`` and ``obs=`` for observed nodes
(missing frames masked out). The learnable Params are ``pyro.param``s holding
their unconstrained values ``theta`` (so constraints hold as in the other
engines), and every real latent gets a Gaussian from an autoguide
(``pyro.infer.autoguide.AutoNormal``: one mean and scale per latent value).
SVI maximises the evidence lower bound

    ELBO(theta, phi) = E_q_phi[log p_theta(z, x) - log q_phi(x)] <= log p_theta(z)

with Adam (``lr``) on the reparameterised (pathwise) single-sample gradient
estimate (``Trace_ELBO``), which is unbiased for the ELBO's gradient. The
objective itself is biased: ``log p(z) - ELBO = KL(q || p(x | z))``, so theta
is pulled towards models whose posterior the mean-field guide can represent
(variational bias, e.g. noise scales shrunk where the true posterior is
correlated across frames). ``fit.history`` records the single-sample ELBO at
every step (nats, noisy); the fit stops when the mean ELBO of the last
``5 * patience`` steps exceeds that of the ``5 * patience`` before by less than
``tolerance`` nats per frame, and returns the last parameters. The guide's means
start at the particle smoother's (``msp.compile(...).smooth``) at the initial
parameters, its scales at 0.01.

Discrete latents cannot be reparameterised: every discrete latent must be
clamped by ``labels`` (a point mass per demonstration) or have a single value;
any other is a ``ModelError`` naming the node and the fix (``engine="smc"``).

Shapes: observations ``(B, T, D)`` per group of labelled demonstrations.
"""
from __future__ import annotations

import math
import warnings

import pyro
import torch
from pyro.infer import SVI, Trace_ELBO
from pyro.infer.autoguide import AutoNormal
from pyro.infer.autoguide.initialization import init_to_feasible

from ..errors import ModelError
from ..graph.spaces import Discrete
from ..interop.pyro import PyroSlices, as_pyro


def check_svi(objective) -> None:
    """``ModelError`` unless every discrete latent is clamped by labels."""
    structure = objective.net.validate()
    clamped = set(objective.demos.labels)
    for name in structure.latent:
        space = objective.net.nodes[name].space
        if isinstance(space, Discrete) and space.card > 1 and name not in clamped:
            raise ModelError(f"msp.fit(engine='svi'): discrete latent {name!r} cannot be reparameterised by the "
                             f"Gaussian autoguide; clamp it with labels={{{name!r}: ...}} (a static latent) or use "
                             f"engine='smc'")


class SequenceModel:
    """The demonstrations' joint density as a Pyro model, one plate per group of labelled demonstrations."""

    def __init__(self, objective):
        self.objective = objective
        self.names = list(objective.params)

    def theta(self, initial: dict | None = None) -> dict:
        initial = initial or {}
        return {n: pyro.param(f"theta.{n}", lambda n=n: initial[n]) for n in self.names}

    def __call__(self, initial: dict | None = None) -> None:
        theta = self.theta(initial)
        for group, (clamped, index) in enumerate(self.objective.groups):
            net = self.objective.network(theta, clamped)
            data = self.objective.demos.subset(index)
            # Clamped by a label, or a one-value node: a constant, not a sample site.
            constants = {n: int(clamped.get(n, 0)) for n in net.validate().latent
                         if isinstance(net.nodes[n].space, Discrete)}
            with pyro.plate(f"demonstrations_{group}", len(index), dim=-1):
                self._sequence(PyroSlices(net, dtype=torch.float64), data, constants, group, len(index))

    def _sequence(self, slices: PyroSlices, data: dict, constants: dict, group: int, count: int) -> None:
        frames = next(iter(data.values())).shape[1]
        previous: dict = {}
        for t in range(frames):
            values: dict = {}
            first = t == 0
            for name in slices.orders[first]:
                cpd = slices.cpds[first][name]
                parents = [values[ref.name] if ref.lag == 0 else previous[ref.name] for ref in cpd.parents]
                if name in constants:
                    values[name] = torch.full((count,), constants[name], dtype=torch.long)
                elif name in slices.inputs:
                    values[name] = data[name][:, t]
                elif name in slices.observed:
                    values[name] = self._observe(name, cpd, parents, data[name][:, t], slices, group, t)
                else:
                    values[name] = pyro.sample(f"{name}_{group}_{t}", as_pyro(cpd.distribution(parents)))
            previous = values

    @staticmethod
    def _observe(name, cpd, parents, value, slices, group, t):
        discrete = isinstance(slices.spaces[name], Discrete)
        present = value >= 0 if discrete else ~torch.isnan(value).any(-1)
        filled = value.clamp_min(0) if discrete else torch.nan_to_num(value, nan=0.0)
        pyro.sample(f"{name}_{group}_{t}", as_pyro(cpd.distribution(parents)).mask(present), obs=filled)
        return filled


def smoothed_starts(objective, theta: dict) -> dict:
    """Guide means to start from: ``{site: (B, D)}`` particle-smoother means of each real latent at ``theta``.

    A guide started at zero spends many steps walking to the data (and may explain it by
    inflating the observation noise on the way); the genealogy smoother of ``msp.compile``
    (``particles``, ``seed``) puts it near the posterior at the initial parameters.
    """
    from ..compiler.compile import compile as compile_smc

    starts = {}
    for group, (clamped, index) in enumerate(objective.groups):
        net = objective.network({n: t.detach() for n, t in theta.items()}, clamped)
        smc = compile_smc(net, particles=objective.particles, seed=objective.seed, dtype=torch.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # a poor initial model may degenerate: these are only starting points
            means = smc.smooth(objective.demos.subset(index)).means
        for name, mean in means.items():
            mean = mean if mean.dim() == 3 else mean.unsqueeze(0)
            for t in range(mean.shape[1]):
                if bool(torch.isfinite(mean[:, t]).all()):
                    starts[f"{name}_{group}_{t}"] = mean[:, t]
    return starts


def run_svi(objective, steps: int, lr: float, seed: int, patience: int, tolerance: float, frames: int,
            bar) -> tuple[list, dict, int, str]:
    """SVI steps; ``(history of ELBOs, last theta, last step, stopped)``."""
    check_svi(objective)
    pyro.clear_param_store()
    pyro.set_rng_seed(seed)
    model = SequenceModel(objective)
    initial = objective.initial()
    starts = smoothed_starts(objective, initial)
    guide = AutoNormal(model, init_loc_fn=lambda site: starts.get(site["name"], init_to_feasible(site)),
                       init_scale=0.01)
    svi = SVI(model, guide, pyro.optim.Adam({"lr": lr}), loss=Trace_ELBO())
    history: list = []
    theta = initial
    window = 5 * patience   # the single-sample ELBO is noisy: compare means over longer windows
    stopped = "steps"
    for step in range(steps):
        loss = svi.step(initial)
        if not math.isfinite(loss):
            return history, theta, max(len(history) - 1, 0), f"the ELBO at step {step} is {-loss}"
        history.append(-loss)
        theta = {n: pyro.param(f"theta.{n}").detach().clone() for n in model.names}
        if bar is not None:
            bar.update(1)
            bar.set_postfix(elbo_per_frame=f"{history[-1] / frames:.4f}")
        if len(history) >= 2 * window:
            recent = sum(history[-window:]) / window
            before = sum(history[-2 * window:-window]) / window
            if recent - before < tolerance * frames:
                stopped = "plateau"
                break
    return history, theta, len(history) - 1, stopped


__all__ = ["SequenceModel", "check_svi", "run_svi"]
