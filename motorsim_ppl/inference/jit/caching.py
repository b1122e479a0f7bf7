"""numba's on-disk cache keyed by the source of every compiled-kernel module, not only the function's own file.

numba stamps a cached function with the hash of the file it is defined in. A kernel's machine code
also holds every ``@njit`` function it calls (``bootstrap.finish_stream`` holds ``common.normalise``),
so after an edit of ``common.py`` alone the cached ``bootstrap.py`` and generated functions would
still run the old ``normalise``. ``install`` puts a locator in front of numba's own ones: for a
function defined in a watched directory (this package; ``codegen.py``'s generated modules, which
call into it), it is numba's usual locator with the stamp ``(file hash, digest)``, the digest hashing
every ``.py`` file of the directory (this package's for a generated module), so an edit anywhere in
the package recompiles every kernel that may hold it. ``codegen`` folds the same digest into its
generated modules' names (two checkouts then never overwrite each other's). Importing this module
imports numba (the jit modules import it first, before their kernels are declared).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

from numba.core import caching

IMPL = getattr(caching, "CacheImpl", None) or caching._CacheImpl   # (``_CacheImpl`` in older numba)

WATCHED: dict[str, str] = {}   # directory (resolved) -> digest of its .py files, at the time it was watched
PACKAGE = str(Path(__file__).resolve().parent)


def directory_digest(directory: Path) -> str:
    """The sha256 of the ``.py`` files directly in ``directory`` (names and contents, in name order)."""
    digest = hashlib.sha256()
    for path in sorted(Path(directory).glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def watch(directory) -> str:
    """Stamp the cache of every function defined in ``directory`` with its sources' digest; returns it."""
    key = str(Path(directory).resolve())
    if key not in WATCHED:
        WATCHED[key] = directory_digest(Path(key))
    return WATCHED[key]


def sources_digest() -> str:
    """The digest of this package's sources (what a generated module's functions also hold)."""
    return WATCHED[PACKAGE]


def digest_of(py_file: str) -> str | None:
    """The digest a function defined in ``py_file`` is stamped with: its watched directory's, this package's for
    a generated module (``motorsim_ppl_jit_*.py``), ``None`` for any other file (numba's own stamp)."""
    directory = str(Path(py_file).resolve().parent)
    if directory in WATCHED:
        return WATCHED[directory]
    return sources_digest() if Path(py_file).name.startswith("motorsim_ppl_jit_") else None


class SourcesLocator(caching._CacheLocator):
    """numba's own locator for the function (the first that accepts it), with the watched sources in its stamp."""

    def __init__(self, inner):
        self.inner = inner
        self._py_file = inner._py_file   # (read by numba's cache for its messages)

    def ensure_cache_path(self):
        self.inner.ensure_cache_path()

    def get_cache_path(self):
        return self.inner.get_cache_path()

    def get_source_stamp(self):
        return self.inner.get_source_stamp(), digest_of(self._py_file)

    def get_disambiguator(self):
        return self.inner.get_disambiguator()

    @classmethod
    def from_function(cls, py_func, py_file):
        if digest_of(py_file) is None:
            return None
        for other in IMPL._locator_classes:
            if other is not cls:
                inner = other.from_function(py_func, py_file)
                if inner is not None:
                    return cls(inner)
        return None


def install() -> None:
    """Put ``SourcesLocator`` first among numba's locators (once) and watch this package."""
    watch(PACKAGE)
    if IMPL._locator_classes[0] is not SourcesLocator:
        IMPL._locator_classes.insert(0, SourcesLocator)


install()

__all__ = ["SourcesLocator", "digest_of", "directory_digest", "install", "sources_digest", "watch"]
