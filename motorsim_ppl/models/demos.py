"""Internal models learned from labelled demonstrations (the paper's footnote 2).

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl.models import demos
>>> rng = np.random.default_rng(0)
>>> recordings = [np.cumsum(rng.normal(0, 0.01, (20 + k, 1)), 0) for k in range(6)]
>>> net = demos.build(recordings, ["a", "b"] * 3, dt=1 / 30)
>>> sorted(net.nodes)
['e', 'i', 'j', 'k', 'n', 'r', 'u', 'w', 'z']

One internal model per action ``i``: a *template* ``g_i(s)`` of the movement
over its phase ``s`` in [0, 1] (learned by warped averaging of the action's
recordings), followed by an inverse model that corrects the hand's deviation
``e`` from the template, coupled with a forward model::

    w | j        ~ p(w | j)                                   time warp (rate, onset shift), static
    k_t          = min(k_{t-1} + 1, L - 1),  k_0 = 0            the clock (deterministic)
    s            = clip((k - shift_w) / (rate_w (L_i - 1)), 0, 1)
    u_t | e, i   ~ N(-gain_i e_{t-1}, sigma_u,i^2)             inverse model (Attractor to zero error)
    e_t | e, u   ~ N(e_{t-1} + dt u_t, sigma_f^2)              forward model (Kinematic)
    r            ~ p(r)                                       noise level of the recording, static
    o_t          ~ p(o)                                       outlier frame or not, afresh every frame (optional)
    n_t | r, o   ~ N(0, sigma_o,r^2 lambda_o^2)                 sensor noise (lambda_0 = 1, lambda_1 = outlier_scale)
    z_t          ~ N(g_j(s_w(k_t)) + e_t + n_t, floor^2 + c v_j(s_w(k_t)))   observation

so the hand ``x_t = g_j(s) + e_t`` tracks the template with a first-order
feedback gain, and ``z`` is its measurement. The warp lets a faster, slower,
earlier or later demonstration be explained by the same template; with
``warp_prior_count`` its prior is learned (how often the template's recordings
chose each warp). ``v_j(s)`` is the across-demonstration variance of the aligned
recordings at each phase (``phase_variance``), weighted by ``c = variance``: the
frames where demonstrations disagree (a movement's onset, its return) count
less. The static noise level ``r`` (scales 1, 3, 9 times the base, prior 0.8,
0.15, 0.05, all learnable) makes the observation noise a scale mixture across
recordings, so a noisy recording does not sink its action's evidence; the
per-frame outlier indicator ``o`` (``outliers=p``) makes it a two-component
mixture per frame, so one wild frame does not either. The residual variance
``sigma^2`` (leave-one-out, times ``noise_scale^2``: the temperature of the
posterior over templates as a kernel classifier) is split between the tracking
error ``e`` (``tracking_share``) and the sensor ``n`` (the rest).

Without ``o``, every discrete latent is static or deterministic, so the number of
configurations stays ``J W R`` at every frame (exact: the Kalman bank). With
``o`` the configurations branch every frame: Rao-Blackwellised SMC
(``msp.compile``) or the IMM (``msp.exact(net, approximate=True)``). The gains,
noise scales and the warp, noise-level and outlier priors are ``msp.Param``:
``msp.fit`` refines them. ``cross_validate`` chooses the settings on the
training recordings (``demo_selection.py``).

Shapes: recordings ``(T_k, D)``; templates and their variance ``(J, M, D)``; the observation bias ``(J, W, L, D)``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import cpd
from ..errors import ModelError
from ..graph import DBN, Discrete, Param, Real
from .demo_selection import SHARES, CrossValidation, select

NOISE_LEVELS = (1.0, 3.0, 9.0)
NOISE_PRIOR = (0.8, 0.15, 0.05)


def check_recordings(trajectories, labels) -> tuple[list, np.ndarray, list]:
    """Recordings as float64 ``(T_k, D)`` arrays (trailing NaN frames dropped), label indices, sorted classes."""
    if isinstance(trajectories, np.ndarray) and trajectories.ndim >= 2:
        trajectories = list(trajectories)
    if not isinstance(trajectories, (list, tuple)) or not trajectories:
        raise ModelError("demos.build: trajectories must be a non-empty list of (T_k, D) arrays")
    recordings, dim = [], None
    for index, value in enumerate(trajectories):
        array = np.asarray(value, dtype=np.float64)
        array = array[:, None] if array.ndim == 1 else array
        if array.ndim != 2:
            raise ModelError(f"demos.build: recording {index} has shape {np.shape(value)}; give (T_k, D) arrays")
        dim = array.shape[1] if dim is None else dim
        if array.shape[1] != dim:
            raise ModelError(f"demos.build: recording {index} has dimension {array.shape[1]}, recording 0 has {dim}; "
                             f"give every recording the same coordinates (T_k, {dim})")
        present = ~np.isnan(array).any(-1)
        if present.sum() < 2:
            raise ModelError(f"demos.build: recording {index} has {int(present.sum())} observed frames (all NaN?); "
                             f"drop it")
        last = int(np.nonzero(present)[0][-1]) + 1
        recordings.append(array[:last])
    labels = list(labels)
    if len(labels) != len(recordings):
        raise ModelError(f"demos.build: {len(labels)} labels for {len(recordings)} recordings; give one label each")
    classes = sorted(set(labels), key=lambda v: (str(type(v)), v))
    index = np.array([classes.index(v) for v in labels])
    if len(classes) < 2:
        raise ModelError(f"demos.build: every recording has label {classes[0]!r}; recognition needs two actions")
    return recordings, index, classes


def _fill(array: np.ndarray) -> np.ndarray:
    """Linearly interpolate NaN frames (so a template can be averaged); edges take the nearest value."""
    out = array.copy()
    frames = np.arange(len(array))
    for d in range(array.shape[1]):
        good = ~np.isnan(array[:, d])
        out[:, d] = np.interp(frames, frames[good], array[good, d])
    return out


def warp_grid(speeds: int, onsets: int, spread: float, shift: float) -> np.ndarray:
    """``(W, 2)`` rows ``(rate, shift)``: rates geometric in ``[1/spread, spread]``, shifts a fraction of the length."""
    rates = np.geomspace(1 / spread, spread, speeds) if speeds > 1 else np.ones(1)
    shifts = np.linspace(-shift, shift, onsets) if onsets > 1 else np.zeros(1)
    return np.array([(r, s) for r in rates for s in shifts])


def phases(frames: int, length: float, warps: np.ndarray) -> np.ndarray:
    """Template phase ``s`` ``(W, frames)`` of each frame under each warp, for an action of typical ``length``."""
    k = np.arange(frames)[None, :]
    rate, shift = warps[:, :1], warps[:, 1:] * length
    return np.clip((k - shift) / (rate * max(length - 1, 1.0)), 0.0, 1.0)


def _at_phase(template: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Template ``(M, D)`` at phases ``s`` (any shape) by linear interpolation -> ``s.shape + (D,)``."""
    grid = np.linspace(0.0, 1.0, template.shape[0])
    return np.stack([np.interp(s, grid, template[:, d]) for d in range(template.shape[1])], -1)


