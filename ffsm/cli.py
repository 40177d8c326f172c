"""The ``ffsm`` command. Each package adds its own subcommands (``<package>/cli.py``
with ``register(subparsers)``); heavy imports happen inside the handlers."""

from __future__ import annotations

import argparse
import importlib
import sys

# Packages whose cli module adds subcommands, in the order of the help text.
_COMMAND_MODULES = ("plant.cli", "training.cli", "validation.cli", "service.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ffsm", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        print(f"ffsm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
