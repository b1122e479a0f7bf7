"""``msp.fit``: learn a network's ``msp.Param`` values from demonstrations by gradient ascent on the evidence.

The objective is the total log-evidence of the demonstrations,

    L(theta) = sum_b log p(z_b | theta)            (unsupervised: latents marginalised)
    L(theta) = sum_b log p(z_b | i = y_b, theta)   (labels={"i": y}: the action clamped),

as a function of the unconstrained parameters ``theta`` (``graph/params.py``),
maximised with Adam on ``-L / frames`` (frames = observed frames in all
demonstrations, so ``lr`` means the same for small and large data sets).

Engines and their gradients
---------------------------
* ``engine="exact"`` (the default wherever ``msp.exact`` applies: all-discrete
  networks, and the Kalman bank for linear-Gaussian networks with static
  discrete latents). ``L`` is computed exactly by torch code (forward filtering
  or Kalman filters with a log-sum-exp over configurations), so autograd gives
  the exact gradient ``dL/dtheta`` -- the tests hold it against finite
  differences at 1e-4 relative error in float64.
* ``engine="em"``: no gradient estimate, a closed-form M-step on exact smoothed
  statistics, so ``L`` never decreases: Baum-Welch for ``Table`` Params of
  all-discrete networks (``em.py``), and for linear-Gaussian networks on the
  Kalman bank the RTS-smoothed two-slice moments with closed-form regression and
  noise updates (``em_gaussian.py``: ``LinearGaussian`` weights and bias,
  ``Attractor`` gain and targets, ``scale``/``cov``/``scale_tril`` noise, the
  init tables of static discrete latents). A Param with no closed-form update is
  a ``ModelError`` naming it and ``engine="exact"``. ``engine=None`` does not pick
  EM: its convergence is linear at a rate set by the fraction of missing
  information (hundreds of iterations where the latent state is poorly observed,
  ``BENCHMARKS.md``), while the gradient fit handles every Param; choose EM for
  full covariances (a gradient step can leave the PSD cone) and wherever a
  learning rate is unwelcome.
* ``engine="svi"``: Pyro SVI with an ``AutoNormal`` guide (``svi.py``) for models
  with ``Fn`` CPDs: the single-sample pathwise gradient of the ELBO, unbiased for
  the ELBO, whose optimum carries the guide's variational bias.
* ``engine="smc"``: ``L`` is replaced by the SMC estimate ``log Z_hat`` with the
  same random numbers at every step (``seed``), and the gradient is autograd
  through the reparameterised draws with the resampling indices held fixed.
  That is the gradient of a biased objective: ``E[log Z_hat] <= log Z``
  (Jensen), and dropping the score-function terms of resampling biases the
  gradient further (Maddison et al. 2017, Naesseth et al. 2018, Le et al. 2018);
  the bias shrinks as ``particles`` grows. Use it for models without an exact
  engine and check the result against a larger ``particles``.
  The Rao-Blackwellised filter (what a switching model compiles to), the
  optimal proposal and the bootstrap filter run on the planned kernels and are
  differentiated by a replay of their run (``inference/fused_gradient.py``,
  ``compiler/fused_replay.py``), user proposals too.

A step whose evidence or gradient is not finite stops the fit with
``FitDivergedError``, whose ``fit`` holds the best parameters seen. The fit
stops early on a plateau: when the best evidence has risen by less than
``tolerance`` nats per frame over the last ``patience`` steps.

Shapes: ``B`` demonstrations, ``T`` frames; ``history`` ``(steps,)`` or fewer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..errors import InferenceError, ModelError
from ..graph.dbn import DBN
from .data import Demonstrations, demonstrations, redeclare


class FitDivergedError(InferenceError):
    """A fit whose evidence or gradient stopped being finite; ``.fit`` holds the best parameters seen."""

    def __init__(self, message: str, fit: Fit):
        super().__init__(message)
        self.fit = fit


@dataclass
class Fit:
    """The result of ``msp.fit``.

    ``net``: a DBN with the learned values (still ``msp.Param``, so it saves, loads
    and refines); ``params``: ``{"node.argument": value}`` (constrained, float64);
    ``history``: total log-evidence (nats, all demonstrations) at every step, float64
    ``(steps,)`` or fewer with early stopping; ``best_step``: the step whose
    parameters are returned; ``stopped``: ``"plateau"`` or ``"steps"``.
    """

    net: DBN
    params: dict
    history: torch.Tensor
    engine: str
    best_step: int
    stopped: str
    frames: int

    @property
    def log_evidence(self) -> float:
        """Total log-evidence at the returned parameters."""
        return float(self.history[self.best_step])

    @property
    def log_evidence_per_frame(self) -> float:
        return self.log_evidence / self.frames


def learnable(net: DBN) -> dict:
    """``{"node.argument": Param}`` in declaration order (``"node.init.argument"`` for init CPDs).

    A Param object used in several CPDs is one parameter (tied), named where it first appears.
    """
    found, seen = {}, set()
    for name, node in net.nodes.items():
        for prefix, cpd in ((f"{name}.init.", node.init), (f"{name}.", node.cpd)):
            for path, param in cpd.params() if cpd is not None else ():
                if id(param) not in seen:
                    seen.add(id(param))
                    found[prefix + path] = param
    return found


# None: exact where it applies, else SMC; "em": Baum-Welch (em.py) or linear-Gaussian EM (em_gaussian.py);
# "svi": Pyro SVI (svi.py).
ENGINES = (None, "exact", "em", "smc", "svi")


def resolve_engine(net: DBN, engine: str | None) -> str:
    """The engine asked for (checked), or ``"exact"`` where an exact engine applies, else ``"smc"``."""
    from ..compiler.exact import exact

    if engine not in ENGINES:
        raise ModelError(f"msp.fit: engine={engine!r}; use None (exact where it applies, else SMC), "
                         f"{', '.join(repr(e) for e in ENGINES[1:])}")
    if engine in ("smc", "svi"):
        return engine
    try:
        exact(net)
    except ModelError as error:
        if engine in ("exact", "em"):
            raise ModelError(f"msp.fit(engine={engine!r}): {error}; use engine='smc' or 'svi'") from None
        return "smc"
    return engine or "exact"


class Objective:
    """``L(theta)``: the demonstrations' total log-evidence as a differentiable function of ``theta``.

    ``objective(theta)`` takes ``{"node.argument": unconstrained tensor}`` and
    returns a scalar tensor; ``per_demonstration(theta)`` returns ``(B,)``.
    """

    def __init__(self, net: DBN, demos: Demonstrations, engine: str | None = None, particles: int = 500,
                 seed: int = 0):
        self.net, self.demos = net, demos
        self.params = learnable(net)
        self.engine = resolve_engine(net, engine)
        self.particles, self.seed = particles, seed
        self.groups = self._label_groups()

    def _label_groups(self) -> list:
        labels = self.demos.labels
        if not labels:
            return [({}, torch.arange(self.demos.count))]
        names = sorted(labels)
        keys = torch.stack([labels[n] for n in names], -1)
        groups = []
        for key in torch.unique(keys, dim=0):
            index = (keys == key).all(-1).nonzero().squeeze(-1)
            groups.append((dict(zip(names, key.tolist())), index))
        return groups

    def network(self, theta: dict, clamped: dict | None = None) -> DBN:
        """The network at ``theta`` (Params keep their constraints), optionally with labelled nodes clamped."""
        by_id = {id(p): p.with_unconstrained(theta[n]) for n, p in self.params.items()}
        return redeclare(self.net, lambda param: by_id.get(id(param), param), clamped)

    def _log_evidence(self, net: DBN, observations: dict) -> torch.Tensor:
        if self.engine in ("exact", "em"):
            from ..compiler.exact import exact

            return torch.as_tensor(exact(net).run(observations).log_evidence).reshape(-1)
        from ..compiler.compile import compile as compile_smc

        smc = compile_smc(net, particles=self.particles, seed=self.seed, dtype=torch.float64)
        value = torch.as_tensor(smc.run(observations).log_evidence).reshape(-1)
        if not value.requires_grad:
            raise ModelError(f"msp.fit(engine='smc'): the SMC engine ({smc.method}) gives no gradient for DBN "
                             f"{self.net.name!r}; use an exact engine or a model whose CPDs are built-in families")
        return value

    def per_demonstration(self, theta: dict) -> torch.Tensor:
        values = torch.zeros(self.demos.count, dtype=torch.float64)
        for clamped, index in self.groups:
            values = values.index_put((index,), self._log_evidence(self.network(theta, clamped),
                                                                   self.demos.subset(index)))
        return values

    def __call__(self, theta: dict) -> torch.Tensor:
        return self.per_demonstration(theta).sum()

    def initial(self) -> dict:
        return {n: p.unconstrained.detach().clone() for n, p in self.params.items()}


def _plateau(best: list, patience: int, threshold: float) -> bool:
    return len(best) > patience and best[-1] - best[-1 - patience] < threshold


def fit(net: DBN, data, *, labels=None, steps: int = 200, lr: float = 0.05, engine: str | None = None,
        particles: int = 500, seed: int = 0, progress: bool = False, patience: int = 20,
        tolerance: float = 1e-4) -> Fit:
    """Learn the ``msp.Param`` values of ``net`` from demonstrations; see the module docstring.

    Parameters
    ----------
    data : ``{"z": (B, T, D)}`` NaN-padded, or a list of ``{"z": (T_k, D)}`` dicts.
    labels : ``{"i": (B,) ints}`` clamps a static discrete latent per demonstration.
    engine : ``None`` (exact where it applies, else SMC), ``"exact"``, ``"em"`` (Baum-Welch for
        discrete tables; RTS-smoothed moments for linear-Gaussian Params), ``"smc"`` or ``"svi"``
        (Pyro SVI with an autoguide, for ``Fn`` models).
    particles, seed : the SMC engine's particles and (common) random numbers; for SVI, the particle
        smoother that starts the guide, and Pyro's seed. ``lr`` is Adam's step (unused by EM).
    patience, tolerance : stop when the best log-evidence rose by less than
        ``tolerance`` nats per frame over ``patience`` steps.

    Returns ``Fit``; raises ``FitDivergedError`` (``.fit`` = best so far) on NaN/inf.
    """
    demos = demonstrations(net, data, labels)
    objective = Objective(net, demos, engine, particles, seed)
    if not objective.params:
        raise ModelError(f"msp.fit: DBN {net.name!r} has nothing learnable; wrap the numbers to learn in "
                         f"msp.Param, e.g. cpd.Attractor(targets, gain=msp.Param(1.0, positive=True), ...)")
    if steps < 1:
        raise ModelError(f"msp.fit: steps={steps}; give at least 1 step")
    frames = int(demos.frames.sum())
    if objective.engine in ("em", "svi"):
        return _fit_other(objective, steps, lr, seed, patience, tolerance, frames, progress)
    theta = {n: t.requires_grad_() for n, t in objective.initial().items()}
    optimizer = torch.optim.Adam(list(theta.values()), lr=lr)
    history, best_trace = [], []
    best = (-math.inf, objective.initial(), 0)

    def result(stopped: str) -> Fit:
        return _make_fit(objective, best[1], history, best[2], stopped, frames)

    bar = _progress(steps, progress)
    for step in range(steps):
        optimizer.zero_grad()
        value = _evaluate(objective, theta, step, result)
        (-value / frames).backward()
        if not all(bool(torch.isfinite(t.grad).all()) for t in theta.values() if t.grad is not None):
            _diverged(f"the gradient at step {step} is not finite", result)
        history.append(float(value.detach()))
        if history[-1] > best[0]:
            best = (history[-1], {n: t.detach().clone() for n, t in theta.items()}, step)
        best_trace.append(best[0])
        if bar is not None:
            bar.update(1)
            bar.set_postfix(log_evidence_per_frame=f"{history[-1] / frames:.4f}")
        if _plateau(best_trace, patience, tolerance * frames):
            break
        optimizer.step()
    if bar is not None:
        bar.close()
    return result("plateau" if len(history) < steps else "steps")


def _make_fit(objective: Objective, theta: dict, history: list, best_step: int, stopped: str, frames: int) -> Fit:
    values = {n: p.transform(theta[n]).detach() for n, p in objective.params.items()}
    return Fit(objective.network(theta), values, torch.tensor(history, dtype=torch.float64), objective.engine,
               best_step, stopped, frames)


def _fit_other(objective: Objective, steps: int, lr: float, seed: int, patience: int, tolerance: float,
               frames: int, progress: bool) -> Fit:
    """EM (``em.py``) or Pyro SVI (``svi.py``): their own loops, the same ``Fit`` and divergence handling."""
    bar = _progress(steps, progress)
    try:
        if objective.engine == "em":
            from .em import all_discrete, check_em, run_em
            from .em_update import run_gaussian_em

            if all_discrete(objective.net):
                check_em(objective.net, objective.params)
                history, theta, best_step, stopped = run_em(objective, steps, tolerance, frames, bar)
            else:
                history, theta, best_step, stopped = run_gaussian_em(objective, steps, tolerance, frames, bar)
        else:
            from .svi import run_svi

            history, theta, best_step, stopped = run_svi(objective, steps, lr, seed, patience, tolerance, frames,
                                                         bar)
    finally:
        if bar is not None:
            bar.close()
    if stopped not in ("plateau", "steps"):
        _diverged(stopped, lambda state: _make_fit(objective, theta, history, best_step, state, frames))
    return _make_fit(objective, theta, history, best_step, stopped, frames)


def _evaluate(objective: Objective, theta: dict, step: int, result) -> torch.Tensor:
    try:
        value = objective(theta)
    except InferenceError as error:
        _diverged(f"inference failed at step {step} ({error})", result)
    except ModelError as error:
        if step == 0:
            raise
        # The initial network was valid, so the steps drove a value out of range (a scale underflowing to 0).
        _diverged(f"the parameters left their valid range at step {step} ({error})", result)
    if not bool(torch.isfinite(value)):
        _diverged(f"the log-evidence at step {step} is {float(value.detach())}", result)
    return value


def _diverged(what: str, result):
    fit = result("diverged")
    raise FitDivergedError(
        f"msp.fit diverged: {what}. The best parameters seen (step {fit.best_step}) are in error.fit; lower lr= "
        f"or start the Params nearer the data", fit)


def _progress(steps: int, progress: bool):
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=steps, desc="fit", unit="step")


__all__ = ["Fit", "FitDivergedError", "Objective", "fit", "learnable", "resolve_engine"]