def _accumulate(recordings: list, phase_of: list, points: int, dim: int) -> np.ndarray:
    """Average of the recordings' frames binned by phase (linear weights onto ``points`` bins)."""
    total, weight = np.zeros((points, dim)), np.zeros(points)
    for array, s in zip(recordings, phase_of):
        position = s * (points - 1)
        low = np.floor(position).astype(int).clip(0, points - 2)
        upper = position - low
        for bins, w in ((low, 1 - upper), (low + 1, upper)):
            np.add.at(total, bins, w[:, None] * array)
            np.add.at(weight, bins, w)
    seen = weight > 1e-9
    grid = np.arange(points)
    mean = total[seen] / weight[seen, None]
    return np.stack([np.interp(grid, grid[seen], mean[:, d]) for d in range(dim)], -1)


def learn_template(recordings: list, warps: np.ndarray, points: int, iterations: int = 3):
    """Template ``(M, D)``, typical length, each recording's best warp index and residual std.

    Starts from the uniformly time-normalised average, then alternates: each
    recording picks the warp whose phases fit it best (least squares), and the
    template is re-averaged at those phases (a hard-EM alignment).
    """
    length = float(np.median([len(r) for r in recordings]))
    filled = [_fill(r) for r in recordings]
    phase_of = [np.linspace(0.0, 1.0, len(r)) for r in filled]
    dim = filled[0].shape[1]
    template = _accumulate(filled, phase_of, points, dim)
    best = np.zeros(len(filled), dtype=int)
    for _ in range(iterations):
        for b, array in enumerate(filled):
            s = phases(len(array), length, warps)
            errors = ((_at_phase(template, s) - array[None]) ** 2).sum((-1, -2))
            best[b] = int(np.argmin(errors))
            phase_of[b] = s[best[b]]
        template = _accumulate(filled, phase_of, points, dim)
    residual = np.concatenate([(_at_phase(template, p) - a) for a, p in zip(filled, phase_of)])
    return template, length, best, float(np.sqrt(np.mean(residual**2)))


