"""Every guide in docs/guides runs: its ```python blocks are executed in order, as one script per guide."""
from __future__ import annotations

import re
import sys
import types
from pathlib import Path

import pytest

GUIDES = Path(__file__).resolve().parent.parent / "docs" / "guides"


def code_of(path: Path) -> str:
    return "\n".join(re.findall(r"```python\n(.*?)```", path.read_text(), re.S))


def test_every_extension_point_has_a_guide():
    assert {p.stem for p in GUIDES.glob("*.md")} >= {"proposal", "pyro_guide", "novelty", "layer", "cpd_family",
                                                    "exact_engine"}


@pytest.mark.parametrize("guide", sorted(p.stem for p in GUIDES.glob("*.md")))
def test_guide_example_runs(guide, capsys):
    code = code_of(GUIDES / f"{guide}.md")
    assert code.strip(), f"docs/guides/{guide}.md has no python example"
    module = types.ModuleType(f"guide_{guide}")   # dataclasses look their class's module up in sys.modules
    sys.modules[module.__name__] = module
    try:
        exec(compile(code, f"docs/guides/{guide}.md", "exec"), module.__dict__)
    finally:
        del sys.modules[module.__name__]
