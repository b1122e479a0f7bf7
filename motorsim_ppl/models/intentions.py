"""Distal intentions over sequences of reaches: a two-layer hierarchy (paper §4).

An intention ``j`` ("pour": reach the bottle, then the glass) selects a
sequence of proximal actions; a progress variable ``s_t`` walks through it and
the action ``i_t = sequences[j][s_t]`` is the context of the reaching layer
below, whose inverse-forward pair for target ``i_t`` explains the hand::

    j            ~ p(j)                                   static intention
    s_t | s, j   ~ advance with hazard h                  progress through sequences[j]
    i_t          = sequences[j][s_t]                      proximal action (deterministic)
    u_t | x, i   ~ N(gain (g_i - x_{t-1}), sigma_i^2)     inverse model   (as models/reaching.py)
    x_t | x, u   ~ N(x_{t-1} + dt u_t, sigma_f^2)         forward model
    z_t | x_t    ~ N(x_t, sigma_o^2)                      observation

The intention is the prior of the actions, the actions' evidence flows back to
the intention: both through one compiled filter.

Progress models (``progress=``):

* ``"duration"`` (default): a counter ``d_t`` of the slices spent on the current
  sub-goal and a hazard ``h(d)`` from a discretised gamma duration (mean
  ``segment_duration`` s, coefficient of variation ``duration_cv``), floored at
  ``hazard_floor`` so a slow demonstrator is never ruled out. Discrete nodes
  only, so the reaching block is Rao-Blackwellised.
* ``"hazard"``: a constant hazard ``dt / segment_duration`` (geometric durations);
  also Rao-Blackwellised, but it believes in early advances.
* ``"reached"``: advance with hazard ``near_hazard`` once the hand is within
  ``radius`` of the current target (``far_hazard`` elsewhere). ``s`` then depends
  on ``x``: an ``Fn`` CPD, and the compiler falls back to the optimal proposal.

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl.models import intentions
>>> targets = np.array([[0.3, 0.3], [-0.3, 0.3], [0.0, 0.4]])
>>> net = intentions.build(targets, sequences={"pour": [0, 2], "drink": [0, 1]})
>>> sorted(net.nodes)
['d', 'i', 'j', 's', 'u', 'x', 'z']

Shapes: observations ``z`` ``(T, D)``; ``marginal("j")`` ``(T, J)`` in the
mapping's order, ``marginal("s")`` ``(T, L)``, ``marginal("i")`` ``(T, K)``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .. import cpd
from ..compiler.exact import ExactEngine
from ..compiler.exact_bank import KalmanBank
from ..compiler.program_bank import ProgramBank
from ..errors import ModelError
from ..graph import Discrete
from ..graph.layers import Hierarchy, Layer, stack
from .inverse import Hand, MinimumJerk, inverse_model
from .reaching import DEFAULTS

PROGRESS = ("duration", "hazard", "reached")


class ReachingLayer(Layer):
    """The paper's reaching task as a layer; its interface is the hand state ``x``.

    As the top layer it declares ``c, i, u, x, z`` exactly as ``reaching.build``.
    Below a context it takes the context as its action when
    ``action_given_context`` is ``None`` (the context must be ``Discrete(K)``),
    or declares ``i ~ action_given_context[context]`` (shape ``(C, K)``): drawn
    once and persisting (``Sticky(stay)`` with ``stay``) below a static context,
    as ``c -> i`` in ``reaching.build``, and redrawn in every slice below a
    changing one.
    """

    interface = "x"

    def __init__(self, targets, gain=1.0, sigma_i=0.3, sigma_f=0.005, sigma_o=0.01, x0=(0.0, 0.0), sigma_0=0.02,
                 dt=0.04, context_prior=None, action_prior=None, stay=None, action_given_context=None,
                 inverse="potential", name: str = "reach"):
        super().__init__(name)
        self.targets = np.asarray(targets, dtype=np.float64)
        if self.targets.ndim != 2 or self.targets.shape[0] < 1:
            raise ModelError(f"ReachingLayer: targets must have shape (num_targets, dim), got {self.targets.shape}")
        self.gain, self.sigma_i, self.sigma_f, self.sigma_o = gain, sigma_i, sigma_f, sigma_o
        self.x0 = np.broadcast_to(np.asarray(x0, dtype=np.float64), (self.targets.shape[1],)).copy()
        self.sigma_0, self.dt, self.stay = sigma_0, dt, stay
        self.context_prior, self.action_prior, self.action_given_context = context_prior, action_prior, \
            action_given_context
        self.inverse = inverse_model(inverse, gain=gain, sigma_i=sigma_i)

    def declare(self, scope):
        num_targets = self.targets.shape[0]
        action = self._declare_action(scope, num_targets)
        hand = Hand(self.targets, self.x0, self.sigma_0, self.sigma_f, self.sigma_o, self.dt)
        if isinstance(self.inverse, MinimumJerk):
            # The plan restarts when the action changes: the clock counts frames since the last change.
            frames = self.inverse.clock_frames(self.dt)
            self.inverse.declare(scope, hand, action, clock_given=["phase[t-1]", action, f"{action}[t-1]"],
                                 clock_table=restart_clock_table(frames, num_targets))
        else:
            self.inverse.declare(scope, hand, action)

    def _declare_action(self, scope, num_targets: int) -> str:
        if scope.context is None:
            context_prior = np.ones(1) if self.context_prior is None else np.asarray(self.context_prior, float)
            num_contexts = context_prior.shape[0]
            prior = self.action_prior if self.action_prior is not None else np.full(num_targets, 1 / num_targets)
            prior = np.broadcast_to(np.asarray(prior, dtype=np.float64), (num_contexts, num_targets)).copy()
            scope.node("c", Discrete(num_contexts), init=cpd.Table(context_prior))
            scope.node("i", Discrete(num_targets), init=cpd.Table(prior, given=["c"]),
                       cpd=cpd.Persist() if self.stay is None else cpd.Sticky(self.stay))
            return "i"
        if self.action_given_context is None:
            space = scope.context_space
            if not isinstance(space, Discrete) or space.card != num_targets:
                raise ModelError(f"layer {self.name!r}: its context {scope.context!r} is {space}, but without "
                                 f"action_given_context the context is the action and must be "
                                 f"Discrete({num_targets}) (one value per target)")
            return "context"
        table = np.asarray(self.action_given_context, dtype=np.float64)
        if scope.context_static:
            # A static context is the paper's c: the induced action persists (or is Sticky).
            step = cpd.Persist() if self.stay is None else cpd.Sticky(self.stay)
        else:
            step = cpd.Table(table, given=["context"])
        scope.node("i", Discrete(num_targets), init=cpd.Table(table, given=["context"]), cpd=step)
        return "i"


class IntentionLayer(Layer):
    """Intentions ``j`` over sequences of actions; its interface is the action ``i``.

    Parameters
    ----------
    sequences : ``{name: [action indices]}``; the order of the mapping is the order of ``j``.
    num_actions : ``K``, the number of actions of the layer below.
    prior : ``p(j)`` ``(J,)`` (default uniform), or ``p(j | context)`` ``(C, J)`` below a context.
    progress : ``"duration"``, ``"hazard"`` or ``"reached"`` (module docstring).
    segment_duration : mean time on one sub-goal, reach plus dwell, in seconds.
    hand, targets, radius, near_hazard, far_hazard : for ``"reached"``: the qualified name of the
        hand node and the targets ``(K, D)`` it reaches.
    """

    interface = "i"

    def __init__(self, sequences: dict, num_actions: int, prior=None, progress: str = "duration",
                 segment_duration: float = 1.3, duration_cv: float = 0.3, hazard_floor: float = 0.01,
                 dt: float = 0.04, hand: str = "x", targets=None, radius: float = 0.05, near_hazard: float = 0.2,
                 far_hazard: float = 0.002, name: str = "intent"):
        super().__init__(name)
        self.names, self.steps = _check_sequences(sequences, num_actions)
        if progress not in PROGRESS:
            raise ModelError(f"IntentionLayer: progress must be one of {PROGRESS}, got {progress!r}")
        for label, value in (("segment_duration", segment_duration), ("dt", dt), ("duration_cv", duration_cv)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ModelError(f"IntentionLayer: {label} must be a positive number, got {value!r}")
        if not 0.0 <= hazard_floor < 1.0:
            raise ModelError(f"IntentionLayer: hazard_floor must lie in [0, 1), got {hazard_floor!r}")
        if progress == "reached" and targets is None:
            raise ModelError("IntentionLayer: progress='reached' needs targets=(K, D) to know when one is reached")
        self.num_actions, self.prior, self.progress = num_actions, prior, progress
        self.segment_duration, self.duration_cv, self.hazard_floor, self.dt = segment_duration, duration_cv, \
            hazard_floor, dt
        self.hand, self.radius, self.near_hazard, self.far_hazard = hand, radius, near_hazard, far_hazard
        self.targets = None if targets is None else torch.as_tensor(np.asarray(targets, dtype=np.float64))

    @property
    def num_steps(self) -> int:
        """``L``, the length of the longest sequence (the cardinality of ``s``)."""
        return max(len(steps) for steps in self.steps)

    def action_table(self) -> np.ndarray:
        """``p(i | j, s)`` ``(J, L, K)``: one-hot on ``sequences[j][s]`` (the last step past a sequence's end)."""
        table = np.zeros((len(self.steps), self.num_steps, self.num_actions))
        for j, steps in enumerate(self.steps):
            for s in range(self.num_steps):
                table[j, s, steps[min(s, len(steps) - 1)]] = 1.0
        return table

    def can_advance(self) -> np.ndarray:
        """``(J, L)``: 1 where intention ``j`` has a step after ``s``."""
        return np.array([[float(s + 1 < len(steps)) for s in range(self.num_steps)] for steps in self.steps])

    def hazards(self) -> np.ndarray:
        """Advance probability after a segment has lasted ``n = 1 .. N`` slices, ``(N,)``; the last entry
        serves every longer segment."""
        frames = self.segment_duration / self.dt
        if self.progress == "hazard":
            return np.array([min(1.0, 1.0 / frames)])
        return duration_hazards(frames, self.duration_cv, self.hazard_floor)

    def declare(self, scope):
        num_intentions, num_steps = len(self.steps), self.num_steps
        prior, given = self.prior_given(scope)
        scope.node("j", Discrete(num_intentions), init=cpd.Table(prior, given=given))
        start = np.eye(num_steps)[0]
        if self.progress == "hazard":
            scope.node("s", Discrete(num_steps), init=cpd.Table(start),
                       cpd=cpd.Table(self._advance_table(self.hazards()[:1]), given=["s[t-1]", "j"]))
        elif self.progress == "duration":
            hazards = self.hazards()
            scope.node("s", Discrete(num_steps), init=cpd.Table(start),
                       cpd=cpd.Table(self._advance_table(hazards), given=["s[t-1]", "d[t-1]", "j"]))
            scope.node("d", Discrete(len(hazards)), init=cpd.Table(np.eye(len(hazards))[0]),
                       cpd=cpd.Table(counter_table(len(hazards), num_steps), given=["d[t-1]", "s", "s[t-1]"]))
        else:
            scope.node("s", Discrete(num_steps), init=cpd.Table(start),
                       cpd=cpd.Fn(self._reached_fn(), given=["s[t-1]", "j", f"{scope.qualify(self.hand)}[t-1]"]))
        actions = self.action_table()
        scope.node("i", Discrete(self.num_actions), init=cpd.Table(actions, given=["j", "s"]),
                   cpd=cpd.Table(actions, given=["j", "s"]))

    def prior_given(self, scope):
        """``(p(j) or p(j | context), given)``: the intention prior as a table and its parents."""
        num_intentions = len(self.steps)
        prior = np.full(num_intentions, 1.0 / num_intentions) if self.prior is None else \
            np.asarray(self.prior, dtype=np.float64)
        if scope.context is None:
            if prior.shape != (num_intentions,):
                raise ModelError(f"layer {self.name!r}: prior has shape {prior.shape}, expected ({num_intentions},) "
                                 f"(one entry per intention {self.names})")
            return prior, []
        card = getattr(scope.context_space, "card", None)
        if prior.ndim == 1 and self.prior is None and card is not None:
            prior = np.broadcast_to(prior, (card, num_intentions)).copy()
        if card is None or prior.shape != (card, num_intentions):
            raise ModelError(f"layer {self.name!r} sits below context {scope.context!r} ({scope.context_space}); "
                             f"give prior=p(j | context) of shape (num_contexts, {num_intentions})")
        return prior, ["context"]

    def _advance_table(self, hazards: np.ndarray) -> np.ndarray:
        """``p(s_t | s_{t-1}[, d_{t-1}], j)``: ``(L, J, L)`` (hazard) or ``(L, N, J, L)`` (duration)."""
        num_steps = self.num_steps
        stay, step = np.eye(num_steps), np.eye(num_steps)[np.minimum(np.arange(num_steps) + 1, num_steps - 1)]
        # Segment length so far is d_{t-1} + 1, so hazards[d] is the advance probability now.
        advance = hazards[None, :, None] * self.can_advance().T[:, None, :]           # (L, N, J)
        table = (1 - advance)[..., None] * stay[:, None, None, :] + advance[..., None] * step[:, None, None, :]
        return table[:, 0] if self.progress == "hazard" else table

    def _reached_fn(self):
        actions = torch.as_tensor(self.action_table().argmax(-1))         # (J, L) target of each step
        movable = torch.as_tensor(self.can_advance())                       # (J, L)
        targets, radius, num_steps = self.targets, self.radius, self.num_steps
        near, far = self.near_hazard, self.far_hazard

        def advance(step, intention, hand):
            step, intention = step.long(), intention.long()
            goal = targets.to(hand.dtype)[actions[intention, step]]
            reached = torch.linalg.vector_norm(hand - goal, dim=-1) < radius
            hazard = torch.where(reached, near, far).double() * movable[intention, step]
            stay = torch.nn.functional.one_hot(step, num_steps).double()
            ahead = torch.nn.functional.one_hot((step + 1).clamp(max=num_steps - 1), num_steps).double()
            return torch.distributions.Categorical(probs=(1 - hazard)[..., None] * stay + hazard[..., None] * ahead)

        return advance


def _check_sequences(sequences, num_actions: int):
    if not isinstance(sequences, dict) or not sequences:
        raise ModelError(f"sequences must be a non-empty mapping {{name: [target indices]}}, got {sequences!r}")
    names, steps = [], []
    for name, sequence in sequences.items():
        sequence = [int(k) for k in np.atleast_1d(np.asarray(sequence))]
        if not sequence:
            raise ModelError(f"sequence {name!r} is empty; give it at least one target index")
        bad = [k for k in sequence if not 0 <= k < num_actions]
        if bad:
            raise ModelError(f"sequence {name!r} names target(s) {bad}, but there are {num_actions} targets "
                             f"(indices 0..{num_actions - 1})")
        names.append(str(name))
        steps.append(sequence)
    return tuple(names), tuple(tuple(s) for s in steps)


def duration_hazards(mean_frames: float, cv: float, floor: float = 0.0) -> np.ndarray:
    """Discrete-time hazards ``h(n) = P(N = n | N >= n)`` of a gamma duration ``N`` (in slices).

    The gamma has mean ``mean_frames`` and coefficient of variation ``cv``; it is
    discretised on ``n = 1, 2, ...`` (density at ``n - 1/2``) and truncated where
    the hazard has settled, after ``mean (1 + 4 cv)`` slices: the last entry is
    the hazard of every longer segment. ``floor`` mixes in a constant hazard.
    """
    shape = 1.0 / cv**2
    scale = mean_frames / shape
    count = int(math.ceil(mean_frames * (1 + 4 * cv))) + 1
    n = np.arange(1, 8 * count + 1, dtype=np.float64)
    log_density = (shape - 1) * np.log(n - 0.5) - (n - 0.5) / scale
    pmf = np.exp(log_density - log_density.max())
    pmf /= pmf.sum()
    survival = np.cumsum(pmf[::-1])[::-1]
    hazards = np.clip(pmf[:count] / np.maximum(survival[:count], 1e-300), 0.0, 1.0)
    return floor + (1 - floor) * hazards


def counter_table(count: int, num_steps: int) -> np.ndarray:
    """``p(d_t | d_{t-1}, s_t, s_{t-1})`` ``(N, L, L, N)``: restart at 0 on a new step, else count up to ``N - 1``."""
    table = np.zeros((count, num_steps, num_steps, count))
    for d in range(count):
        for s in range(num_steps):
            for s_prev in range(num_steps):
                table[d, s, s_prev, 0 if s != s_prev else min(d + 1, count - 1)] = 1.0
    return table


def restart_clock_table(frames: int, num_actions: int) -> np.ndarray:
    """``p(k_t | k_{t-1}, i_t, i_{t-1})`` ``(N, K, K, N)``: 0 when the action changes, else count up to ``N - 1``."""
    table = np.zeros((frames, num_actions, num_actions, frames))
    changed = ~np.eye(num_actions, dtype=bool)
    table[:, changed, 0] = 1.0
    for k in range(frames):
        table[k, ~changed, min(k + 1, frames - 1)] = 1.0
    return table


def build(targets, sequences: dict, *, prior=None, progress: str = "duration", segment_duration: float = 1.3,
          duration_cv: float = 0.3, hazard_floor: float = 0.01, namespaced: bool = False, name: str = "intentions",
          inverse="potential", **reaching_params) -> Hierarchy:
    """The intention hierarchy over the reaching task: nodes ``j, s, i`` (and ``d``) above ``u, x, z``.

    Parameters
    ----------
    targets : ``(K, D)`` goal positions of the reaching layer.
    sequences : ``{name: [target indices]}``; ``marginal("j")`` follows this order.
    prior : ``p(j)`` ``(J,)``, default uniform.
    progress, segment_duration, duration_cv, hazard_floor : see ``IntentionLayer``.
    namespaced : ``True`` names the nodes ``intent.j, intent.s, intent.i, reach.u, ...``.
    inverse : the reaching layer's inverse model, as in ``reaching.build`` (``"potential"``,
        ``"second_order"``, ``"minimum_jerk"`` or an instance); with ``"minimum_jerk"`` the
        movement clock restarts whenever the action changes.
    reaching_params : ``gain, sigma_i, sigma_f, sigma_o, x0, sigma_0, dt`` as in ``reaching.build``.
    """
    unknown = sorted(set(reaching_params) - set(DEFAULTS))
    if unknown:
        raise ModelError(f"intentions.build: unknown parameter(s) {unknown}; reaching parameters are "
                         f"{sorted(DEFAULTS)}")
    targets = np.asarray(targets, dtype=np.float64)
    # The start defaults to the origin in the targets' dimension (reaching.build's (0, 0) is 2-D).
    params = {**DEFAULTS, "x0": np.zeros(targets.shape[-1]), **reaching_params}
    lower = ReachingLayer(targets, inverse=inverse, **params)
    hand = "reach.x" if namespaced else "x"
    upper = IntentionLayer(sequences, lower.targets.shape[0], prior=prior, progress=progress,
                           segment_duration=segment_duration, duration_cv=duration_cv, hazard_floor=hazard_floor,
                           dt=params["dt"], hand=hand, targets=lower.targets)
    return stack(upper, lower, name=name, namespaces=None if namespaced else ["", ""])


class SwitchTimeLayer(Layer):
    """The two-step ``IntentionLayer`` rewritten with a static switch time (for ``SwitchTimeBank``).

    With at most two steps per sequence the whole progress path is one number,
    the slice ``tau`` at which ``s`` advances (``tau = T``: not within the clip),
    whose prior the hazards give: ``p(tau = n) = h(n) prod_{m<n} (1 - h(m))``. A
    clock counts the slices, so ``s_t = [clock_t >= tau]`` and ``i_t`` are
    deterministic and ``j, tau`` are the only static unknowns.
    """

    interface = "i"

    def __init__(self, intentions: IntentionLayer, frames: int, name: str = "intent"):
        super().__init__(name)
        if intentions.progress == "reached":
            raise ModelError("no switch-time bank for progress='reached': the switch depends on the hand state x, "
                             "not on time alone; use SMC")
        if intentions.num_steps > 2:
            raise ModelError(f"the switch-time bank handles sequences of at most two steps (one switch); the "
                             f"longest here has {intentions.num_steps}; use SMC")
        self.intentions, self.frames = intentions, int(frames)

    def switch_prior(self) -> np.ndarray:
        """``p(tau | j)`` ``(J, T + 1)``; ``tau = T`` means no switch within the ``T`` frames."""
        frames, hazards = self.frames, self.intentions.hazards()
        per_slice = hazards[np.minimum(np.arange(1, frames), len(hazards)) - 1]           # n = 1 .. T-1
        survival = np.concatenate([[1.0], np.cumprod(1 - per_slice)])
        switch = np.concatenate([[0.0], per_slice * survival[:-1], [survival[-1]]])
        never = np.eye(frames + 1)[frames]
        return np.stack([switch if movable[0] else never for movable in self.intentions.can_advance()])

    def declare(self, scope):
        layer, frames = self.intentions, self.frames
        num_steps = layer.num_steps
        prior, given = layer.prior_given(scope)
        scope.node("j", Discrete(len(layer.steps)), init=cpd.Table(prior, given=given))
        scope.node("tau", Discrete(frames + 1), init=cpd.Table(self.switch_prior(), given=["j"]))
        tick = np.eye(frames)[np.minimum(np.arange(frames) + 1, frames - 1)]
        scope.node("clock", Discrete(frames), init=cpd.Table(np.eye(frames)[0]),
                   cpd=cpd.Table(tick, given=["clock[t-1]"]))
        switched = (np.arange(frames)[None, :] >= np.arange(frames + 1)[:, None]).astype(int)   # (tau, clock)
        progress = np.eye(num_steps)[np.minimum(switched, num_steps - 1)]
        scope.node("s", Discrete(num_steps), init=cpd.Table(progress, given=["tau", "clock"]),
                   cpd=cpd.Table(progress, given=["tau", "clock"]))
        actions = layer.action_table()
        scope.node("i", Discrete(layer.num_actions), init=cpd.Table(actions, given=["j", "s"]),
                   cpd=cpd.Table(actions, given=["j", "s"]))


class SwitchTimeBank(ExactEngine):
    """Exact filtering of a two-step intention hierarchy: a Kalman filter per ``(j, tau)``.

    The ``"duration"`` and ``"hazard"`` progress models change ``s`` over time, so
    ``msp.exact`` refuses them (its Kalman bank needs static discrete nodes). With
    one switch per sequence the model is the same as one over the static pair
    ``(j, tau)`` (``SwitchTimeLayer``): ``J (T + 1)`` Kalman filters, weighted by
    their prior and never resampled, give the exact marginals of ``j``, ``s`` and
    ``i`` for clips of at most ``frames`` frames. Static unknowns of the reaching
    layer (a minimum-jerk duration and onset) multiply the configurations.

    The filters run as one batched Kalman bank (``compiler.exact_bank.KalmanBank``: the
    covariance half is shared by every configuration with the same
    ``(tau, duration, onset)`` maps and every stream, only the means are per
    configuration and clip) where the bank can plan the model;
    ``kalman_bank=False`` (or a model it refuses) runs each configuration as a
    never-resampled Rao-Blackwellised particle instead (``compiler.program_bank.ProgramBank``):
    the same numbers, an independent implementation (the tests hold the two to 1e-10), and for the
    minimum-jerk hierarchy (17,680 filters a 55-frame clip) about 35 times slower.

    Shapes: observations ``z`` ``(T, D)`` or ``(B, T, D)`` with ``T <= frames``.
    """

    method = "switch_time_bank"

    def __init__(self, net: Hierarchy, frames: int, dtype=torch.float64, kalman_bank: bool = True):
        upper = next((i for i in net.layers if isinstance(i.layer, IntentionLayer)), None)
        if upper is None or len(net.layers) != 2:
            raise ModelError(f"SwitchTimeBank needs a two-layer hierarchy from intentions.build, got {net!r}")
        lower = net.layers[1]
        self.net = stack(SwitchTimeLayer(upper.layer, frames, name=upper.name), lower.layer,
                         name=f"{net.name}-switch-time", namespaces=[upper.namespace, lower.namespace])
        self.frames = int(frames)
        self.bank = self._kalman_bank(dtype) if kalman_bank else None
        if self.bank is None:
            self.bank = ProgramBank(self.net, dtype=dtype)
        self.num_configs = self.bank.num_configs

    def _kalman_bank(self, dtype):
        """The batched bank over the positive-prior ``(j, tau, ...)`` configurations, or ``None`` if it refuses."""
        try:
            return KalmanBank(self.net, dtype=dtype)
        except ModelError:
            return None

    def run(self, observations: dict, progress: bool = False):
        frames = next(iter(observations.values())).shape[-2]
        if frames > self.frames:
            raise ModelError(f"SwitchTimeBank was built for clips of at most {self.frames} frames, got {frames}; "
                             f"build it with frames >= {frames}")
        result = self.bank.run(observations, progress=progress)
        result.method = self.method
        return result


def static_latents(net, exclude=()) -> list:
    """Static discrete latents with a parentless prior (``Persist`` after slice 0), in declaration order."""
    structure = net.validate()
    names = []
    for name in structure.slice0:
        node = net.nodes[name]
        if (name not in exclude and isinstance(node.space, Discrete) and not node.observed and node.static
                and not node.slice0_cpd().parents):
            names.append(name)
    return names


def intention_names(net: Hierarchy) -> tuple[str, ...]:
    """The intention names of a hierarchy built here, in the order of ``marginal("j")``."""
    for info in net.layers:
        if isinstance(info.layer, IntentionLayer):
            return info.layer.names
    raise ModelError(f"network {net.name!r} has no IntentionLayer")


__all__ = ["IntentionLayer", "PROGRESS", "ReachingLayer", "SwitchTimeBank", "SwitchTimeLayer", "build",
           "counter_table", "duration_hazards", "intention_names", "restart_clock_table"]
