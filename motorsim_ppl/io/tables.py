"""CSV and NumPy (``.npy`` / ``.npz``) recordings: readers and writers.

CSV: an optional header row (detected: a first row with a field that is not a
number), ``#``-comment lines that may carry ``# fps: 25`` and ``# units: mm``,
comma, semicolon, tab or whitespace delimiters, an optional time column
(``time``, ``t``, ``timestamp``, ``time_s``; seconds) and an optional frame
index column (``frame``), which is dropped. Empty fields, ``nan``, ``NA`` and
``null`` are missing (``NaN``). NumPy: an array ``(T, D)`` or ``(T, M, 3)``
(markers by axes); an ``.npz`` holds it as ``z`` with optional ``fps``,
``units``, ``names`` and ``time`` entries, which ``save_npz`` writes.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .recording import Recording, finish

TIME_COLUMNS = ("time", "t", "timestamp", "time_s", "seconds")
INDEX_COLUMNS = ("frame", "frames", "index")
MISSING = ("", "nan", "na", "n/a", "null", "none", "-")


def _number(text: str) -> float:
    if text.strip().lower() in MISSING:
        return math.nan
    return float(text)


def _is_number(text: str) -> bool:
    try:
        _number(text)
        return True
    except ValueError:
        return False


def _split(line: str, delimiter) -> list:
    return [field.strip().strip('"') for field in (line.split(delimiter) if delimiter else line.split())]


def _delimiter(line: str):
    for candidate in (",", ";", "\t"):
        if candidate in line:
            return candidate
    return None


def _read_lines(path: Path):
    """``(comment metadata, [(line number, text)])`` of the non-empty, non-comment lines."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ModelError(f"{path}: not a text CSV file (it is not UTF-8)") from None
    meta, rows = {}, []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith("#"):
            key, sep, value = stripped[1:].partition(":")
            if sep:
                meta[key.strip().lower()] = value.strip()
        elif stripped:
            rows.append((number, line))
    return meta, rows


