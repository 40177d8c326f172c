"""Policies behind the controller: the protocol, the ONNX policy and its target domain.

The ONNX file contract is :mod:`plant.model_format`. :class:`Policy` checks it at load time
and refuses a file that does not satisfy it with :class:`PolicyLoadError` naming the file
and what is wrong. Any object with the attributes of :class:`PolicyLike` (a damped least
squares or potential-field baseline, for instance) can run behind the same controller.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import onnxruntime as ort
from numpy.typing import ArrayLike

from plant import model_format as mf
from plant import ranker_format
from plant.controllers import DLSConfig
from plant.domain import ReachDomain, spec_vector
from plant.kinematics import angle_between
from plant.observation import ObservationParams, with_candidates
from plant.params import CONTROL_DT, JOINT_RATE_LIMIT, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION


class PolicyLoadError(ValueError):
    """A model file is missing, corrupt or does not satisfy the policy file contract."""


def open_onnx(path: Path, where: str, error: type[ValueError], *, intra_op_threads: int = 1
              ) -> tuple[bytes, ort.InferenceSession]:
    """The bytes of the ONNX file ``path`` and an onnxruntime CPU session of them (``intra_op_threads``
    threads, one inter-op, sequential, warnings off): the one loader of ffsm's ONNX files (the policy, the
    path ranker). A file that is missing, unreadable, empty or not a loadable model raises ``error`` with
    ``where`` (how messages name the file) and the reason."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{where}: not found") from None
    except OSError as exc:
        raise error(f"{where}: cannot be read ({exc.strerror or exc})") from None
    if not data:
        raise error(f"{where}: is empty")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_op_threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    try:
        session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own Fail / InvalidProtobuf / RuntimeException
        msg = str(exc).strip().splitlines()[0][:300] if str(exc).strip() else type(exc).__name__
        raise error(f"{where}: not a loadable ONNX model (truncated or corrupt?): {msg}") from None
    return data, session


@dataclass(frozen=True)
class TargetViolation:
    """Why one target lies outside a :class:`TargetDomain`."""

    row: int
    """The run (row of the batch) it belongs to."""
    fields: tuple[str, ...]
    """The request fields outside the domain, ``"target_position"`` before ``"target_direction"``."""
    sentence: str
    """What is wrong and by how much, one clause per field (no run prefix)."""

    @property
    def field(self) -> str:
        """The first field outside the domain (where an HTTP error points)."""
        return self.fields[0]


class TargetOutsideDomain(ValueError):
    """A target the policy was never trained for; ``field`` names the first field outside the domain."""

    def __init__(self, violations: Sequence[TargetViolation], num_runs: int = 1) -> None:
        if not violations:
            raise ValueError("TargetOutsideDomain: expected at least one violation")
        self.violations = tuple(violations)
        self.field = self.violations[0].field
        shown = [(f"run {v.row}: " if num_runs > 1 else "") + v.sentence for v in self.violations[:5]]
        more = len(self.violations) - len(shown)
        super().__init__("target outside the model's target domain: " + " | ".join(shown)
                         + (f" (and {more} more)" if more else ""))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _short(v: Sequence[float] | np.ndarray) -> str:
    """A vector as ``(0.5, 1.6, 1)``: each value to 4 significant digits."""
    return "(" + ", ".join(f"{float(x):.4g}" for x in v) + ")"


def _direction(spec: Mapping[str, Any]) -> tuple[float, float, float]:
    d = spec_vector(spec, "direction")
    if math.hypot(*d) < 1e-9:
        raise ValueError("target domain: 'direction' must be non-zero")
    return d


def _number(spec: Mapping[str, Any], key: str, default: float | None, high: float = math.inf,
            unit: str = "") -> float:
    value = spec.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= high:
        bound = "a non-negative number" if high == math.inf else f"in [0, {high:.6g}]{unit}"
        raise ValueError(f"target domain: {key!r} must be {bound}, got {value!r}")
    return float(value)


def _known_keys(spec: Mapping[str, Any], kind: str, keys: tuple[str, ...]) -> None:
    unknown = sorted(set(spec) - {"kind", *keys})
    if unknown:
        raise ValueError(f"target domain: unknown keys {unknown} for kind {kind!r} (expected {list(keys)})")


