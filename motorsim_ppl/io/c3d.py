"""C3D motion capture, read and written through ezc3d (the lab standard's maintained reader).

A C3D file stores 3-D points ``(4, M, T)`` (x, y, z, 1) with labels
(``POINT:LABELS``), a rate (``POINT:RATE``) and a unit (``POINT:UNITS``, usually
``mm``); a marker the cameras lost in a frame has a negative residual and
reads ``NaN``. ``load_c3d`` names the coordinates ``<label>_x``, ``_y``, ``_z``.
``save_c3d`` pads 2-D recordings with ``z = 0`` and records the real columns in a
``MOTORSIM:COLUMNS`` parameter, so that ``load_c3d`` returns what was saved.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ModelError
from .recording import Recording, finish, marker_of

AXES = ("x", "y", "z")


def _ezc3d():
    try:
        import ezc3d
    except ImportError:
        raise ModelError("reading C3D needs ezc3d: pip install 'motorsim-ppl[io]' (or pip install ezc3d)") from None
    return ezc3d


def _parameter(parameters, group, name, default=None):
    try:
        return parameters[group][name]["value"]
    except KeyError:
        return default


def load_c3d(path, *, markers=None, fps=None, units=None, columns=None, source_fps=None) -> Recording:
    """Read the points of a C3D file; ``Recording.z`` ``(T, 3 M)`` in metres (or the saved columns)."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such file")
    try:
        data = _ezc3d().c3d(str(path))
    except (RuntimeError, ValueError, OSError) as error:
        raise ModelError(f"{path}: not a readable C3D file ({error})") from None
    points = np.asarray(data["data"]["points"], dtype=np.float64)[:3]          # (3, M, T)
    if points.shape[1] == 0 or points.shape[2] == 0:
        raise ModelError(f"{path}: the C3D file has no points (markers: {points.shape[1]}, frames: "
                         f"{points.shape[2]})")
    residuals = np.asarray(data["data"]["meta_points"]["residuals"], dtype=np.float64)[0]   # (M, T)
    points = np.where(residuals[None] < 0, np.nan, points)
    labels = [str(label).strip() for label in _parameter(data["parameters"], "POINT", "LABELS", [])]
    labels = labels + [f"m{j}" for j in range(len(labels), points.shape[1])]
    frames = points.transpose(2, 1, 0).reshape(points.shape[2], -1)                  # (T, M * 3)
    names = [f"{label}_{axis}" for label in labels[: points.shape[1]] for axis in AXES]
    saved = [str(c) for c in _parameter(data["parameters"], "MOTORSIM", "COLUMNS", [])]
    if saved and set(saved) <= set(names) and columns is None:
        keep = [names.index(c) for c in saved]
        frames, names = frames[:, keep], saved
    rate = _parameter(data["parameters"], "POINT", "RATE", [None])[0]
    file_units = (_parameter(data["parameters"], "POINT", "UNITS", ["mm"]) or ["mm"])[0].strip() or "mm"
    return finish(frames, names, where=str(path), fmt="c3d", source_fps=source_fps or rate, source_units=file_units,
                  fps=fps, units=units, markers=markers, columns=columns,
                  meta={"path": str(path), "labels": labels[: points.shape[1]]})


def save_c3d(recording: Recording, path) -> Path:
    """Write ``recording`` as C3D (metres, its rate, one point per marker; ``NaN`` = a dropped marker)."""
    ezc3d = _ezc3d()
    path = Path(path)
    z = recording.z.detach().cpu().double().numpy()
    names = list(recording.names) or [f"m0_{axis}" for axis in AXES[: z.shape[1]]]
    markers = list(dict.fromkeys(marker_of(n) for n in names))
    points = np.zeros((4, len(markers), z.shape[0]))
    points[3] = 1.0
    padded = False
    for column, name in enumerate(names):
        marker, axis = marker_of(name), name[len(marker_of(name)) + 1:]
        if axis not in AXES:
            raise ModelError(f"save_c3d: column {name!r} is not <marker>_x, _y or _z; C3D stores 3-D points, so "
                             f"name the columns like 'hand_x'")
        points[AXES.index(axis), markers.index(marker)] = z[:, column]
    for index, marker in enumerate(markers):
        present = {n[len(marker) + 1:] for n in names if marker_of(n) == marker}
        padded = padded or present != set(AXES)
        missing = np.isnan(points[:3, index]).any(0)
        points[:3, index, missing] = np.nan            # a dropped marker loses all three coordinates
    container = ezc3d.c3d()
    container["parameters"]["POINT"]["RATE"]["value"] = [float(recording.fps)]
    container["parameters"]["POINT"]["LABELS"]["value"] = tuple(markers)
    container["parameters"]["POINT"]["UNITS"]["value"] = [recording.units]
    container["data"]["points"] = points
    if padded:
        container.add_parameter("MOTORSIM", "COLUMNS", list(names))
    container.write(str(path))
    return path
