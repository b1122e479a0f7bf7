"""The compiled kernels' cache (``inference/jit/caching.py``): keyed by the package's sources, not one file's.

Power: without ``caching.install`` the edited callee's cached caller returns the old value (``[1.5, 1.5]``).
"""
from __future__ import annotations

import subprocess
import sys

import pytest

pytest.importorskip("numba")


KERNEL = '''
from numba import njit
VALUE = {value}


@njit(cache=True)
def leaf():
    return VALUE
'''
CALLER = '''
from numba import njit
from . import leaf


@njit(cache=True)
def caller():
    return leaf.leaf() + 0.5
'''


def test_an_edit_of_a_called_module_alone_recompiles_its_cached_callers(tmp_path):
    """numba stamps a cached function with its own file only; ``caching`` adds its directory's sources, so a
    cached caller cannot keep the machine code of an edited callee (``caching.watch``, as for this package)."""
    package = tmp_path / "kernels"
    package.mkdir()
    (package / "__init__.py").write_text("from motorsim_ppl.inference.jit import caching\n"
                                         "caching.watch(__path__[0])\n")
    (package / "caller.py").write_text(CALLER)
    script = "from kernels import caller; print(caller.caller())"
    seen = []
    for value in (1.0, 2.0):
        (package / "leaf.py").write_text(KERNEL.format(value=value))
        run = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                             check=True)
        seen.append(float(run.stdout))
    assert any(path.suffix == ".nbi" for path in (package / "__pycache__").iterdir())   # it did cache
    assert seen == [1.5, 2.5], seen


def test_the_generated_module_is_named_by_the_package_sources_too(monkeypatch):
    from motorsim_ppl.inference.jit import caching, codegen

    name = codegen.module_name("source")
    assert codegen.module_name("source") == name != codegen.module_name("other source")
    monkeypatch.setitem(caching.WATCHED, caching.PACKAGE, "the digest of an edited package")
    assert codegen.module_name("source") != name
