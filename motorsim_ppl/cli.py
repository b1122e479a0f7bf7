"""The ``motorsim`` command.

Each subcommand lives in its own module under ``motorsim_ppl.experiments`` and
exposes ``add_parser(subparsers)`` returning a parser whose ``func`` default
runs it and returns an exit code. ``motorsim --help`` lists them. A subcommand
may set ``model_error_exit`` (``recognize``: 2, bad input); a ``ModelError`` or
``InferenceError`` is otherwise exit 1, always one line on stderr.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .errors import InferenceError, ModelError

SUBCOMMANDS = ("demo", "compare", "reproduce", "sweep", "recognize", "live", "fit")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="motorsim", description="Motor simulation via coupled internal models "
                                     "and sequential Monte Carlo (Dindo, Zambuto & Pezzulo 2011).")
    parser.add_argument("--version", action="version", version=f"motorsim-ppl {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"motorsim_ppl.experiments.{name}")
        except ModuleNotFoundError as error:
            if error.name != f"motorsim_ppl.experiments.{name}":
                raise
            continue
        module.add_parser(subparsers)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ModelError, InferenceError) as error:
        message = " ".join(str(error).split())   # one line, whatever the message holds
        print(f"motorsim {args.command}: error: {message}", file=sys.stderr)
        return getattr(args, "model_error_exit", 1)


if __name__ == "__main__":
    sys.exit(main())
