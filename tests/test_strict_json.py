"""Every JSON file the ``motorsim`` command writes is strict RFC 8259 JSON: no NaN, no Infinity.

Python's json module writes ``NaN`` by default, which jq and browsers reject; the experiments write through
``experiments/jsonio.py`` instead. This test runs each subcommand with tiny arguments and parses every ``*.json``
it wrote with a parser that refuses the non-standard constants.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from motorsim_ppl.cli import main
from motorsim_ppl.experiments import jsonio

DATA = Path(__file__).resolve().parent.parent / "examples" / "data"

COMMANDS = {
    "demo": ["demo", "--particles", "60", "--frames", "14", "--targets", "3", "--seed", "1"],
    "demo-switch": ["demo", "--particles", "60", "--targets", "2", "--switch", "--proposal", "bootstrap"],
    "demo-intentions": ["demo", "--intentions", "--particles", "64", "--frames", "20"],
    "compare": ["compare", "--model", "hmm", "--frames", "12", "--particles", "10,40", "--seeds", "2",
                "--missing", "0.3"],   # missing frames give NaN per-frame errors: they must become null
    "compare-reaching": ["compare", "--particles", "20", "--seeds", "1", "--frames", "12"],
    "compare-smooth": ["compare", "--model", "hmm", "--particles", "20", "--seeds", "1", "--frames", "12", "--smooth"],
    "sweep": ["sweep", "--conditions", "simple/no-switch", "--particles", "30", "--seeds", "0", "--clips", "1",
              "--thresholds", "0.7", "--workers", "0"],
    "reproduce": ["reproduce", "--quick", "--clips", "2", "--particles", "100", "--workers", "0", "--seed", "3"],
    "recognize": ["recognize", str(DATA / "reach.csv"), "--targets", str(DATA / "targets.csv")],
}


def strict(text: str):
    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    return json.loads(text, parse_constant=refuse)


def test_the_strict_parser_refuses_nan_and_the_writer_never_writes_it():
    with pytest.raises(ValueError, match="NaN"):
        strict(json.dumps({"a": float("nan")}))
    assert strict(jsonio.dumps({"a": float("nan"), "b": [float("-inf"), 1.5]})) == {"a": None, "b": [None, 1.5]}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_json_the_cli_writes_is_strict(name, tmp_path):
    assert main([*COMMANDS[name], "--out", str(tmp_path)]) in (0, 3)   # recognize: 3 = undecided
    written = sorted(tmp_path.rglob("*.json"))
    assert written, f"motorsim {name} wrote no JSON"
    for path in written:
        strict(path.read_text())
