"""The ``ffsm`` command: motion planning for a free-floating space manipulator.

Each package adds its own subcommands (``<package>/cli.py`` with ``register(subparsers)``);
heavy imports happen inside the handlers. A bad argument or a fault of the user found while
running (an unreachable service, an unreadable file) is one line on stderr and exit status 2,
never a traceback (the checks live in :mod:`ffsm.args`).
"""

from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from ffsm.args import CommandError, Parser, print_error

# Packages whose cli module adds subcommands, in the order of the help text.
_COMMAND_MODULES = ("plant.cli", "training.cli", "validation.cli", "runtime.cli", "service.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="ffsm", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _argument_of(args: argparse.Namespace, filename: object) -> str:
    """``"--out: "`` where ``filename`` is the path given to ``--out`` or lies below it, else ``""``."""
    path = Path(str(filename))
    for dest, value in vars(args).items():
        for given in value if isinstance(value, list) else [value]:
            if isinstance(given, str) and given and (path == Path(given) or Path(given) in path.parents):
                return f"{dest}: " if dest == "runs" else f"--{dest.replace('_', '-')}: "
    return ""


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = " ".join(c for c in (args.command, getattr(args, "fmu_command", None)) if c)
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        return print_error(command, str(exc))
    except ValueError as exc:  # the project's "bad input" error: it names the value and what was expected
        return print_error(command, str(exc))
    except OSError as exc:
        if exc.filename is not None:  # a file or folder the user named cannot be read or written
            return print_error(command, f"{_argument_of(args, exc.filename)}{exc.filename}: {exc.strerror or exc}")
        if isinstance(exc, FileNotFoundError):  # raised by ffsm with a message naming the file
            return print_error(command, str(exc))
        raise


if __name__ == "__main__":
    raise SystemExit(main())