class TargetDomain(ABC):
    """Targets a policy was trained for (the JSON of ``ffsm.target_domain``): one of
    :class:`SingleTarget`, :class:`BoxTarget`, :class:`ReachTarget` or :class:`AnyTarget`, made by
    :meth:`from_json`.

    A kind supplies :meth:`errors` (how far a target is from the domain, in position and in
    angle), the tolerances those errors are compared with, and a sentence per violation; the
    checks below are shared.
    """

    kind: ClassVar[str]

    @staticmethod
    def from_json(value: str | Mapping[str, Any]) -> TargetDomain:
        """Parse and validate a target domain; raises ``ValueError`` saying what is wrong."""
        spec = json.loads(value) if isinstance(value, str) else value
        if not isinstance(spec, Mapping):
            raise ValueError(f"target domain: expected a JSON object, got {type(spec).__name__}")
        kinds: dict[str, Callable[[Mapping[str, Any]], TargetDomain]] = {
            "single": SingleTarget.parse, "box": BoxTarget.parse, "reach": ReachTarget.parse, "any": AnyTarget.parse}
        kind = spec.get("kind")
        if kind not in kinds:
            raise ValueError(f"target domain: kind must be one of {sorted(kinds)}, got {kind!r}")
        return kinds[kind](spec)

    @abstractmethod
    def to_json(self) -> dict[str, Any]:
        """The JSON object of ``ffsm.target_domain`` (what :meth:`from_json` reads back)."""

    @abstractmethod
    def errors(self, position: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(position_error (N,) m, angle_error (N,) rad)`` of targets ``(N, 3)`` and unit directions ``(N, 3)``."""

    @abstractmethod
    def tolerances(self) -> tuple[float, float]:
        """The largest position error (m) and angle error (rad) inside the domain."""

    @abstractmethod
    def position_sentence(self, error: float) -> str:
        """How a target point ``error`` m off is outside (follows the field name)."""

    @abstractmethod
    def angle_sentence(self, error: float) -> str:
        """How a direction ``error`` rad off is outside (follows the field name)."""

    @abstractmethod
    def nominal_target(self) -> tuple[np.ndarray, np.ndarray]:
        """A target inside the domain (used when the paper's is not)."""

    @abstractmethod
    def summary(self) -> str:
        """The domain in one short phrase (``ffsm models``' table)."""

    @cached_property
    def default_target(self) -> tuple[np.ndarray, np.ndarray]:
        """The paper's target, or the domain's nominal target when the paper's is outside it."""
        p, d = np.asarray(PAPER_TARGET_POSITION, float), _unit(np.asarray(PAPER_TARGET_DIRECTION, float))
        return (p, d) if self.contains(p, d)[0] else self.nominal_target()

    def violations(self, position: ArrayLike, direction: ArrayLike) -> tuple[np.ndarray, list[TargetViolation]]:
        """``(inside (N,), violations)``: which targets are inside, and why each outside one is not."""
        p, d = np.broadcast_arrays(np.atleast_2d(np.asarray(position, float)),
                                   _unit(np.atleast_2d(np.asarray(direction, float))))
        position_error, angle_error = self.errors(p, d)
        position_tolerance, angle_tolerance = self.tolerances()
        bad_p = position_error > position_tolerance
        bad_a = angle_error > angle_tolerance
        out = []
        for i in np.flatnonzero(bad_p | bad_a):
            fields, clauses = [], []
            if bad_p[i]:
                fields.append("target_position")
                clauses.append("target_position " + self.position_sentence(float(position_error[i])))
            if bad_a[i]:
                fields.append("target_direction")
                clauses.append("target_direction " + self.angle_sentence(float(angle_error[i])))
            out.append(TargetViolation(int(i), tuple(fields), "; ".join(clauses)))
        return ~(bad_p | bad_a), out

    def contains(self, position: ArrayLike, direction: ArrayLike) -> np.ndarray:
        """Boolean ``(N,)``: which targets lie inside the domain."""
        return self.violations(position, direction)[0]

    def check(self, position: ArrayLike, direction: ArrayLike) -> None:
        """Raise :class:`TargetOutsideDomain` for any target outside the domain."""
        inside, violations = self.violations(position, direction)
        if violations:
            raise TargetOutsideDomain(violations, inside.size)


@dataclass(frozen=True)
class SingleTarget(TargetDomain):
    """One target point and pointing direction (what the exporter writes), with tolerances."""

    kind: ClassVar[str] = "single"
    position: tuple[float, float, float]
    """The trained target point in I, m."""
    direction: tuple[float, float, float]
    """The trained pointing direction in I (any non-zero length)."""
    position_tolerance: float = 1e-3
    angle_tolerance: float = 1e-3

    @classmethod
    def parse(cls, spec: Mapping[str, Any]) -> SingleTarget:
        _known_keys(spec, cls.kind, ("position", "direction", "position_tolerance", "angle_tolerance"))
        return cls(spec_vector(spec, "position"), _direction(spec), _number(spec, "position_tolerance", 1e-3),
                   _number(spec, "angle_tolerance", 1e-3))

    def tolerances(self) -> tuple[float, float]:
        return self.position_tolerance, self.angle_tolerance

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "position": list(self.position), "direction": list(self.direction),
                "position_tolerance": self.position_tolerance, "angle_tolerance": self.angle_tolerance}

    @cached_property
    def _p0(self) -> np.ndarray:
        return np.asarray(self.position, float)

    @cached_property
    def _d0(self) -> np.ndarray:
        return _unit(np.asarray(self.direction, float))

    def errors(self, position: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.linalg.norm(position - self._p0, axis=-1), angle_between(direction, self._d0)

    def position_sentence(self, error: float) -> str:
        return (f"is {error:.4g} m from the one target position {list(self.position)} the model was trained for "
                f"(tolerance {self.position_tolerance} m)")

    def angle_sentence(self, error: float) -> str:
        return (f"is {error:.4g} rad from the trained target direction {self._d0.tolist()} "
                f"(tolerance {self.angle_tolerance} rad)")

    def summary(self) -> str:
        return f"one target: {_short(self.position)} m, pointing {_short(self._d0)}"

    def nominal_target(self) -> tuple[np.ndarray, np.ndarray]:
        return self._p0, self._d0


@dataclass(frozen=True)
class BoxTarget(TargetDomain):
    """Target points in an axis-aligned box, pointing within ``max_angle`` of ``direction``."""

    kind: ClassVar[str] = "box"
    position_low: tuple[float, float, float]
    """Lower corner of the box in I, m."""
    position_high: tuple[float, float, float]
    """Upper corner of the box in I, m."""
    direction: tuple[float, float, float]
    """The central pointing direction in I (any non-zero length)."""
    max_angle: float
    """Largest angle from ``direction``, rad, in [0, π]."""

    @classmethod
    def parse(cls, spec: Mapping[str, Any]) -> BoxTarget:
        _known_keys(spec, cls.kind, ("position_low", "position_high", "direction", "max_angle"))
        lo, hi = spec_vector(spec, "position_low"), spec_vector(spec, "position_high")
        if any(a > b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("target domain: position_low must not exceed position_high")
        return cls(lo, hi, _direction(spec), _number(spec, "max_angle", None, math.pi, " rad"))

    def tolerances(self) -> tuple[float, float]:
        return 0.0, self.max_angle  # errors() measures the distance outside the box

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "position_low": list(self.position_low), "position_high": list(self.position_high),
                "direction": list(self.direction), "max_angle": self.max_angle}

    @cached_property
    def _box(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.position_low, float), np.asarray(self.position_high, float)

    @cached_property
    def _d0(self) -> np.ndarray:
        return _unit(np.asarray(self.direction, float))

    def errors(self, position: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._box
        outside = np.maximum(lo - position, 0.0) + np.maximum(position - hi, 0.0)
        return np.linalg.norm(outside, axis=-1), angle_between(direction, self._d0)

    def position_sentence(self, error: float) -> str:
        return f"is {error:.4g} m outside the trained target box [{list(self.position_low)}, {list(self.position_high)}]"

    def angle_sentence(self, error: float) -> str:
        return f"is {error:.4g} rad from {self._d0.tolist()} (trained up to {self.max_angle} rad)"

    def summary(self) -> str:
        return (f"box {_short(self.position_low)} to {_short(self.position_high)} m, pointing within "
                f"{math.degrees(self.max_angle):.3g}° of {_short(self._d0)}")

    def nominal_target(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._box
        return 0.5 * (lo + hi), self._d0


@dataclass(frozen=True)
class ReachTarget(TargetDomain):
    """The reach domain of a goal-conditioned policy (:class:`plant.domain.ReachDomain`): targets whose
    wrist point lies within a share of the arm's reach, clear of the base, pointing any way."""

    kind: ClassVar[str] = "reach"
    domain: ReachDomain
    """The geometry (shared with the env's target sampling)."""

    @classmethod
    def parse(cls, spec: Mapping[str, Any]) -> ReachTarget:
        return cls(ReachDomain.from_json(spec))

    def to_json(self) -> dict[str, Any]:
        return self.domain.to_json()

    def tolerances(self) -> tuple[float, float]:
        return 0.0, math.pi  # errors() measures the distance outside; every direction is inside

    def errors(self, position: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        beyond, inside = self.domain.excess(position, direction)
        return np.maximum(beyond, inside), np.zeros(position.shape[0])

    def position_sentence(self, error: float) -> str:
        return f"(with its target_direction) is {error:.4g} m outside the model's domain: {self.domain.describe_edge()}"

    def angle_sentence(self, error: float) -> str:
        return ""

    def nominal_target(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(PAPER_TARGET_POSITION, float), _unit(np.asarray(PAPER_TARGET_DIRECTION, float))

    def summary(self) -> str:
        return (f"reach: wrist point within {100 * self.domain.max_share:.1f} % of the {self.domain.reach:g} m reach, "
                "any pointing")


@dataclass(frozen=True)
class AnyTarget(TargetDomain):
    """No restriction: for classical planners that work for any target."""

    kind: ClassVar[str] = "any"

    @classmethod
    def parse(cls, spec: Mapping[str, Any]) -> AnyTarget:
        _known_keys(spec, cls.kind, ())
        return cls()

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def tolerances(self) -> tuple[float, float]:
        return math.inf, math.inf

    def errors(self, position: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zero = np.zeros(position.shape[0])
        return zero, zero

    def position_sentence(self, error: float) -> str:
        return ""

    def angle_sentence(self, error: float) -> str:
        return ""

    def nominal_target(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(PAPER_TARGET_POSITION, float), _unit(np.asarray(PAPER_TARGET_DIRECTION, float))

    def summary(self) -> str:
        return "any target"




@runtime_checkable
class PolicyLike(Protocol):
    """What :class:`runtime.Controller` needs from a policy.

    ``infer`` maps a batch of observations of :func:`plant.observation.build_observation`
    ``(N, OBS_DIM)`` to proposed joint rates ``(N, 7)`` in rad/s; it must not keep state between
    calls (the controller may call it for any batch). The attributes describe it.
    """

    action_limit: float
    """Symmetric joint-rate limit of its outputs, rad/s."""
    dt: float
    """Control step it was designed for, s."""
    target_domain: TargetDomain
    """Targets it knows (:class:`AnyTarget` for a classical planner)."""
    model_id: str
    """Identifier of the exact policy (the ONNX file's sha256 for :class:`Policy`)."""
    version: str
    """Human-readable version."""
    observation_params: ObservationParams
    """What besides state and target defines the observation it reads (the ``dls_rates`` and
    ``potential`` features); the controller builds the observation with it."""

    def infer(self, observation: np.ndarray) -> np.ndarray: ...

    def describe(self) -> dict[str, Any]:
        """What a client may see (``GET /v1/model``): at least ``id``, ``version``, ``format_version``,
        ``observation_layout``, ``action_limit``, ``dt`` and ``target_domain`` (as JSON)."""
        ...


class Policy:
    """An ONNX policy file, checked against :mod:`plant.model_format` when it is loaded.

    The onnxruntime session is created once; :meth:`infer` is thread-safe (onnxruntime's
    ``run`` is; a single observation goes through the calling thread's own IO binding) and takes a single
    observation ``(OBS_DIM,)`` or a batch ``(N, OBS_DIM)``.
    """

    def __init__(self, path: str | Path, *, intra_op_threads: int = 1) -> None:
        self.path = Path(path)
        where = f"model file {str(self.path)!r}"
        data, self._session = open_onnx(self.path, where, PolicyLoadError, intra_op_threads=intra_op_threads)
        self.model_id = hashlib.sha256(data).hexdigest()
        self._threads = threading.local()
        """Each thread's IO binding for a single observation (:meth:`_run_one`)."""
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        self.metadata: dict[str, str] = meta
        self._check_metadata(where, meta)
        self.input_dim = self.observation_params.input_dim
        """Size of the graph's input: ``OBS_DIM``, plus the candidate block of a choosing policy."""
        self._check_io(where)
        self._out_names = [mf.OUTPUT_NAME]
        self.self_test()

    # -- load-time checks -------------------------------------------------------------------
    def _check_io(self, where: str) -> None:
        ins, outs = self._session.get_inputs(), self._session.get_outputs()
        if [i.name for i in ins] != [mf.INPUT_NAME]:
            raise PolicyLoadError(f"{where}: expected exactly one input named {mf.INPUT_NAME!r}, "
                                  f"got {[i.name for i in ins]}")
        if mf.OUTPUT_NAME not in [o.name for o in outs]:
            raise PolicyLoadError(f"{where}: expected an output named {mf.OUTPUT_NAME!r}, got {[o.name for o in outs]}")
        out = next(o for o in outs if o.name == mf.OUTPUT_NAME)
        for node, size in ((ins[0], self.input_dim), (out, mf.ACTION_DIM)):
            if node.type != "tensor(float)":
                raise PolicyLoadError(f"{where}: {node.name!r} must be float32 (tensor(float)), got {node.type}")
            shape = list(node.shape)
            if len(shape) != 2 or shape[1] != size:
                raise PolicyLoadError(f"{where}: {node.name!r} must have shape (batch, {size}), got {shape}")
        self._batch_dynamic = not isinstance(ins[0].shape[0], int)
        if not self._batch_dynamic and ins[0].shape[0] != 1:
            raise PolicyLoadError(f"{where}: input batch axis must be dynamic or 1, got {ins[0].shape[0]}")

    def _check_metadata(self, where: str, meta: dict[str, str]) -> None:
        if meta.get(ranker_format.KEY_KIND) == ranker_format.KIND:  # before the keys: it has none of a policy's
            raise PolicyLoadError(f"{where}: a path ranker ({ranker_format.KEY_KIND} {ranker_format.KIND!r}, the "
                                  "proposals' rating of dls-plan --plan-ranker), not a policy")
        version = meta.get(mf.KEY_FORMAT_VERSION, mf.FORMAT_VERSION)
        if version != mf.FORMAT_VERSION:  # before the keys: an older format lacks some
            raise PolicyLoadError(f"{where}: {mf.KEY_FORMAT_VERSION} is {version!r}, "
                                  f"this runtime reads format {mf.FORMAT_VERSION!r}")
        missing = [k for k in mf.REQUIRED_KEYS if k not in meta]
        if missing:
            raise PolicyLoadError(f"{where}: metadata_props lack {missing} (required: {list(mf.REQUIRED_KEYS)})")
        try:
            self.observation_params = ObservationParams.from_json(json.loads(meta[mf.KEY_OBSERVATION_PARAMS]))
        except ValueError as exc:  # json.JSONDecodeError is a ValueError too
            raise PolicyLoadError(f"{where}: {mf.KEY_OBSERVATION_PARAMS}: {exc}") from None
        try:
            layout = json.loads(meta[mf.KEY_OBSERVATION_LAYOUT])
        except json.JSONDecodeError as exc:
            raise PolicyLoadError(f"{where}: {mf.KEY_OBSERVATION_LAYOUT} is not JSON ({exc})") from None
        expected = json.loads(mf.layout_json(self.observation_params))
        if layout != expected:
            diff = next((f"block {i}: model {a!r}, runtime {b!r}" for i, (a, b) in enumerate(zip(layout, expected,
                         strict=False)) if a != b), f"model has {len(layout)} blocks, runtime {len(expected)}")
            raise PolicyLoadError(f"{where}: observation layout differs from this runtime's ({diff})")
        self.action_limit = self._positive_float(where, meta, mf.KEY_ACTION_LIMIT)
        self.dt = self._positive_float(where, meta, mf.KEY_DT)
        try:
            self.target_domain = TargetDomain.from_json(meta[mf.KEY_TARGET_DOMAIN])
        except (ValueError, TypeError) as exc:
            raise PolicyLoadError(f"{where}: {mf.KEY_TARGET_DOMAIN}: {exc}") from None
        self.version = meta.get(mf.KEY_MODEL_VERSION, "unversioned")
        self.git_commit = meta.get(mf.KEY_GIT_COMMIT)
        self.training_config = self._optional_json(where, meta, mf.KEY_TRAINING_CONFIG)
        self.evaluation = self._optional_json(where, meta, mf.KEY_EVALUATION)
        self.observation_layout = [tuple(row) for row in layout]

    @staticmethod
    def _positive_float(where: str, meta: dict[str, str], key: str) -> float:
        try:
            value = float(meta[key])
        except ValueError:
            raise PolicyLoadError(f"{where}: {key} must be a number, got {meta[key]!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise PolicyLoadError(f"{where}: {key} must be a positive finite number, got {meta[key]!r}")
        return value

    @staticmethod
    def _optional_json(where: str, meta: dict[str, str], key: str) -> Any:
        if key not in meta:
            return None
        try:
            return json.loads(meta[key])
        except json.JSONDecodeError as exc:
            raise PolicyLoadError(f"{where}: {key} is not JSON ({exc})") from None

    def self_test(self) -> None:
        """Run one inference on a neutral observation; raise :class:`PolicyLoadError` if it
        fails or returns the wrong shape (used at load time and by the service's readiness)."""
        try:
            out = self._run(np.zeros((1, self.input_dim), np.float32))
        except Exception as exc:
            raise PolicyLoadError(f"model file {str(self.path)!r}: self-test inference failed: {exc}") from None
        if out.shape != (1, mf.ACTION_DIM):
            raise PolicyLoadError(f"model file {str(self.path)!r}: self-test output has shape {out.shape}, "
                                  f"expected (1, {mf.ACTION_DIM})")
        if not np.all(np.isfinite(out)):
            raise PolicyLoadError(f"model file {str(self.path)!r}: self-test output is not finite: {out[0].tolist()}")
        if np.any(np.abs(out) > self.action_limit * (1 + 1e-5)):
            raise PolicyLoadError(f"model file {str(self.path)!r}: self-test output {out[0].tolist()} exceeds the "
                                  f"declared action limit {self.action_limit} rad/s (outputs must be scaled inside "
                                  "the graph)")

    # -- inference --------------------------------------------------------------------------
    def _run_one(self, obs: np.ndarray) -> np.ndarray:
        """One observation ``(1, OBS_DIM)``, float64 out, through this thread's IO binding: the observation
        cast into a float32 buffer bound as the input, the output written into another (onnxruntime's floor
        for a single run, a few µs below ``run``; the same numbers: the same cast, the same graph)."""
        slot = getattr(self._threads, "binding", None)
        if slot is None:
            inp, out = np.zeros((1, self.input_dim), np.float32), np.zeros((1, mf.ACTION_DIM), np.float32)
            binding = self._session.io_binding()
            binding.bind_input(mf.INPUT_NAME, "cpu", 0, np.float32, [1, self.input_dim], inp.ctypes.data)
            binding.bind_output(self._out_names[0], "cpu", 0, np.float32, [1, mf.ACTION_DIM], out.ctypes.data)
            slot = self._threads.binding = (inp, out, binding)
        inp, out, binding = slot
        np.copyto(inp, obs, casting="unsafe")  # what np.ascontiguousarray(obs, dtype=np.float32) does
        self._session.run_with_iobinding(binding)
        return out.astype(np.float64)

    def _run(self, obs32: np.ndarray) -> np.ndarray:
        if self._batch_dynamic or obs32.shape[0] == 1:
            return self._session.run(self._out_names, {mf.INPUT_NAME: obs32})[0]
        return np.concatenate([self._session.run(self._out_names, {mf.INPUT_NAME: row[None]})[0] for row in obs32])

    def infer(self, observation: np.ndarray) -> np.ndarray:
        """Proposed joint rates, rad/s: ``(7,)`` for an observation ``(OBS_DIM,)``, ``(N, 7)`` for
        ``(N, OBS_DIM)`` (float64 out; the model computes in float32). A choosing policy's graph gets
        each observation with its candidate block (:func:`plant.observation.with_candidates`)."""
        obs = np.asarray(observation)
        single = obs.ndim == 1
        obs2 = obs[None] if single else obs
        if obs2.ndim != 2 or obs2.shape[1] != mf.OBS_DIM:
            raise ValueError(f"observation: expected shape ({mf.OBS_DIM},) or (N, {mf.OBS_DIM}), got {obs.shape}")
        if self.observation_params.candidates:  # a choosing policy: its candidates' commands follow the observation
            obs2 = with_candidates(obs2, self.observation_params)
        if obs2.shape[0] == 1:
            out = self._run_one(obs2)
        else:
            out = self._run(np.ascontiguousarray(obs2, dtype=np.float32)).astype(np.float64)
        return out[0] if single else out

    def describe(self) -> dict[str, Any]:
        """The metadata a client may see (``GET /v1/model``)."""
        return {
            "id": self.model_id, "version": self.version, "path": str(self.path), "git_commit": self.git_commit,
            "format_version": self.metadata[mf.KEY_FORMAT_VERSION],
            "observation_layout": [list(r) for r in self.observation_layout],
            "action_limit": self.action_limit, "dt": self.dt, "target_domain": self.target_domain.to_json(),
            "observation_params": self.observation_params.to_json(),
            "training_config": self.training_config, "evaluation": self.evaluation,
        }


class RatePolicy(Protocol):
    """Observation ``(k, OBS_DIM)`` float, physical units -> joint rates ``(k, 7)`` rad/s."""

    def __call__(self, obs: np.ndarray) -> np.ndarray: ...


class BaselinePolicy:
    """A classical controller (a :class:`RatePolicy`) with the attributes of :class:`PolicyLike`, so
    that the runtime's ``Controller`` runs it exactly as it runs the ONNX policy (the validation's
    baselines; the service's ``dls-plan`` sessions, :class:`runtime.planner.DlsPlan`).

    Its observation is the plant's default but for the ``dls_rates`` feature, computed at the
    baseline's rate limit ``action_limit`` (what ``gjm-dls`` commands). ``target_domain``: the targets
    it takes (``None``: any); ``model_id``: what its results name it by (``None``: ``name``).
    """

    version = "baseline"

    def __init__(self, rate_policy: RatePolicy, name: str, action_limit: float = JOINT_RATE_LIMIT,
                 dt: float = CONTROL_DT, target_domain: TargetDomain | None = None, model_id: str | None = None) -> None:
        self.rate_policy = rate_policy
        self.model_id = name if model_id is None else model_id
        self.action_limit = float(action_limit)
        self.dt = float(dt)
        self.target_domain = TargetDomain.from_json({"kind": "any"}) if target_domain is None else target_domain
        self.observation_params = ObservationParams(dls=DLSConfig(qdot_max=self.action_limit))

    def infer(self, observation: np.ndarray) -> np.ndarray:
        """Joint rates ``(N, 7)`` rad/s of observations ``(N, OBS_DIM)`` (or ``(OBS_DIM,)``)."""
        return self.rate_policy(np.atleast_2d(observation))

    def follow(self, runs: np.ndarray) -> None:
        """The next inference's rows are these runs; passed on to a baseline that keeps a state per run
        (one with a ``follow`` method of its own: ``dls-lookahead``, ``dls-plan``), ignored by the others."""
        follow = getattr(self.rate_policy, "follow", None)
        if callable(follow):
            follow(runs)

    def describe(self) -> dict[str, Any]:
        """What a client may see of it (``GET /v1/model``): the keys of :meth:`runtime.Policy.describe`
        that apply; the format version and layout are those of the observation it reads."""
        return {"id": self.model_id, "version": self.version, "kind": "baseline", "path": None,
                "format_version": mf.FORMAT_VERSION, "observation_layout": [list(r) for r in mf.OBSERVATION_LAYOUT],
                "action_limit": self.action_limit, "dt": self.dt, "target_domain": self.target_domain.to_json(),
                "observation_params": self.observation_params.to_json()}
