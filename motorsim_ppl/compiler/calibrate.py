"""``msp.diagnose``: a filter run checked against what the model predicts its evidence to be.

``CompiledSMC.run`` checks weight collapse on every run for free
(``inference/diagnostics.py``), and calibrates where a stream came close to it
(ESS below the floor on two frames: ``check_run``). Whether the evidence increments are *far outside
what the model predicts* needs the model's predictive distribution of those
increments; ``calibrate`` measures it the direct way: it simulates ``replicates``
sequences from the declared DBN itself (same frames, same missing-data pattern),
runs the same compiled filter on them as one batched run, and keeps the
per-frame median and robust spread of their increments. ``diagnose`` then flags
frames whose increment lies more than ``tolerance`` spreads below the median
(rule 2 of ``inference/diagnostics.py``) besides the weight-collapse rule.

>>> import numpy as np, motorsim_ppl as msp
>>> from motorsim_ppl.models import reaching
>>> net = reaching.build(np.array([[0.3, 0.3], [-0.3, 0.3]]))
>>> smc = msp.compile(net, particles=100, proposal="bootstrap")
>>> z = msp.simulate(net, 20, seed=1)["z"]
>>> msp.diagnose(smc, {"z": z}).degenerate
False

The cost is one batched filter run over ``replicates`` streams per (filter, frame
count, missing pattern), cached on the compiled filter.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import ModelError
from ..graph.simulate import simulate
from ..inference.diagnostics import (
    Calibration,
    Diagnostics,
    calibration_from,
    diagnose_traces,
    ess_floor_for,
    warn_if_degenerate,
)


def _pattern(net, observations: dict) -> dict:
    """The missing-data pattern of the first stream: ``{name: (T, *E) bool}`` (True where missing)."""
    pattern = {}
    for name in net.validate().observed:
        if name not in observations:
            continue
        value = torch.as_tensor(observations[name])
        discrete = not net.nodes[name].space.event_shape
        batched = value.dim() == (2 if discrete else 3)
        first = value[0] if batched else value
        pattern[name] = first < 0 if discrete else torch.isnan(first.double())
    return pattern


def calibrate(smc, observations: dict, replicates: int = 32, seed: int = 12345) -> Calibration:
    """Per-frame median and spread of the filter's increments on data simulated from its own model.

    ``observations`` gives the frame count and the missing pattern (first stream). Shapes:
    ``Calibration.median``, ``.spread`` ``(T,)``.
    """
    if not isinstance(replicates, int) or replicates < 4:
        raise ModelError(f"replicates must be an integer >= 4 (a spread needs a few sequences), got {replicates!r}")
    pattern = _pattern(smc.net, observations)
    if not pattern:
        raise ModelError(f"diagnose: no observed node of DBN {smc.net.name!r} in the observations "
                         f"({sorted(observations)}); observed nodes: {list(smc.net.validate().observed)}")
    frames = int(next(iter(pattern.values())).shape[0])
    key = (frames, replicates, seed, tuple((n, m.numpy().tobytes()) for n, m in pattern.items()))
    cache = smc.__dict__.setdefault("_calibrations", {})
    if key in cache:
        return cache[key]
    sample = simulate(smc.net, frames, streams=replicates, seed=seed, dtype=torch.float64)
    synthetic = {}
    for name, missing in pattern.items():
        value = sample[name].clone()
        value[missing.expand_as(value)] = -1 if not value.is_floating_point() else math.nan
        synthetic[name] = value
    result = smc.engine.run(synthetic)
    observed = result.extras.get("observed", torch.ones_like(result.log_evidence_increments, dtype=torch.bool))
    cache[key] = calibration_from(result.log_evidence_increments, observed)
    return cache[key]


def diagnose(smc, observations: dict, replicates: int = 32, tolerance: float = 12.0, run_length: int = 3,
             ess_floor: float | None = None, warn: bool = True, result=None) -> Diagnostics:
    """Run ``smc`` on ``observations`` (or take its ``result``) and check it with both rules.

    Returns the run's ``Diagnostics`` (also attached to the result as ``result.diagnostics``) and,
    with ``warn``, issues ``msp.DegeneracyWarning`` naming the frames when either rule fires.
    """
    import warnings

    from ..errors import DegeneracyWarning

    if result is None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DegeneracyWarning)   # judged below, with both rules
            result = smc.engine.run(observations)
    calibration = calibrate(smc, observations, replicates=replicates)
    base = result.diagnostics
    diagnostics = diagnose_traces(base.ess_trace, base.increment_trace, base.resampled_trace, base.injected_trace,
                                  base.ancestor_trace, base.observed_trace, smc.num_particles, calibration,
                                  ess_floor=ess_floor, run_length=run_length, tolerance=tolerance,
                                  squeeze=base.squeeze)
    result.extras["diagnostics"] = diagnostics
    if warn:
        warn_if_degenerate(diagnostics, stacklevel=3)
    return diagnostics


def screened(diagnostics: Diagnostics, frames: int = 2) -> torch.Tensor:
    """Streams worth a calibrated look: not flagged, but ESS below the floor on ``frames`` observed frames.

    Cheap, and rare on well-specified data (the calibration is then seldom paid for).
    """
    floor = ess_floor_for(diagnostics.num_particles)
    ess, observed, flags = diagnostics.ess_trace, diagnostics.observed_trace, diagnostics.flags
    if ess.device.type == observed.device.type == flags.device.type == "cpu" and not ess.requires_grad:
        # (every run asks: by NumPy, the same comparisons in a third of the torch calls' time)
        low = (ess.numpy().astype(np.float64, copy=False) < floor) & observed.numpy()
        return torch.from_numpy((np.add.reduce(low, -1) >= frames) & ~flags.numpy())
    low = (ess.double() < floor) & observed
    return (low.sum(-1) >= frames) & ~flags


def check_run(smc, observations: dict, result) -> bool:
    """What ``CompiledSMC.run`` does after filtering: warn on weight collapse, and where a stream came close
    (``screened``), also on evidence outside the calibrated predictive; returns whether it warned.

    A model the calibration cannot simulate (e.g. input nodes without their inputs) keeps the
    weight-collapse verdict.
    """
    from ..errors import InferenceError

    diagnostics = result.diagnostics
    if result.method.startswith("smc") and bool(screened(diagnostics).any()):
        try:
            diagnostics = diagnose(smc, observations, result=result, warn=False)
        except (ModelError, InferenceError):
            pass
    return warn_if_degenerate(diagnostics, stacklevel=4)


__all__ = ["calibrate", "check_run", "diagnose", "screened"]
