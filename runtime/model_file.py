"""Which ONNX policy file a command uses: the one resolution order of every ``ffsm`` command and the service.

1. an explicit file: the command's ``--model`` flag, else the ``FFSM_MODEL_PATH`` environment variable
   (an empty value counts as unset); a missing explicit file is an error naming the path and where it came from.
   The value may also be the name of a shipped policy (:data:`SHIPPED_MODELS`: ``any-target``,
   ``paper-target``), which names that file of the package (a file called so is ``./paper-target``);
2. else ``models/policy.onnx`` in the working folder, if it is a file (a repository checkout, or a model the user
   put there);
3. else the shipped model, package data of the distribution (``ffsm.models``: ``policy.onnx`` and its card
   ``policy.md``). In a source tree that is not installed, the same file is ``models/policy.onnx`` beside the
   packages.

:func:`resolve_model` returns a :class:`ModelFile` (path, the rule that chose it, sha256); ``describe()`` is the
line every command prints.
"""

from __future__ import annotations

import hashlib
import os
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from runtime.policy import PolicyLoadError

ENV_VAR = "FFSM_MODEL_PATH"
"""The environment variable that names the model explicitly (below a command's ``--model``)."""
WORKING_FOLDER_MODEL = Path("models") / "policy.onnx"
"""Rule 2: this path relative to the working folder."""
PACKAGE = "ffsm.models"
"""Rule 3: the package whose data is the shipped model."""
MODEL_NAME = "policy.onnx"
"""The shipped model's file name inside :data:`PACKAGE` (its card is ``policy.md``)."""

CARD_NAME = "policy.md"
"""The shipped models' card, beside them in :data:`PACKAGE`."""

SHIPPED_MODELS = {"any-target": MODEL_NAME, "paper-target": "policy_paper_target.onnx"}
"""The shipped policies by name, as ``--model`` and ``FFSM_MODEL_PATH`` take them: ``any-target``, the
default (every target of its reach domain), and ``paper-target`` (the paper's target alone; the card's
"For the paper's target alone"). Each is package data of :data:`PACKAGE`."""

RULES = ("explicit", "working folder", "packaged")
"""The values of :attr:`ModelFile.rule`, in resolution order."""


@dataclass(frozen=True)
class ModelFile:
    """A resolved model file."""

    path: Path
    """Absolute path of the ONNX file."""
    rule: str
    """Which rule chose it: one of :data:`RULES`."""
    origin: str
    """Where it came from, in words: ``--model``, ``FFSM_MODEL_PATH``, ``./models/policy.onnx``, ``package ffsm.models``
    (``--model paper-target, package ffsm.models`` for a shipped policy named explicitly)."""
    sha256: str
    """sha256 of the file's bytes, 64 hex digits."""

    @property
    def sha256_prefix(self) -> str:
        """The first 12 hex digits of :attr:`sha256` (what the commands print)."""
        return self.sha256[:12]

    def describe(self) -> str:
        """``model <path> (sha256 <12 hex>, <rule>: <origin>)``: the line each command prints first."""
        return f"model {self.path} (sha256 {self.sha256_prefix}, {self.rule}: {self.origin})"

    def to_json(self) -> dict[str, str]:
        """For reports: path, rule, origin and the full sha256."""
        return {"path": str(self.path), "rule": self.rule, "origin": self.origin, "sha256": self.sha256}


def packaged_model(name: str = MODEL_NAME) -> Path:
    """The path of the shipped policy file ``name`` (default: the default model, ``policy.onnx``): package
    data of :data:`PACKAGE`, or, in a source tree that is not installed, ``models/<name>`` beside the
    packages (:class:`~runtime.policy.PolicyLoadError` if neither exists)."""
    path = packaged_file(name)
    if path is None:
        raise PolicyLoadError(f"the shipped model ({PACKAGE}/{name}) is not installed and {_source_tree(name)} does "
                              f"not exist; pass --model PATH or set {ENV_VAR}")
    return path