def aligned_residual(recording: np.ndarray, template: np.ndarray, length: float, warps: np.ndarray) -> float:
    """RMS deviation of ``recording`` from ``template`` at the warp that fits it best."""
    array = _fill(recording)
    errors = ((_at_phase(template, phases(len(array), length, warps)) - array[None]) ** 2).mean((-1, -2))
    return float(np.sqrt(errors.min()))


def action_templates(members: list, count: int, warps: np.ndarray, points: int) -> list:
    """One action's templates: ``(template, length, best warps, residual, phase variance)`` per style.

    A style of one recording fits it almost exactly, so its own residual says nothing about how a
    *new* demonstration deviates: its residual is instead the aligned deviation of its recording
    from the nearest other template of the action (a leave-one-out estimate). Its phase variance
    stays its own (the template's resolution error): the action's pooled variance, white noise added
    to every frame, made GunPoint's cross-validated accuracy fall from 0.87 to 0.56 (the disagreement
    between demonstrations is smooth in time, not white).
    """
    style = styles(members, count, points)
    groups = [[r for r, m in zip(members, style) if m == s] for s in np.unique(style)]
    fitted = []
    for group in groups:
        template, length, best, residual = learn_template(group, warps, points)
        fitted.append([template, length, best, residual, phase_variance(group, template, length, warps, best)])
    for j, group in enumerate(groups):
        others = [f for k, f in enumerate(fitted) if k != j]
        if len(group) == 1 and others:
            fitted[j][3] = min(aligned_residual(group[0], f[0], f[1], warps) for f in others)
    return [tuple(f) for f in fitted]


def phase_variance(recordings: list, template: np.ndarray, length: float, warps: np.ndarray, best: np.ndarray):
    """Residual variance ``(M, D)`` of the aligned recordings about ``template`` at each phase bin.

    Each recording is read at the phases of its best warp (``learn_template``); the squared
    deviations are averaged onto the template's ``M`` phase bins with the same linear weights as the
    template itself, so ``template +- sqrt(variance)`` is the across-demonstration band.
    """
    filled = [_fill(r) for r in recordings]
    phase_of = [phases(len(a), length, warps)[b] for a, b in zip(filled, best)]
    squared = [(_at_phase(template, p) - a) ** 2 for a, p in zip(filled, phase_of)]
    return _accumulate(squared, phase_of, template.shape[0], template.shape[1])


def warp_prior(best: np.ndarray, num_warps: int, pseudo_count: float = 1.0) -> np.ndarray:
    """``(W,)`` prior over warps: how often the training recordings chose each, plus ``pseudo_count`` each."""
    counts = np.bincount(np.asarray(best, dtype=int), minlength=num_warps).astype(np.float64)
    return (counts + pseudo_count) / (counts.sum() + pseudo_count * num_warps)


