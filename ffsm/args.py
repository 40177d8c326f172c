"""The one home of the ``ffsm`` command's argument checks (stdlib only: the service image has it).

Every subcommand's ``cli.py`` types its arguments with these ``type=`` functions, so that a bad
value is refused before anything runs, with one line that names the argument and says what was
expected (``ffsm evaluate: error: argument --episodes: expected a positive integer, got '0'``).
:class:`Parser` prints argparse's errors as that one line; :class:`CommandError` is what a
handler raises for a fault of the user found while running (an unreachable URL, a corrupt
file), which :func:`ffsm.cli.main` prints the same way, with exit status 2.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import urllib.parse
from pathlib import Path
from typing import NoReturn

USAGE_ERROR = 2
"""Exit status of a refused argument or a user's fault found while running (argparse's own)."""

MODEL_HELP = ("ONNX policy file, or the name of a shipped policy: any-target, paper-target (default FFSM_MODEL_PATH, "
              "else ./models/policy.onnx if present, else the shipped any-target model)")
"""The help of every command's ``--model`` (``evaluate``, ``validate``, ``serve``, ...); the names are those of
:data:`runtime.model_file.SHIPPED_MODELS`, spelt here so that building a parser imports no runtime."""


class CommandError(Exception):
    """A fault of the user found while a command runs; the message names the argument and what
    was expected. :func:`ffsm.cli.main` prints it as one line and exits with status 2."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr (no usage block), exit status 2.

    Subparsers made by ``add_subparsers`` are of this class too (argparse's default)."""

    def error(self, message: str) -> NoReturn:
        self.exit(USAGE_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _number(text: str, kind: type, what: str) -> float:
    try:
        value = kind(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: episodes, runs, steps)."""
    value = int(_number(text, int, "a positive integer"))
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds, counts that may be zero)."""
    value = int(_number(text, int, "an integer >= 0"))
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """A finite number (no NaN, no inf)."""
    return _number(text, float, "a finite number")


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text, float, "a finite number > 0")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def positive_float_or_inf(text: str) -> float:
    """A finite number > 0, or ``inf`` (a limit that may be switched off)."""
    if text.strip().lower() in ("inf", "infinity"):
        return math.inf
    return positive_float(text)


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text, float, "a finite number >= 0")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def turn_deg(text: str) -> float:
    """An angle a body may turn, degrees, in (0, 180]."""
    value = _number(text, float, "an angle in (0, 180] degrees")
    if not 0.0 < value <= 180.0:
        raise argparse.ArgumentTypeError(f"expected an angle in (0, 180] degrees, got {text!r}")
    return value


def probability(text: str) -> float:
    """A number in [0, 1]."""
    value = _number(text, float, "a probability in [0, 1]")
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}")
    return value


def share(text: str) -> float:
    """A fraction in (0, 1] (a share of the arm's reach)."""
    value = _number(text, float, "a share in (0, 1]")
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a share in (0, 1], got {text!r}")
    return value


def time_window(text: str) -> tuple[float, float]:
    """``START:DURATION`` in seconds, ``START > 0``, ``DURATION > 0`` (a sensor outage)."""
    expected = f"expected START:DURATION in seconds, both > 0 (e.g. 20:30), got {text!r}"
    parts = text.split(":")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(expected)
    try:
        start, duration = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(expected) from None
    if not (math.isfinite(start) and math.isfinite(duration) and start > 0 and duration > 0):
        raise argparse.ArgumentTypeError(expected)
    return start, duration


def port(text: str) -> int:
    """A TCP port, 1..65535."""
    value = int(_number(text, int, "a TCP port in 1..65535"))
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port in 1..65535, got {text!r}")
    return value


def http_url(text: str) -> str:
    """An ``http://`` or ``https://`` URL with a host (and a port in 1..65535 if it has one)."""
    expected = f"expected an http:// or https:// URL such as http://127.0.0.1:8000, got {text!r}"
    parts = urllib.parse.urlsplit(text)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise argparse.ArgumentTypeError(expected)
    try:
        given_port = parts.port
    except ValueError:
        raise argparse.ArgumentTypeError(f"{expected} (its port is not in 1..65535)") from None
    if given_port == 0:
        raise argparse.ArgumentTypeError(f"{expected} (its port is not in 1..65535)")
    return text


def readable_file(text: str) -> str:
    """An existing file that can be opened for reading."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"expected an existing file, {text!r} does not exist")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"expected a file, {text!r} is not one (a folder?)")
    try:
        with path.open("rb") as f:
            f.read(1)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"expected a readable file, cannot read {text!r}: {exc.strerror}") from None
    return text


def existing_folder(text: str) -> str:
    """An existing folder that can be listed."""
    path = Path(text)
    if not path.is_dir():
        what = "does not exist" if not path.exists() else "is not a folder"
        raise argparse.ArgumentTypeError(f"expected an existing folder, {text!r} {what}")
    if not os.access(path, os.R_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"expected a readable folder, cannot read {text!r}")
    return text


def _check_creatable(path: Path, text: str, what: str) -> None:
    """``path`` does not exist: its first existing ancestor must be a folder we may write into."""
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise argparse.ArgumentTypeError(f"expected {what}, {text!r} cannot be created: {str(ancestor)!r} is a file, "
                                         "not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"expected {what}, {text!r} cannot be created: {str(ancestor)!r} is not "
                                         "writable")


def writable_file(text: str) -> str:
    """An output file: an existing writable file, or a path whose folders can be created."""
    path = Path(text)
    what = "an output file that can be written"
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"expected {what}, {text!r} is a folder")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise argparse.ArgumentTypeError(f"expected {what}, {text!r} is not writable")
        return text
    _check_creatable(path, text, what)
    return text


def writable_folder(text: str) -> str:
    """An output folder: an existing writable folder, or a path that can be created as one."""
    path = Path(text)
    what = "an output folder that can be written"
    if path.exists():
        if not path.is_dir():
            raise argparse.ArgumentTypeError(f"expected {what}, {text!r} is a file")
        if not os.access(path, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"expected {what}, {text!r} is not writable")
        return text
    _check_creatable(path, text, what)
    return text


def naming(flag: str, given: object, message: str) -> str:
    """``message`` prefixed with ``flag`` where the value came from that flag (``given`` is not
    ``None``) and the message does not already name it; else ``message`` as it is."""
    return f"{flag}: {message}" if given is not None and flag not in message else message


def print_error(command: str, message: str) -> int:
    """Print ``ffsm <command>: error: <message>`` as one line on stderr; returns exit status 2."""
    one_line = " ".join(message.split())
    print(f"ffsm {command}: error: {one_line}", file=sys.stderr)
    return USAGE_ERROR