def _parse_rows(rows, delimiter, width, path):
    data = np.empty((len(rows), width))
    for index, (number, line) in enumerate(rows):
        fields = _split(line, delimiter)
        if len(fields) != width:
            raise ModelError(f"{path}: line {number} has {len(fields)} fields but the header/first row has "
                             f"{width}; every row needs the same columns (leave a field empty for a missing value)")
        try:
            data[index] = [_number(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_number(f))
            raise ModelError(f"{path}: line {number} has a non-numeric field {bad!r}; use numbers, or an empty "
                             f"field / nan for a missing value") from None
    return data


def load_csv(path, *, markers=None, fps=None, units=None, columns=None, source_fps=None) -> Recording:
    """Read a CSV recording (see the module docstring); ``Recording.z`` in metres at ``fps``."""
    path = Path(path)
    meta, rows = _read_lines(path)
    if not rows:
        raise ModelError(f"{path}: the file is empty (no data rows)")
    delimiter = _delimiter(rows[0][1])
    first = _split(rows[0][1], delimiter)
    header = not all(_is_number(f) for f in first)
    names = first if header else [f"c{j}" for j in range(len(first))]
    body = rows[1:] if header else rows
    if not body:
        raise ModelError(f"{path}: the file has a header but no data rows")
    data = _parse_rows(body, delimiter, len(names), path)
    lowered = [n.lower() for n in names]
    times = None
    time_index = next((lowered.index(n) for n in TIME_COLUMNS if n in lowered), None)
    if time_index is not None:
        times = data[:, time_index]
    drop = {time_index} | {lowered.index(n) for n in INDEX_COLUMNS if n in lowered}
    keep = [j for j in range(len(names)) if j not in drop]
    file_fps = float(meta["fps"]) if "fps" in meta else None
    return finish(data[:, keep], [names[j] for j in keep], where=str(path), fmt="csv",
                  source_fps=source_fps or file_fps, source_units=meta.get("units"), times=times, fps=fps,
                  units=units, markers=markers, columns=columns, meta={"path": str(path), "header": header})


def save_csv(recording: Recording, path, *, time: bool = True, digits: int = 9) -> Path:
    """Write ``recording`` as CSV (``# fps``/``# units`` comments, a header, a time column, empty = missing)."""
    path = Path(path)
    z = recording.z.detach().cpu().double().numpy()
    names = list(recording.names) or [f"c{j}" for j in range(z.shape[1])]
    lines = [f"# fps: {recording.fps:g}", f"# units: {recording.units}", ",".join((["time"] if time else []) + names)]
    for t, row in enumerate(z):
        fields = ["" if math.isnan(v) else f"{v:.{digits}g}" for v in row]
        lines.append(",".join(([f"{t / recording.fps:.9g}"] if time else []) + fields))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _marker_names(array: np.ndarray, names=None) -> list:
    if names is not None:
        return [str(n) for n in names]
    if array.ndim == 3:
        return [f"m{j}_{axis}" for j in range(array.shape[1]) for axis in "xyz"[: array.shape[2]]]
    return [f"c{j}" for j in range(array.shape[1])]


def _as_frames(array: np.ndarray, path) -> np.ndarray:
    if array.ndim == 3:
        return array.reshape(array.shape[0], -1)
    if array.ndim == 1:
        return array[:, None]
    if array.ndim != 2:
        raise ModelError(f"{path}: array has shape {array.shape}; expected (T, D) frames by coordinates or "
                         f"(T, M, 3) frames by markers by axes")
    return array


def load_numpy(path, *, markers=None, fps=None, units=None, columns=None, source_fps=None) -> Recording:
    """Read a ``.npy`` array or an ``.npz`` archive (``z`` or its only array; ``fps``, ``units``, ``names``)."""
    path = Path(path)
    try:
        loaded = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:
        raise ModelError(f"{path}: not a readable NumPy file ({error})") from None
    entries = {}
    if isinstance(loaded, np.lib.npyio.NpzFile):
        with loaded:
            entries = {k: loaded[k] for k in loaded.files}
        if "z" in entries:
            array = entries["z"]
        else:
            arrays = [k for k, v in entries.items() if v.ndim >= 2]
            if len(arrays) != 1:
                raise ModelError(f"{path}: expected an array 'z' (or a single 2-D array); found {sorted(entries)}")
            array = entries[arrays[0]]
    else:
        array = loaded
    if not np.issubdtype(array.dtype, np.number):
        raise ModelError(f"{path}: array has dtype {array.dtype}; expected numbers")
    names = _marker_names(array, entries.get("names"))
    frames = _as_frames(array.astype(np.float64), path)
    if len(names) != frames.shape[1]:
        raise ModelError(f"{path}: {len(names)} names for {frames.shape[1]} columns; they must match")
    file_fps = float(entries["fps"]) if "fps" in entries else None
    file_units = str(entries["units"]) if "units" in entries else None
    times = entries["time"].astype(np.float64) if "time" in entries else None
    if times is not None and times.shape != (frames.shape[0],):
        raise ModelError(f"{path}: 'time' has shape {times.shape} but there are {frames.shape[0]} frames")
    return finish(frames, names, where=str(path), fmt=path.suffix.lstrip(".").lower(),
                  source_fps=source_fps or file_fps, source_units=file_units, times=times, fps=fps, units=units,
                  markers=markers, columns=columns, meta={"path": str(path)})


def save_npz(recording: Recording, path) -> Path:
    """Write ``recording`` as ``.npz``: ``z``, ``fps``, ``units``, ``names``."""
    path = Path(path)
    np.savez(path, z=recording.z.detach().cpu().double().numpy(), fps=np.float64(recording.fps),
             units=np.str_(recording.units), names=np.array(list(recording.names), dtype=np.str_))
    return path


def save_npy(recording: Recording, path) -> Path:
    """Write only the ``(T, D)`` array (no rate, no names: pass ``fps`` when loading it back)."""
    path = Path(path)
    np.save(path, recording.z.detach().cpu().double().numpy())
    return path


def load_targets(path, *, units=None):
    """Target positions from a CSV: ``(targets (K, D) float64 metres, labels [K])``.

    One row per target; an optional header (``x,y``) and an optional first column of
    names (``name,x,y`` / ``cup,0.1,0.4``); ``# units: mm`` or ``units=`` converts to metres.
    """
    from .recording import metres_per_unit

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such targets file")
    meta, rows = _read_lines(path)
    if not rows:
        raise ModelError(f"{path}: the targets file is empty; give one row per target (x,y)")
    delimiter = _delimiter(rows[0][1])
    fields = [(number, _split(line, delimiter)) for number, line in rows]
    if not all(_is_number(f) for f in fields[0][1][1:]):
        fields = fields[1:]                                   # a header row
    elif not _is_number(fields[0][1][0]) and fields[0][1][0].lower() in ("name", "label", "target", "goal"):
        fields = fields[1:]
    if not fields:
        raise ModelError(f"{path}: the targets file has a header but no targets")
    named = not _is_number(fields[0][1][0])
    labels, values = [], []
    for number, row in fields:
        coords = row[1:] if named else row
        if len(coords) != len(fields[0][1]) - named or not coords or not all(_is_number(c) for c in coords):
            raise ModelError(f"{path}: line {number} is not a target row like the first one "
                             f"({len(fields[0][1]) - named} numbers{', after a name' if named else ''})")
        values.append([_number(c) for c in coords])
        labels.append(row[0] if named else f"goal {len(labels)}")
    targets = np.asarray(values, dtype=np.float64)
    if not np.isfinite(targets).all():
        raise ModelError(f"{path}: a target has a missing or non-finite coordinate; every target needs all of them")
    scale = metres_per_unit(units or meta.get("units", "m"), str(path))
    return targets * scale, labels


def save_targets(targets, path, labels=None) -> Path:
    """Write targets ``(K, D)`` (metres) as CSV with a ``name,x,y[,z]`` header."""
    path = Path(path)
    targets = np.asarray(targets, dtype=np.float64)
    labels = labels or [f"goal {k}" for k in range(len(targets))]
    header = ",".join(["name"] + list("xyz"[: targets.shape[1]]))
    lines = ["# units: m", header] + [",".join([label] + [f"{v:.9g}" for v in row]) for label, row in
                                     zip(labels, targets)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
