"""The ``Recording`` type and what every reader shares: units, selection, resampling.

A recording is a table of frames by coordinates, ``z`` ``(T, D)`` float64 in
metres, with a frame rate, one name per coordinate (``"hand_x"``) and the
facts read from the file (``meta``). Missing coordinates are ``NaN``: a marker
dropped in a frame reads ``NaN`` in exactly that frame, which the engines treat
as missing per dimension (``observations.py``).

Resampling to the model's rate is linear interpolation between the two
neighbouring samples in time; a target time that falls next to a missing
sample is missing (a gap is never bridged by inventing data), one that falls
exactly on a sample takes it as it is.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import ModelError

#: metres per unit, for the spellings motion-capture files use.
UNITS = {"m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0, "cm": 0.01, "mm": 0.001,
         "in": 0.0254, "inch": 0.0254, "inches": 0.0254, "ft": 0.3048}
AXIS_SEPARATORS = "_.: "
DEFAULT_FPS = 25.0   # the paper's frame rate: what a file that gives no rate is taken to be recorded at


@dataclass
class Recording:
    """Frames of measured coordinates.

    Attributes
    ----------
    z : ``(T, D)`` float64 tensor in metres; ``NaN`` marks a missing coordinate.
    fps : frames per second of ``z``. A file that gives no rate (a ``.npy``, a CSV without a time
        column or ``# fps``) is taken to be at the ``fps`` asked for, else 25 (``meta["fps_assumed"]``).
    units : ``"m"`` after loading (the file's own unit is ``meta["source_units"]``).
    names : ``D`` coordinate names, e.g. ``["hand_x", "hand_y"]``.
    meta : what the reader found: ``path``, ``format``, ``source_fps``, ``source_units``,
        ``markers``, ``resampled``, ...
    """

    z: torch.Tensor
    fps: float
    units: str = "m"
    names: list = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.z.shape[0])

    @property
    def markers(self) -> list:
        """Marker names in order of first appearance (the prefix of each coordinate's name)."""
        return list(dict.fromkeys(marker_of(name) for name in self.names))

    def observations(self, node: str = "z") -> dict:
        """``{node: z}``, ready for ``run``."""
        return {node: self.z}


def marker_of(name: str) -> str:
    """``"hand_x" -> "hand"``: the name up to its last axis separator (the whole name if none)."""
    match = re.match(rf"^(.*)[{re.escape(AXIS_SEPARATORS)}]([^{re.escape(AXIS_SEPARATORS)}]+)$", name)
    return match.group(1) if match else name


def metres_per_unit(units: str, where: str) -> float:
    key = str(units).strip().lower()
    if key not in UNITS:
        raise ModelError(f"{where}: unknown units {units!r}; use one of {sorted(set(UNITS))}")
    return UNITS[key]


def select(values: np.ndarray, names: list, markers=None, columns=None, where: str = "recording"):
    """Keep the coordinates of ``markers`` (by marker name) and then ``columns`` (names or indices)."""
    if markers is not None:
        markers = [markers] if isinstance(markers, str) else list(markers)
        known = list(dict.fromkeys(marker_of(n) for n in names))
        unknown = [m for m in markers if m not in known]
        if unknown:
            raise ModelError(f"{where}: unknown marker(s) {unknown}; the file has markers {known}")
        keep = [i for m in markers for i, n in enumerate(names) if marker_of(n) == m]
        values, names = values[:, keep], [names[i] for i in keep]
    if columns is not None:
        columns = [columns] if isinstance(columns, (str, int)) else list(columns)
        keep = []
        for column in columns:
            if isinstance(column, (int, np.integer)) and not isinstance(column, bool):
                if not -len(names) <= column < len(names):
                    raise ModelError(f"{where}: column index {column} is out of range; the data have "
                                     f"{len(names)} columns {names}")
                keep.append(int(column) % len(names))
            elif column in names:
                keep.append(names.index(column))
            else:
                raise ModelError(f"{where}: unknown column {column!r}; the data have columns {names}")
        values, names = values[:, keep], [names[i] for i in keep]
    return values, names


def check_times(times: np.ndarray, where: str) -> None:
    """Time stamps must be finite and strictly increasing; the error names the first bad row."""
    if not np.isfinite(times).all():
        row = int(np.flatnonzero(~np.isfinite(times))[0])
        raise ModelError(f"{where}: time stamp of frame {row} is missing or not finite; every frame needs a time")
    steps = np.diff(times)
    if (steps <= 0).any():
        row = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise ModelError(f"{where}: time stamps are not strictly increasing at frame {row} "
                         f"({times[row - 1]!r} then {times[row]!r}); sort the rows or fix the time column")


def resample(values: np.ndarray, times: np.ndarray, fps: float) -> np.ndarray:
    """Values ``(T, D)`` at ``times`` ``(T,)`` on the grid ``times[0] + k / fps`` up to the last time.

    Linear interpolation; ``NaN`` wherever a neighbour used with non-zero weight is ``NaN``.
    """
    count = int(math.floor((times[-1] - times[0]) * fps + 1e-9)) + 1
    grid = times[0] + np.arange(count) / fps
    right = np.clip(np.searchsorted(times, grid, side="right"), 1, len(times) - 1)
    left = right - 1
    span = times[right] - times[left]
    weight = np.clip((grid - times[left]) / np.where(span > 0, span, 1.0), 0.0, 1.0)[:, None]
    exact_left, exact_right = weight == 0.0, weight == 1.0
    mixed = (1 - weight) * values[left] + weight * values[right]
    # A NaN neighbour with weight exactly 0 must not turn an exact sample into NaN.
    return np.where(exact_left, values[left], np.where(exact_right, values[right], mixed))


def finish(values, names, *, where, fmt, source_fps, source_units, times=None, fps=None, units=None,
           markers=None, columns=None, meta=None) -> Recording:
    """Select, convert to metres and resample: the common tail of every reader."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[0] == 0 or values.shape[1] == 0:
        raise ModelError(f"{where}: no data (shape {values.shape}); a recording needs at least one frame and "
                         f"one coordinate")
    if np.isinf(values).any():
        frame, column = (int(i) for i in np.argwhere(np.isinf(values))[0])
        raise ModelError(f"{where}: frame {frame}, column {names[column]!r} is infinite; use NaN (or an empty "
                         f"field) for a missing value")
    values, names = select(values, list(names), markers, columns, where)
    scale = metres_per_unit(units if units is not None else (source_units or "m"), where)
    values = values * scale
    rate = source_fps
    if times is not None:
        check_times(times, where)
        steps = np.diff(times)
        rate = rate or (1.0 / float(np.median(steps)) if len(steps) else fps)
    assumed = rate is None
    if assumed:   # no time column, no rate in the file: taken at the rate asked for, else the paper's 25 fps
        rate = float(fps) if fps is not None else DEFAULT_FPS
    target = float(fps) if fps is not None else float(rate)
    if not target > 0:
        raise ModelError(f"{where}: fps must be positive, got {fps!r}")
    if times is None:
        times = np.arange(values.shape[0]) / rate
    steps = np.diff(times)
    uniform = len(steps) == 0 or np.allclose(steps, 1.0 / target, rtol=1e-6, atol=0)
    resampled = not uniform
    if resampled:
        values = resample(values, times, target)
    applied = units if units is not None else (source_units or "m")
    info = {"format": fmt, "source_fps": float(rate), "source_units": applied, "resampled": resampled,
            "source_frames": int(len(times)), "start_time": float(times[0]), "fps_assumed": assumed}
    info.update(meta or {})
    return Recording(torch.tensor(values, dtype=torch.float64), target, "m", names, info)
