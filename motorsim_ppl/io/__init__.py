"""Real trajectories in and out: CSV, NumPy and C3D motion capture as ``Recording``s.

>>> import motorsim_ppl as msp
>>> rec = msp.io.load("examples/data/reach.csv", fps=25)          # doctest: +SKIP
>>> rec.z.shape, rec.fps, rec.names                                  # doctest: +SKIP
(torch.Size([38, 2]), 25.0, ['hand_x', 'hand_y'])
>>> msp.exact(net).run(rec.observations())                           # doctest: +SKIP

``load(path, markers=, fps=, units=, columns=)`` picks the reader by suffix
(``.csv``/``.tsv``/``.txt``, ``.npy``, ``.npz``, ``.c3d``), keeps the chosen
markers (``"hand"`` keeps ``hand_x``, ``hand_y``, ...) and columns, converts to
metres (``units`` overrides what the file says; C3D defaults to its
``POINT:UNITS``, the others to metres) and resamples to ``fps`` (linear
interpolation; gaps stay ``NaN``). Missing values -- a dropped marker, an empty
CSV field -- are ``NaN`` in exactly their frames, which every engine treats as
missing per coordinate. Bad files raise ``msp.ModelError`` naming the file, the
line or column, and the fix. ``save`` writes any of the formats back.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import ModelError
from .c3d import load_c3d, save_c3d
from .recording import Recording, resample
from .tables import load_csv, load_numpy, load_targets, save_csv, save_npy, save_npz, save_targets

READERS = {".csv": load_csv, ".tsv": load_csv, ".txt": load_csv, ".npy": load_numpy, ".npz": load_numpy,
           ".c3d": load_c3d}
WRITERS = {".csv": save_csv, ".npz": save_npz, ".npy": save_npy, ".c3d": save_c3d}


def load(path, *, markers=None, fps=None, units=None, columns=None, source_fps=None) -> Recording:
    """Read a recording; see the module docstring.

    Parameters
    ----------
    markers : marker name or names to keep (their coordinates, in the file's order).
    fps : the frame rate wanted (the model's, e.g. 25); ``None`` keeps the file's.
    units : the unit the file's numbers are in (``"mm"``, ``"cm"``, ``"m"``, ...), overriding the file.
    columns : coordinate names or indices to keep, after ``markers``.
    source_fps : the rate the file was recorded at, for files that do not say (a CSV without a time
        column, a ``.npy``).

    Shapes: ``Recording.z`` ``(T, D)`` float64, metres.
    """
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise ModelError(f"{path}: unknown recording format {path.suffix!r}; use one of {sorted(READERS)}")
    if not path.is_file():
        raise ModelError(f"{path}: no such file")
    return reader(path, markers=markers, fps=fps, units=units, columns=columns, source_fps=source_fps)


def save(recording: Recording, path) -> Path:
    """Write ``recording`` in the format its suffix names (``.csv``, ``.npz``, ``.npy``, ``.c3d``)."""
    path = Path(path)
    writer = WRITERS.get(path.suffix.lower())
    if writer is None:
        raise ModelError(f"{path}: cannot write format {path.suffix!r}; use one of {sorted(WRITERS)}")
    return writer(recording, path)


__all__ = ["Recording", "load", "load_c3d", "load_csv", "load_numpy", "load_targets", "resample", "save", "save_c3d",
           "save_csv", "save_npy", "save_npz", "save_targets"]
