"""Novelty detection and particle rejuvenation (Dindo, Zambuto & Pezzulo 2011, §2.3).

Once resampling has put every particle on one internal model, a demonstrator
who changes goal mid-reach leaves no particle able to follow. A *detector*
scores each frame from the reweighted particles and the observation; when the
score crosses its threshold, *rejuvenation* injects a preset fraction of
particles whose action is redrawn from ``p(i | c_t)`` and whose state is drawn
from the belief ``N_x`` (the paper's remedy, cheaper than a switching
transition at every step).

Detectors share one interface (``score`` is a pure function of the frame's
``Belief`` and a small carried ``memory``; ``apply`` is the engine hook), all in
the observation's space through the observation model ``z = H x + b + N(0, R)``:
``KLNovelty`` (eqs. 4-6), ``ParticleKLNovelty`` (footnote 1: the belief as a
particle mixture, no Gaussian fit), ``SurpriseNovelty`` (a CUSUM of the
standardised drop of the log-evidence increment) and ``ESSNovelty`` (weight
degeneracy). ``docs/novelty.md`` compares them and says how the defaults were
calibrated. The belief they score (``Belief``, ``bind`` and the Gaussians of
eqs. 4-6) lives in ``inference/belief.py``; this module re-exports it.

Rejuvenation, and why log-evidence stays meaningful
----------------------------------------------------
With ``M`` injected particles and mass ``a``, the new weighted system targets
the defensive mixture ``pi'_t = (1 - a) pi_t + a p(i | c_t) N_x(x)``: ``P - M``
survivors are thinned from ``pi_t`` by systematic resampling and weigh
``(1 - a) / (P - M)`` each; the ``M`` injected particles are exact draws from
the second component and weigh ``a / M``. It is a proper importance-sampling
estimate of ``pi'_t``, a data-adapted switching kernel applied at the frames
the detector picks, so the engine's log-evidence is the evidence of that
model; no increment is added at an injection (both components are normalised).
Only the named discrete nodes and state nodes are redrawn, in topological
order, each discrete node from its slice-0 CPD given the host particle's
values; everything else comes from the host. Rao-Blackwellised particles get
``N_x`` itself as their carried Gaussian over the state nodes.

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl.models import reaching
>>> net = reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3]]))
>>> smc = msp.compile(net, particles=200, novelty=msp.inference.KLNovelty())
>>> result = smc.run({"z": torch.zeros(10, 2)})
>>> isinstance(result.injections, list)
True

Shapes: ``B`` streams, ``P`` particles, ``D`` state dims, ``O`` observation dims;
log-weights ``(B, P)``, scores and decisions ``(B,)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
import torch

from ..errors import ModelError
from .belief import (
    Belief,
    Binding,
    bind,
    gaussian_kl,
    layout_index,
    mixture_log_density,
    observation_gaussian,
    predicted_observations,
    sigma_points,
    state_moments,
    weighted_gaussian,
)
from .gaussian import sample_gaussian
from .resampling import effective_sample_size, inverse_cdf


# -- rejuvenation --------------------------------------------------------------------------
def thin(log_weights: torch.Tensor, num: int, generator: torch.Generator) -> torch.Tensor:
    """``num`` ancestors ``(B, num)`` by systematic resampling: particle ``p`` gets ``num w_p`` offspring on average."""
    offset = torch.rand(log_weights.shape[0], 1, dtype=torch.float64, generator=generator)
    return inverse_cdf(log_weights, (torch.arange(num, dtype=torch.float64) + offset) / num)


def rejuvenate(binding: Binding, particles, log_weights, fire, count: int, mass: float, state_mean, state_cov,
               generator: torch.Generator):
    """Replace ``count`` particles of the streams in ``fire`` by draws from ``p(i | c_t) N_x``.

    Returns particles and log-weights targeting ``(1 - mass) pi_t + mass p(i | c_t) N_x``
    (see the module docstring); streams not in ``fire`` are returned unchanged.

    Shapes: ``log_weights`` ``(B, P)``, ``fire`` ``(B,)``, ``state_mean`` ``(B, D)``, ``state_cov`` ``(B, D, D)``.
    """
    particles, log_weights, _ = rejuvenate_with_ancestors(binding, particles, log_weights, fire, count, mass,
                                                          state_mean, state_cov, generator)
    return particles, log_weights


def rejuvenate_with_ancestors(binding: Binding, particles, log_weights, fire, count: int, mass: float, state_mean,
                              state_cov, generator: torch.Generator):
    """``rejuvenate`` plus the host index of every returned particle ``(B, P)`` (identity where not fired).

    The genealogy smoother (``inference/smoothing.py``) follows a particle's line through its host.
    """
    batch, num = log_weights.shape
    kept = num - count
    ancestors = torch.cat([thin(log_weights, kept, generator), thin(log_weights, count, generator)], 1)
    new = particles.gather(ancestors)
    values = _redraw_actions(binding, dict(new.values), kept, generator)
    values, gaussian = _place_states(binding, values, new, kept, state_mean, state_cov, generator)
    injected = replace(new, values=values, gaussian=gaussian)
    log_new = torch.cat([torch.full((batch, kept), math.log((1 - mass) / kept), dtype=torch.float64),
                         torch.full((batch, count), math.log(mass / count), dtype=torch.float64)], 1)
    identity = torch.arange(num).expand(batch, num)
    return (particles.where(fire, injected), torch.where(fire.unsqueeze(-1), log_new, log_weights),
            torch.where(fire.unsqueeze(-1), ancestors, identity))


def _redraw_actions(binding, values, kept, generator):
    """Particles ``kept:`` take each action from its slice-0 CPD given their (host's) parents, in order."""
    for name in binding.actions:
        old = values[name]
        shape = (old.shape[0], old.shape[1] - kept)
        cpd = binding.action_cpds[name]
        if cpd is None:
            draw = torch.randint(binding.cards[name], shape, generator=generator)
        else:
            draw = cpd.sample([values[ref.name][:, kept:] for ref in cpd.parents], generator, shape)
        values[name] = torch.cat([old[:, :kept], draw.to(old.dtype)], 1)
    return values


def _place_states(binding, values, new, kept, state_mean, state_cov, generator):
    """Sampled states of particles ``kept:`` are drawn from ``N_x``; carried Gaussians become ``N_x``."""
    if all(name in values for name in binding.states):
        batch, count, dim = state_mean.shape[0], next(iter(values.values())).shape[1] - kept, state_mean.shape[-1]
        draw = sample_gaussian(state_mean.unsqueeze(1).expand(batch, count, dim),
                               state_cov.unsqueeze(1).expand(batch, count, dim, dim), generator)
        start = 0
        for name in binding.states:
            stop = start + values[name].shape[-1]
            values[name] = torch.cat([values[name][:, :kept], draw[..., start:stop].to(values[name].dtype)], 1)
            start = stop
        return values, new.gaussian
    mean, cov = (g.clone() for g in new.gaussian)
    index = torch.tensor(layout_index(new.layout, binding.states))
    # Uncorrelated with the rest of the carried vector (e.g. the control u), which the host keeps.
    mean[:, kept:, index] = state_mean.unsqueeze(1).to(mean.dtype)
    cov[:, kept:, index, :] = 0.0
    cov[:, kept:, :, index] = 0.0
    cov[:, kept:, index.unsqueeze(-1), index] = state_cov.unsqueeze(1).to(cov.dtype)
    return values, (mean, cov)


# -- detectors -------------------------------------------------------------------------------
@dataclass
class NoveltyDetector:
    """Base class: a detector scores each frame; ``apply`` (the engine hook) rejuvenates when it fires.

    Parameters
    ----------
    threshold : the score above which the detector fires.
    fraction : share of the ``P`` particles injected when it fires.
    mass : posterior mass given to the injected component (default: ``fraction``, so
        every particle weighs ``1 / P`` after an injection).
    actions : discrete node(s) to re-diversify, redrawn from their slice-0 CPD ``p(i | c_t)``.
    states : real node(s) whose belief ``N_x`` the injected particles are drawn from.
    refractory : frames after an injection during which the detector stays silent (the
        injected hypotheses need a few frames of evidence before a new verdict).
    """

    threshold: float | None = None
    fraction: float = 0.2
    mass: float | None = None
    actions: tuple = ("i",)
    states: tuple = ("x",)
    refractory: int = 0
    name = "novelty"
    calibrated: ClassVar[dict] = {"bootstrap": 1.0}   # compile method -> default threshold (docs/novelty.md)

    def __post_init__(self):
        if not (0.0 < float(self.fraction) < 1.0):
            raise ModelError(f"{type(self).__name__}: fraction must lie in (0, 1), got {self.fraction!r}")
        if self.mass is not None and not (0.0 < float(self.mass) < 1.0):
            raise ModelError(f"{type(self).__name__}: mass must lie in (0, 1), got {self.mass!r}")
        if self.threshold is not None and math.isnan(float(self.threshold)):
            raise ModelError(f"{type(self).__name__}: threshold must be a number (inf: score only, never fire) or "
                             f"None (the calibrated default), got {self.threshold!r}")
        if isinstance(self.actions, str):
            self.actions = (self.actions,)
        if isinstance(self.states, str):
            self.states = (self.states,)
        self._bound = None

    # -- the pure part ----------------------------------------------------------------------
    def score(self, belief: Belief, memory: dict | None) -> tuple[torch.Tensor, dict]:
        """``(score (B,), memory)``: the frame's novelty and what to carry to the next frame."""
        raise NotImplementedError

    def reset(self, memory: dict, fired: torch.Tensor) -> dict:
        """The memory after an injection in the streams ``fired`` (default: unchanged)."""
        return memory

    # -- the engine hook -------------------------------------------------------------------------
    def threshold_for(self, program) -> float:
        """The threshold in force: the given one, else the default calibrated for the program's method.

        A subclass without its own ``calibrated`` table must be given ``threshold=``: the base
        class's placeholder is no calibration of a new score, so it is never used silently.
        """
        if self.threshold is not None:
            return float(self.threshold)
        name = type(self).__name__
        calibrated = getattr(type(self), "calibrated", None)
        if calibrated is None or calibrated is NoveltyDetector.calibrated or not isinstance(calibrated, dict):
            raise ModelError(f"{name}: no threshold given and no calibrated defaults; pass {name}(threshold=...) or "
                             f"declare a class attribute calibrated = {{'bootstrap': ..., 'optimal': ..., "
                             f"'rao_blackwell': ...}} (docs/guides/novelty.md shows how to calibrate one)")
        method = program.method   # part of the Program protocol: a missing one fails loudly, not as "bootstrap"
        if method not in calibrated and "bootstrap" not in calibrated:
            raise ModelError(f"{name}: calibrated has no threshold for method {method!r} (keys {sorted(calibrated)}); "
                             f"pass threshold= or add {method!r} to calibrated")
        return float(calibrated.get(method, calibrated.get("bootstrap")))

    def binding(self, program) -> Binding:
        if self._bound is None or self._bound[0] is not program:
            self._bound = (program, bind(program, self.actions, self.states))
        return self._bound[1]

    def apply(self, program, particles, log_weights, frame, generator, state, log_increment=None):
        """Score the frame, inject where the detector fires; ``(particles, log_weights, info)``.

        ``info`` holds ``novelty_score`` and ``novelty_fired`` ``(B,)``, the carried
        ``novelty_memory`` and ``injections``: one record per stream and injection. The planned-kernel
        engine (``inference/fused_novelty.py``) runs the same ``verdict`` and ``conclude`` on its buffers.
        """
        binding = self.binding(program)
        belief, state_mean, state_cov = self.belief(program, binding, particles, log_weights, frame, state,
                                                    log_increment)
        memory = state.info.get("novelty_memory")
        score, memory = self.checked_score(self.score(belief, memory), log_weights.shape[0])
        score, fire, since = self.verdict(score, belief.present, memory, state.t, self.threshold_for(program))
        count = self.injected_count(log_weights.shape[1])
        hosts = torch.arange(log_weights.shape[1]).expand(log_weights.shape[0], -1)
        fired = bool(fire.any())
        if fired:
            mass = self.injected_mass()
            particles, log_weights, hosts = rejuvenate_with_ancestors(binding, particles, log_weights, fire, count,
                                                                      mass, state_mean, state_cov, generator)
        memory, records = self.conclude(memory, score, fire, since, state.t, count, fired)
        info = {"novelty_score": score, "novelty_fired": fire, "novelty_memory": memory, "injections": records,
                "novelty_ancestors": hosts}
        return particles, log_weights, info

    # -- the firing rule, shared by both engines ------------------------------------------------
    # Written once for torch tensors (the per-node engine), NumPy arrays and, for one stream, Python floats
    # (the planned engine, whose one-stream frames are too small for an array library's per-call cost):
    # ``np.where`` / ``torch.where`` and ``full_like`` spell the same, and ``&`` / ``>`` work on all three.
    def verdict(self, score, present, memory: dict, t: int, threshold: float):
        """``(score, fire, since)`` ``(B,)`` (or floats): the score (NaN where the frame carried no evidence: no
        verdict), whether the detector fires (above ``threshold``, evidence present, refractory period over,
        not frame 0) and the frames since the last injection (``inf`` before the first)."""
        since = memory.get("since")
        if isinstance(score, float):
            score = score if present else math.nan
            since = math.inf if since is None else float(since)
        else:
            array = np if isinstance(score, np.ndarray) else torch
            score = array.where(present, score, math.nan)
            since = array.full_like(score, math.inf) if since is None else (
                np.asarray(since) if array is np else since)
        fire = (score > threshold) & present & (since >= self.refractory) & (t > 0)
        return score, fire, since

    def injected_count(self, num_particles: int) -> int:
        """``M``: how many of the ``P`` particles an injection replaces (at least 1, at most ``P - 1``)."""
        return min(max(1, round(self.fraction * num_particles)), num_particles - 1)

    def injected_mass(self) -> float:
        """``a``: the posterior mass of the injected component."""
        return float(self.fraction if self.mass is None else self.mass)

    def conclude(self, memory: dict, score, fire, since, t: int, count: int, fired: bool):
        """``(memory, records)`` after the frame: ``reset`` where it fired, the refractory counter updated
        (a torch tensor, or a float for one stream in floats), one record per stream and injection."""
        records = []
        scalar, numpy = isinstance(score, float), isinstance(score, np.ndarray)
        if fired:
            flags = torch.tensor([bool(fire)]) if scalar else (torch.from_numpy(fire) if numpy else fire)
            memory = self.reset(memory, flags)
            scores = [score] if scalar else (score.detach() if isinstance(score, torch.Tensor) else score)
            records = [{"frame": int(t), "stream": int(b), "score": float(scores[b]), "particles": count,
                        "detector": self.name} for b in flags.nonzero().flatten().tolist()]
        if scalar:
            memory["since"] = 0.0 if fire else since + 1
        else:
            since = (np if numpy else torch).where(fire, 0.0, since + 1)
            memory["since"] = torch.from_numpy(since) if numpy else since
        return memory, records

    def checked_score(self, returned, streams: int):
        """``score()``'s ``(score (B,), memory dict)``, or ``ModelError`` saying which part is wrong."""
        name = type(self).__name__
        if not (isinstance(returned, tuple) and len(returned) == 2):
            raise ModelError(f"{name}.score must return a pair (score (B,) tensor, memory dict), got "
                             f"{type(returned).__name__}")
        score, memory = returned
        if not isinstance(memory, dict):
            raise ModelError(f"{name}.score returned memory={memory!r}; return a dict (e.g. dict(memory or {{}})): the "
                             f"engine keeps it between frames and stores the refractory counter in it")
        if not isinstance(score, torch.Tensor) or tuple(score.shape) != (streams,):
            shape = tuple(score.shape) if isinstance(score, torch.Tensor) else type(score).__name__
            raise ModelError(f"{name}.score returned a score of shape {shape}; expected a tensor of shape "
                             f"({streams},): one score per stream")
        return score.double(), memory

    _checked_score = checked_score   # the former spelling

    def belief(self, program, binding, particles, log_weights, frame, state, log_increment):
        """The frame's ``Belief`` plus ``N_x`` in state space ``(B, D)``, ``(B, D, D)`` for injection."""
        frame = program.checked_frame(frame, log_weights.shape[0])
        mean, cov = state_moments(particles, binding.states)
        predicted_mean, predicted_cov = predicted_observations(binding, particles, mean, cov)
        observation = torch.cat([frame[n][0].double() for n, _ in binding.observations], -1)
        # Detection compares whole observations: a frame with any coordinate missing gives no verdict.
        present = torch.cat([frame[n][1].reshape(log_weights.shape[0], -1) for n, _ in binding.observations],
                            -1).all(-1)
        observation = torch.where(present.unsqueeze(-1), observation, predicted_mean[:, 0])
        increment = log_increment if log_increment is not None else torch.full(present.shape, math.nan)
        previous = state.log_weights if state.log_weights is not None else log_weights
        belief = Belief(log_weights.double(), previous.double(), predicted_mean, predicted_cov, observation,
                        present, increment.double())
        state_mean, state_cov = weighted_gaussian(log_weights, mean, cov)
        return belief, state_mean, state_cov


@dataclass
class KLNovelty(NoveltyDetector):
    """The paper's detector (§2.3, eqs. 4-6): fires when ``KL(N_x || N_z) > threshold``.

    ``N_x`` is the weighted particle Gaussian in observation space, ``N_z`` the
    Gaussian centred on the observation (see the module docstring). The defaults
    are calibrated on human-like reaches (``docs/novelty.md``).

    Shapes: score ``(B,)`` in nats.
    """

    name = "kl"
    calibrated = {"rao_blackwell": 0.43, "optimal": 0.44, "bootstrap": 1.14}

    def score(self, belief, memory):
        mean_x, cov_x = weighted_gaussian(belief.log_weights, belief.predicted_mean, belief.predicted_cov)
        mean_z, cov_z = observation_gaussian(belief)
        return gaussian_kl(mean_x, cov_x, mean_z, cov_z), dict(memory or {})


@dataclass
class ParticleKLNovelty(NoveltyDetector):
    """Footnote 1: ``KL(N_z || p_x)`` with ``p_x`` the particle mixture in observation space.

    No Gaussian is fitted to the belief, so a multimodal belief keeps its gap:
    an observation between two clusters of hypotheses scores high. The
    expectation under ``N_z`` uses its ``2 O + 1`` unscented sigma points.

    Shapes: score ``(B,)`` in nats.
    """

    name = "particle_kl"
    calibrated = {"rao_blackwell": 0.99, "optimal": 1.13, "bootstrap": 10.2}

    def score(self, belief, memory):
        mean_z, cov_z = observation_gaussian(belief)
        points, weights = sigma_points(mean_z, cov_z)
        log_density = mixture_log_density(points, belief.log_weights, belief.predicted_mean, belief.predicted_cov)
        dim = mean_z.shape[-1]
        entropy = 0.5 * (torch.logdet(cov_z) + dim * math.log(2 * math.pi * math.e))
        return -entropy - (log_density * weights).sum(-1), dict(memory or {})


@dataclass
class SurpriseNovelty(NoveltyDetector):
    """Predictive surprise: a CUSUM of the standardised drop of ``log p(z_t | z_0:t-1)``.

    ``s_t = (m_{t-1} - l_t) / sd_{t-1}`` with ``m, sd`` exponentially weighted
    (factor ``forget``) running moments of the increment ``l_t``; the score is
    ``C_t = max(0, C_{t-1} + s_t - drift)``, reset after an injection. It needs
    the engine to pass ``log_increment``.

    Shapes: score ``(B,)`` in standard deviations.
    """

    calibrated = {"rao_blackwell": 6.6, "optimal": 6.7, "bootstrap": 7.2}
    drift: float = 0.5
    forget: float = 0.1
    warmup: int = 3
    name = "surprise"

    def score(self, belief, memory):
        increment = belief.log_increment
        if bool(torch.isnan(increment[belief.present]).any()):
            raise ModelError("SurpriseNovelty needs the frame's log-evidence increment; use it with the SMC engine, "
                             "which passes log_increment to apply()")
        memory = dict(memory or {})
        mean = memory.get("mean", increment.clone())
        var = memory.get("var", torch.ones_like(increment))
        cusum = memory.get("cusum", torch.zeros_like(increment))
        seen = memory.get("seen", torch.zeros_like(increment))
        sd = var.clamp_min(1e-2).sqrt()
        standard = torch.where(seen >= self.warmup, (mean - increment) / sd, torch.zeros_like(increment))
        new_cusum = (cusum + standard - self.drift).clamp_min(0.0)
        # Winsorise the update so one outlier does not inflate the spread that judges the next frames.
        clipped = torch.minimum(torch.maximum(increment, mean - 3 * sd), mean + 3 * sd)
        new_mean = mean + self.forget * (clipped - mean)
        new_var = (1 - self.forget) * (var + self.forget * (clipped - mean) ** 2)
        keep = belief.present
        memory.update(mean=torch.where(keep, new_mean, mean), var=torch.where(keep, new_var, var),
                      cusum=torch.where(keep, new_cusum, cusum), seen=seen + keep.double())
        return torch.where(keep, new_cusum, torch.full_like(cusum, math.nan)), memory

    def reset(self, memory, fired):
        memory["cusum"] = torch.where(fired, torch.zeros_like(memory["cusum"]), memory["cusum"])
        return memory


@dataclass
class ESSNovelty(NoveltyDetector):
    """Weight degeneracy: the share of the effective sample size this frame's evidence destroyed.

    ``score = 1 - ESS_t / ESS_{t-1}`` (reweighted against the weights it started from).

    Shapes: score ``(B,)`` in ``[0, 1)``.
    """

    name = "ess"
    calibrated = {"rao_blackwell": 0.36, "optimal": 0.76, "bootstrap": 0.976}

    def score(self, belief, memory):
        before = effective_sample_size(belief.previous_log_weights)
        after = effective_sample_size(belief.log_weights)
        return 1.0 - after / before, dict(memory or {})


DETECTORS = {"kl": KLNovelty, "particle_kl": ParticleKLNovelty, "surprise": SurpriseNovelty, "ess": ESSNovelty}

__all__ = ["Belief", "Binding", "DETECTORS", "ESSNovelty", "KLNovelty", "NoveltyDetector", "ParticleKLNovelty",
           "SurpriseNovelty", "bind", "gaussian_kl", "observation_gaussian", "predicted_observations", "rejuvenate",
           "state_moments", "thin", "weighted_gaussian"]