def styles(recordings: list, count: int, points: int) -> np.ndarray:
    """Cluster an action's recordings into ``count`` styles (k-means on time-normalised copies)."""
    count = max(1, min(count, len(recordings)))
    normalised = np.stack([_resample(_fill(r), points).reshape(-1) for r in recordings])
    centres = [normalised[0]]
    for _ in range(1, count):
        distance = np.min([((normalised - c) ** 2).sum(-1) for c in centres], 0)
        centres.append(normalised[int(np.argmax(distance))])
    centres = np.stack(centres)
    for _ in range(20):
        assign = ((normalised[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        centres = np.stack([normalised[assign == c].mean(0) if (assign == c).any() else centres[c]
                            for c in range(count)])
    return assign


def _resample(array: np.ndarray, points: int) -> np.ndarray:
    """A recording uniformly time-normalised to ``points`` frames."""
    source, target = np.linspace(0, 1, len(array)), np.linspace(0, 1, points)
    return np.stack([np.interp(target, source, array[:, d]) for d in range(array.shape[1])], -1)


def build(trajectories, labels, *, dt: float, inverse: str = "template", points: int = 32, speeds: int = 5,
          onsets: int = 3, spread: float = 1.25, shift: float = 0.15, horizon: float = 1.5, gain: float | None = None,
          robust: bool = True, templates: int = 1, variance: float = 0.0, warp_prior_count: float | None = None,
          outliers: float = 0.0, outlier_scale: float = 10.0, noise_scale: float = 1.0, tracking_share: float = 0.5,
          name: str = "demos") -> DBN:
    """One internal model per label, learned from labelled recordings; see the module docstring.

    Parameters
    ----------
    trajectories : list of ``(T_k, D)`` arrays (unequal lengths allowed; NaN = missing frame).
    labels : one label per recording; node ``i`` takes the sorted unique labels (``net.labels``).
    dt : seconds per frame.
    points : template resolution ``M`` over the phase.
    speeds, onsets, spread, shift : the warp grid: ``speeds`` rates in ``[1/spread, spread]`` times
        ``onsets`` shifts in ``[-shift, shift]`` of the action's typical length.
    horizon : the clock runs to ``horizon`` times the longest recording, then holds (the template's end).
    gain : feedback gain of the inverse model (1/s); default ``0.2 / dt`` (a 5-frame time constant).
    robust : add the static noise-level latent ``r`` (a scale mixture); ``False``: one noise level.
    variance : weight ``c >= 0`` of the learned per-phase variance ``v_j(s)`` of the aligned demonstrations
        in the white observation noise, ``sd_z(j, w, k)^2 = floor^2 + c v_j(s_w(k))``: frames where the
        demonstrations disagree (a movement's onset, its return) count less; 0: a fixed floor.
    warp_prior_count : ``None``: a uniform prior over warps; a number ``a >= 0``: a learned prior
        ``p(w | j)`` from how often the template's recordings chose each warp, plus ``a`` each.
    outliers, outlier_scale : per-frame robust observation noise: with probability ``outliers`` in ``[0, 1)``
        (learnable) a frame's sensor noise is ``outlier_scale`` (> 1) times wider, a two-component scale
        mixture drawn afresh every frame (node ``o``). The configurations then branch every frame:
        ``msp.compile`` (Rao-Blackwellised SMC) or ``msp.exact(net, approximate=True)`` (IMM) filter it,
        ``msp.exact`` refuses. 0: no node ``o``.
    noise_scale : ``c > 0`` multiplies the learned residual scale ``sigma`` (every noise std of the model). The
        posterior over templates is a kernel classifier, ``p(j | z_0:t) ~ p(j) exp(-d_j^2 / (2 c^2 sigma^2))``
        for white noise: ``c`` is its temperature (small: the nearest template takes all; large: a vote).
    tracking_share : ``rho`` in ``(0, 1)``: the share of the residual variance ``sigma^2`` given to the smooth
        tracking error ``e`` (stationary variance ``rho sigma^2``, correlated over ``1 / (gain dt)`` frames); the
        rest, ``(1 - rho) sigma^2``, is white sensor noise ``n``. Small: a sustained deviation from a template
        (a level offset, a plateau) costs as much as the same deviation in white noise (as in nearest-neighbour
        distance); large: it is explained away as tracking error.

    Returns a ``DBN`` with nodes ``i``, ``j`` (the action's template), ``w``, ``k``, ``r``, ``u``, ``e``, ``n``, ``z``;
    ``net.labels`` lists the actions, ``net.templates`` the templates ``(K, M, D)``.
    """
    if inverse != "template":
        raise ModelError(f"demos.build: inverse={inverse!r}; the learned inverse model is 'template'")
    if not (isinstance(dt, (int, float)) and dt > 0):
        raise ModelError(f"demos.build: dt must be a positive number of seconds per frame, got {dt!r}")
    _check_options(variance, warp_prior_count, outliers, outlier_scale, noise_scale, tracking_share)
    recordings, index, classes = check_recordings(trajectories, labels)
    warps = warp_grid(speeds, onsets, spread, shift)
    fitted, action_of = [], []
    for c in range(len(classes)):
        learned = action_templates([r for r, y in zip(recordings, index) if y == c], templates, warps, points)
        fitted.extend(learned)
        action_of.extend([c] * len(learned))
    clock = int(np.ceil(horizon * max(len(r) for r in recordings)))
    levels = NOISE_LEVELS if robust else (1.0,)
    grids = [phases(clock, f[1], warps) for f in fitted]
    bias = np.stack([_at_phase(f[0], s) for f, s in zip(fitted, grids)])
    residual = noise_scale * max(float(np.mean([f[3] for f in fitted])), 1e-6)
    floor = 0.05 * residual / np.sqrt(2.0)
    # (J, W, L): the white noise's std at each template, warp and clock value (mean over coordinates).
    spread_at = np.stack([_at_phase(f[4], s).mean(-1) for f, s in zip(fitted, grids)])
    observation_scale = np.sqrt(floor**2 + variance * spread_at) if variance > 0 else floor
    warp_probs = None if warp_prior_count is None else \
        np.stack([warp_prior(f[2], len(warps), warp_prior_count) for f in fitted])
    noise = Noise(levels, observation_scale, outliers, outlier_scale, tracking_share)
    net = _declare(name, bias, np.array(action_of), noise, residual, dt, gain if gain is not None else 0.2 / dt,
                   warp_probs)
    net.labels = [v.item() if isinstance(v, np.generic) else v for v in classes]
    net.templates = np.stack([f[0] for f in fitted])
    net.template_variance = np.stack([f[4] for f in fitted])
    net.warps = warps
    return net


class Noise(NamedTuple):
    """The observation noise of ``build``: static levels, the white floor (scalar or ``(J, W, L)``), outliers,
    and the share of the residual variance given to the tracking error (the rest is sensor noise)."""

    levels: tuple
    observation_scale: object
    outliers: float
    outlier_scale: float
    tracking_share: float = 0.5


def _check_options(variance, warp_prior_count, outliers, outlier_scale, noise_scale=1.0, tracking_share=0.5) -> None:
    """``ModelError`` naming the argument and the fix for a noise, variance, warp or outlier option out of range."""
    def number(value):
        return not isinstance(value, bool) and isinstance(value, (int, float)) and bool(np.isfinite(value))

    if not number(variance) or variance < 0:
        raise ModelError(f"demos.build: variance={variance!r}; give a finite number >= 0 (0: no per-phase variance)")
    if warp_prior_count is not None and (not number(warp_prior_count) or warp_prior_count < 0):
        raise ModelError(f"demos.build: warp_prior_count={warp_prior_count!r}; give a finite number >= 0 (or None "
                         f"for a uniform prior over warps)")
    if not number(outliers) or not 0.0 <= outliers < 1.0:
        raise ModelError(f"demos.build: outliers={outliers!r}; give the per-frame outlier probability in [0, 1) "
                         f"(0: Gaussian sensor noise)")
    if not number(outlier_scale) or outlier_scale <= 1.0:
        raise ModelError(f"demos.build: outlier_scale={outlier_scale!r}; give how many times wider an outlier "
                         f"frame's noise is, a number > 1")
    if not number(noise_scale) or noise_scale <= 0:
        raise ModelError(f"demos.build: noise_scale={noise_scale!r}; give a finite number > 0 (the multiple of the "
                         f"learned noise scale; 1: as learned)")
    if not number(tracking_share) or not 0.0 < tracking_share < 1.0:
        raise ModelError(f"demos.build: tracking_share={tracking_share!r}; give the share of the residual variance "
                         f"in the tracking error, a number in (0, 1) (0.5: half tracking error, half sensor noise)")


def _declare(name, bias, action_of, noise: Noise, residual, dt, gain, warp_probs) -> DBN:
    """The DBN around the observation bias ``(J, W, L, D)`` of ``J`` templates (``action_of`` ``(J,)``).

    ``noise``: the sensor's levels and outliers and the white noise std of ``z`` (``Noise``);
    ``warp_probs``: ``None`` (uniform ``p(w)``) or ``(J, W)`` rows ``p(w | j)``.
    """
    num_templates, num_warps, clock, dim = bias.shape
    num_actions = int(action_of.max()) + 1
    decay = 1.0 - dt * gain
    if not 0.0 < decay < 1.0:
        raise ModelError(f"demos.build: gain={gain} with dt={dt} is not a stable first-order tracker; give "
                         f"0 < gain < 1/dt")
    # A share of the residual variance to the tracking error (its stationary std), the rest to the sensor.
    error_std = residual * np.sqrt(noise.tracking_share)
    sensor_std = residual * np.sqrt(1.0 - noise.tracking_share)
    command_scale = error_std * np.sqrt(1.0 - decay**2) / dt
    net = DBN(name)
    # j depends on i (not i on j): clamping i to a label (msp.fit's labels) then restricts j to that
    # action's templates, and p(i) stays uniform whatever p(j | i) learns.
    net.node("i", Discrete(num_actions), init=cpd.Table(np.full(num_actions, 1.0 / num_actions)), cpd=cpd.Persist())
    member = np.eye(num_actions)[action_of].T                       # (K, J): template j belongs to action i
    net.node("j", Discrete(num_templates), init=cpd.Table(Param(member / member.sum(1, keepdims=True)), given=["i"]),
             cpd=cpd.Persist())
    warp_init = cpd.Table(Param(np.full(num_warps, 1.0 / num_warps))) if warp_probs is None else \
        cpd.Table(Param(warp_probs), given=["j"])
    net.node("w", Discrete(num_warps), init=warp_init, cpd=cpd.Persist())
    shift_table = np.eye(clock)[np.minimum(np.arange(clock) + 1, clock - 1)]
    net.node("k", Discrete(clock), init=cpd.Table(np.eye(clock)[0]), cpd=cpd.Table(shift_table, given=["k[t-1]"]))
    levels = noise.levels
    prior = np.array(NOISE_PRIOR[: len(levels)]) / sum(NOISE_PRIOR[: len(levels)])
    net.node("r", Discrete(len(levels)), init=cpd.Table(Param(prior) if len(levels) > 1 else prior), cpd=cpd.Persist())
    net.node("u", Real(dim), cpd=cpd.Attractor(np.zeros((num_actions, dim)),
                                                gain=Param(np.full(num_actions, gain), positive=True),
                                                scale=Param(np.full(num_actions, command_scale), positive=True),
                                                given=["e[t-1]", "i"]))
    net.node("e", Real(dim), init=cpd.LinearGaussian([], bias=np.zeros(dim), scale=Param(error_std, positive=True)),
             cpd=cpd.Kinematic(dt, 0.1 * error_std, given=["e[t-1]", "u"]))
    # The sensor noise n_t has a learnable scale per noise level: indexed by r alone (a LinearGaussian's
    # scale is indexed by all its discrete parents, so z itself keeps a small fixed floor).
    sensor_scale, sensor_parents = sensor_std * np.asarray(levels), ["r"]
    if noise.outliers > 0:
        # One Param for slice 0 and later slices: the outlier probability is one (tied) parameter.
        frequency = Param(np.array([1.0 - noise.outliers, noise.outliers]))
        net.node("o", Discrete(2), init=cpd.Table(frequency), cpd=cpd.Table(frequency))
        sensor_scale = sensor_scale[:, None] * np.array([1.0, noise.outlier_scale])
        sensor_parents = ["r", "o"]
    net.node("n", Real(dim), cpd=cpd.LinearGaussian([], bias=np.zeros(dim), scale=Param(sensor_scale, positive=True),
                                                     given=sensor_parents))
    net.node("z", Real(dim), cpd=cpd.LinearGaussian([1.0, 1.0], bias=np.ascontiguousarray(bias),
                                                     scale=noise.observation_scale, given=["e", "n", "j", "w", "k"]),
             observed=True)
    return net


def with_metadata(net: DBN, source: DBN) -> DBN:
    """``net`` (e.g. ``msp.fit(...).net``) given ``source``'s labels, templates and warps."""
    for key in ("labels", "templates", "warps"):
        if hasattr(source, key):
            setattr(net, key, getattr(source, key))
    return net


def save(net: DBN, path) -> Path:
    """Write ``net`` as JSON with its action labels (``DBN.load`` reads the network; ``load`` the labels too)."""
    spec = net.to_spec()
    spec["labels"] = list(getattr(net, "labels", []))
    path = Path(path)
    path.write_text(json.dumps(spec))
    return path


def load(path) -> DBN:
    """A network written by ``save`` (or ``motorsim fit``), with ``net.labels``."""
    spec = json.loads(Path(path).read_text())
    net = DBN.from_spec(spec)
    net.labels = spec.get("labels") or list(range(net.nodes["i"].space.card))
    return net


def cross_validate(trajectories, labels, *, dt: float, grid, folds: int = 5, shares=SHARES, seed: int = 0,
                   progress: bool = False, score_share: float | None = None) -> CrossValidation:
    """Pick ``build`` keyword arguments by stratified ``folds``-fold cross-validation on these recordings.

    Parameters
    ----------
    trajectories, labels, dt : as for ``build`` (the *training* recordings only).
    grid : ``{"argument": [values, ...]}`` (every combination) or a list of keyword dicts.
    folds : number of folds (2 to the fewest recordings of one action).
    shares : the shares ``(0, 1]`` of each held-out recording at which its online posterior is read.
    score_share : ``None``: score a setting by its accuracy averaged over ``shares``; one of ``shares``: by its
        accuracy at that share (ties: the mean), for a goal stated at one share of the movement.

    Returns ``CrossValidation(best, settings, accuracy, shares, log_score)``: each fold builds from the
    other folds and recognises its recordings online (exact filtering); score = held-out accuracy
    averaged over ``shares`` (or at ``score_share``), ties broken by the mean ``log p(true action | z_0:t)``
    (``demo_selection.py``).
    """
    recordings, index, _ = check_recordings(trajectories, labels)
    return select(build, recordings, index, labels, dt=dt, grid=grid, folds=folds, shares=shares, seed=seed,
                  progress=progress, score_share=score_share)


__all__ = ["CrossValidation", "build", "check_recordings", "cross_validate", "learn_template", "load", "phase_variance",
           "phases", "save", "warp_grid", "warp_prior", "with_metadata"]