def packaged_file(name: str) -> Path | None:
    """The path of the shipped file ``name`` (``policy.onnx``, ``path_ranker.onnx``): package data of
    :data:`PACKAGE`, or, in a source tree that is not installed, ``models/<name>`` beside the packages;
    ``None`` if neither exists."""
    try:
        from importlib.resources import files

        resource = files(PACKAGE) / name
        path = Path(str(resource))
        if resource.is_file() and path.is_file():
            return path.resolve()
    except ModuleNotFoundError:  # ffsm is not installed with its package data (a source tree, the service image)
        pass
    source_tree = _source_tree(name)
    return source_tree if source_tree.is_file() else None


def _source_tree(name: str) -> Path:
    """Where the shipped file ``name`` lies in a source tree: ``models/<name>`` beside the packages."""
    return Path(__file__).resolve().parents[1] / WORKING_FOLDER_MODEL.parent / name


def sha256_of(path: Path) -> str:
    """sha256 of the file's bytes, 64 hex digits."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def regular_sha256(path: Path, name: str) -> str:
    """sha256 of ``path``, which must be a regular file: opened without blocking (a named pipe with no
    writer would hang a plain ``open``) and checked on the open descriptor, so that nothing can swap it
    between the check and the read. ``PolicyLoadError`` (``name`` is how messages call it) otherwise."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise PolicyLoadError(f"{name}: not found") from None
    except OSError as exc:
        raise PolicyLoadError(f"{name}: cannot be read: {exc.strerror or exc}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = next((what for test, what in _KINDS if test(mode)), "of another kind")
        raise PolicyLoadError(f"{name}: not a file ({kind}; expected a regular file)")
    with os.fdopen(fd, "rb") as f:
        h = hashlib.sha256()
        try:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        except OSError as exc:
            raise PolicyLoadError(f"{name}: cannot be read: {exc.strerror or exc}") from None
    return h.hexdigest()


def resolve_model(explicit: str | os.PathLike[str] | None = None, *, origin: str = "--model",
                  environ: Mapping[str, str] | None = None, cwd: str | os.PathLike[str] | None = None) -> ModelFile:
    """The model file by the one resolution order (module docstring).

    ``explicit`` is the command's ``--model`` value (``None`` or ``""``: not given), ``origin`` names where it came
    from in messages; the name of a shipped policy (:data:`SHIPPED_MODELS`) names that file of the package.
    ``environ`` (default ``os.environ``) supplies ``FFSM_MODEL_PATH``, ``cwd`` (default the
    working folder) the folder of rule 2. Raises :class:`~runtime.policy.PolicyLoadError` when the explicit
    file is missing, not a regular file (a directory, a named pipe: refused at once, never opened for
    reading) or unreadable, and when ``./models/policy.onnx`` exists but is not a regular file, naming the
    path and its origin.
    """
    env = os.environ if environ is None else environ
    base = Path.cwd() if cwd is None else Path(cwd)
    given: tuple[str, str] | None = None
    if explicit is not None and str(explicit) != "":
        given = str(explicit), origin
    elif env.get(ENV_VAR, ""):
        given = env[ENV_VAR], ENV_VAR
    if given is not None:
        value, where = given
        if value in SHIPPED_MODELS:  # the raw value: "./paper-target" is a file of that name
            shipped = packaged_model(SHIPPED_MODELS[value])
            return ModelFile(shipped, "explicit", f"{where} {value}, package {PACKAGE}", sha256_of(shipped))
        full = (base / Path(value).expanduser()).resolve()
        return ModelFile(full, "explicit", where, regular_sha256(full, f"model file {value!r} (from {where})"))
    local = base / WORKING_FOLDER_MODEL
    if os.path.lexists(local):  # there but not a regular file: refused, never passed over for the shipped model
        full = local.resolve()
        origin = f"./{WORKING_FOLDER_MODEL.as_posix()}"
        return ModelFile(full, "working folder", origin, regular_sha256(full, f"model file {origin} (working folder)"))
    shipped = packaged_model()
    return ModelFile(shipped, "packaged", f"package {PACKAGE}", sha256_of(shipped))
