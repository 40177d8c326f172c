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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import onnxruntime as ort

from plant import model_format as mf
from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION


class PolicyLoadError(ValueError):
    """A model file is missing, corrupt or does not satisfy the policy file contract."""


class TargetOutsideDomain(ValueError):
    """A target the policy was never trained for."""


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@dataclass(frozen=True)
class TargetDomain:
    """Targets a policy was trained for (the JSON of ``ffsm.target_domain``).

    ``kind="single"``: one point and direction, with tolerances; ``kind="box"``: points in an
    axis-aligned box, pointing within ``max_angle`` of ``direction``; ``kind="any"``: no
    restriction (for classical baselines that work for any target).
    """

    kind: str
    spec: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, value: str | dict[str, Any]) -> TargetDomain:
        """Parse and validate a target domain; raises ``ValueError`` saying what is wrong."""
        spec = json.loads(value) if isinstance(value, str) else dict(value)
        if not isinstance(spec, dict):
            raise ValueError(f"target domain: expected a JSON object, got {type(spec).__name__}")
        kind = spec.get("kind")
        need = {"single": {"position": 3, "direction": 3}, "box": {"position_low": 3, "position_high": 3,
                                                                     "direction": 3}, "any": {}}
        if kind not in need:
            raise ValueError(f"target domain: kind must be one of {sorted(need)}, got {kind!r}")
        for key, size in need[kind].items():
            arr = np.asarray(spec.get(key, []), dtype=float)
            if arr.shape != (size,) or not np.all(np.isfinite(arr)):
                raise ValueError(f"target domain: {key!r} must be {size} finite numbers, got {spec.get(key)!r}")
        if "direction" in need[kind] and np.linalg.norm(spec["direction"]) < 1e-9:
            raise ValueError("target domain: 'direction' must be non-zero")
        if kind == "single":
            for key, default in (("position_tolerance", 1e-3), ("angle_tolerance", 1e-3)):
                spec.setdefault(key, default)
                if not (isinstance(spec[key], int | float) and spec[key] >= 0):
                    raise ValueError(f"target domain: {key!r} must be a non-negative number")
        if kind == "box":
            if np.any(np.asarray(spec["position_low"]) > np.asarray(spec["position_high"])):
                raise ValueError("target domain: position_low must not exceed position_high")
            if not (isinstance(spec.get("max_angle"), int | float) and 0 <= spec["max_angle"] <= math.pi):
                raise ValueError(f"target domain: 'max_angle' must be in [0, π] rad, got {spec.get('max_angle')!r}")
        return cls(kind, spec)

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: v for k, v in self.spec.items() if k != "kind"}}

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: derived arrays, computed once
        spec = self.spec
        put(self, "_d0", _unit(np.asarray(spec["direction"], float)) if "direction" in spec else None)
        put(self, "_p0", np.asarray(spec["position"], float) if "position" in spec else None)
        put(self, "_lo", np.asarray(spec["position_low"], float) if "position_low" in spec else None)
        put(self, "_hi", np.asarray(spec["position_high"], float) if "position_high" in spec else None)
        put(self, "_default", None)

    @property
    def default_target(self) -> tuple[np.ndarray, np.ndarray]:
        """The paper's target, or the domain's nominal target when the paper's is outside it."""
        if self._default is not None:  # type: ignore[attr-defined]
            return self._default  # type: ignore[attr-defined, no-any-return]
        p, d = np.asarray(PAPER_TARGET_POSITION, float), _unit(np.asarray(PAPER_TARGET_DIRECTION, float))
        if not self.contains(p, d)[0]:
            if self.kind == "single":
                p, d = self._p0, self._d0  # type: ignore[attr-defined]
            else:
                p, d = 0.5 * (self._lo + self._hi), self._d0  # type: ignore[attr-defined]
        object.__setattr__(self, "_default", (p, d))
        return p, d

    def violations(self, position: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, list[str]]:
        """``(inside (N,), reasons)``: which targets are inside, and a sentence per outside one."""
        p = np.atleast_2d(np.asarray(position, float))
        d = _unit(np.atleast_2d(np.asarray(direction, float)))
        n = max(p.shape[0], d.shape[0])
        if self.kind == "any":
            return np.ones(n, bool), []
        d0: np.ndarray = self._d0  # type: ignore[attr-defined]
        angle = np.arccos(np.clip(d @ d0, -1.0, 1.0))
        if self.kind == "single":
            p0: np.ndarray = self._p0  # type: ignore[attr-defined]
            measure_p = np.linalg.norm(p - p0, axis=-1)
            ok_p = measure_p <= self.spec["position_tolerance"]
            ok_a = angle <= self.spec["angle_tolerance"]
        else:
            lo, hi = self._lo, self._hi  # type: ignore[attr-defined]
            ok_p = np.all((p >= lo) & (p <= hi), axis=-1)
            ok_a = angle <= self.spec["max_angle"]
            measure_p = np.linalg.norm(np.maximum(lo - p, 0) + np.maximum(p - hi, 0), axis=-1)
        ok = np.broadcast_to(ok_p & ok_a, (n,))
        if ok.all():
            return ok, []
        if self.kind == "single":
            why_p = f"is {{:.4g}} m from the one target position {p0.tolist()} the model was trained for " \
                    f"(tolerance {self.spec['position_tolerance']} m)"
            why_a = f"is {{:.4g}} rad from the trained target direction {d0.tolist()} " \
                    f"(tolerance {self.spec['angle_tolerance']} rad)"
        else:
            why_p = f"is {{:.4g}} m outside the trained target box [{lo.tolist()}, {hi.tolist()}]"
            why_a = f"is {{:.4g}} rad from {d0.tolist()} (trained up to {self.spec['max_angle']} rad)"
        ok_p, ok_a = np.broadcast_to(ok_p, (n,)), np.broadcast_to(ok_a, (n,))
        measure_p, angle = np.broadcast_to(measure_p, (n,)), np.broadcast_to(angle, (n,))
        reasons = []
        for i in np.flatnonzero(~ok):
            parts = []
            if not ok_p[i]:
                parts.append("target_position " + why_p.format(measure_p[i]))
            if not ok_a[i]:
                parts.append("target_direction " + why_a.format(angle[i]))
            prefix = f"run {i}: " if n > 1 else ""
            reasons.append(prefix + "; ".join(parts))
        return ok, reasons

    def contains(self, position: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Boolean ``(N,)``: which targets lie inside the domain."""
        return self.violations(position, direction)[0]

    def check(self, position: np.ndarray, direction: np.ndarray) -> None:
        """Raise :class:`TargetOutsideDomain` for any target outside the domain."""
        _, reasons = self.violations(position, direction)
        if reasons:
            raise TargetOutsideDomain("target outside the model's target domain: " + " | ".join(reasons[:5])
                                      + (f" (and {len(reasons) - 5} more)" if len(reasons) > 5 else ""))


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
    """Targets it knows (``TargetDomain("any")`` for a classical planner)."""
    model_id: str
    """Identifier of the exact policy (the ONNX file's sha256 for :class:`Policy`)."""
    version: str
    """Human-readable version."""

    def infer(self, observation: np.ndarray) -> np.ndarray: ...


class Policy:
    """An ONNX policy file, checked against :mod:`plant.model_format` when it is loaded.

    The onnxruntime session is created once; :meth:`infer` is thread-safe (onnxruntime's
    ``run`` is) and takes a single observation ``(OBS_DIM,)`` or a batch ``(N, OBS_DIM)``.
    """

    def __init__(self, path: str | Path, *, intra_op_threads: int = 1) -> None:
        self.path = Path(path)
        where = f"model file {str(self.path)!r}"
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            raise PolicyLoadError(f"{where}: not found") from None
        except OSError as exc:
            raise PolicyLoadError(f"{where}: cannot be read ({exc.strerror or exc})") from None
        if not data:
            raise PolicyLoadError(f"{where}: is empty")
        self.model_id = hashlib.sha256(data).hexdigest()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(data, sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail / InvalidProtobuf / RuntimeException
            msg = str(exc).strip().splitlines()[0][:300] if str(exc).strip() else type(exc).__name__
            raise PolicyLoadError(f"{where}: not a loadable ONNX model (truncated or corrupt?): {msg}") from None
        self._check_io(where)
        meta = dict(self._session.get_modelmeta().custom_metadata_map)
        self.metadata: dict[str, str] = meta
        self._check_metadata(where, meta)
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
        for node, size in ((ins[0], mf.OBS_DIM), (out, mf.ACTION_DIM)):
            if node.type != "tensor(float)":
                raise PolicyLoadError(f"{where}: {node.name!r} must be float32 (tensor(float)), got {node.type}")
            shape = list(node.shape)
            if len(shape) != 2 or shape[1] != size:
                raise PolicyLoadError(f"{where}: {node.name!r} must have shape (batch, {size}), got {shape}")
        self._batch_dynamic = not isinstance(ins[0].shape[0], int)
        if not self._batch_dynamic and ins[0].shape[0] != 1:
            raise PolicyLoadError(f"{where}: input batch axis must be dynamic or 1, got {ins[0].shape[0]}")

    def _check_metadata(self, where: str, meta: dict[str, str]) -> None:
        missing = [k for k in mf.REQUIRED_KEYS if k not in meta]
        if missing:
            raise PolicyLoadError(f"{where}: metadata_props lack {missing} (required: {list(mf.REQUIRED_KEYS)})")
        if meta[mf.KEY_FORMAT_VERSION] != mf.FORMAT_VERSION:
            raise PolicyLoadError(f"{where}: {mf.KEY_FORMAT_VERSION} is {meta[mf.KEY_FORMAT_VERSION]!r}, "
                                  f"this runtime reads format {mf.FORMAT_VERSION!r}")
        try:
            layout = json.loads(meta[mf.KEY_OBSERVATION_LAYOUT])
        except json.JSONDecodeError as exc:
            raise PolicyLoadError(f"{where}: {mf.KEY_OBSERVATION_LAYOUT} is not JSON ({exc})") from None
        expected = json.loads(mf.layout_json())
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
            out = self._run(np.zeros((1, mf.OBS_DIM), np.float32))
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
    def _run(self, obs32: np.ndarray) -> np.ndarray:
        if self._batch_dynamic or obs32.shape[0] == 1:
            return self._session.run(self._out_names, {mf.INPUT_NAME: obs32})[0]
        return np.concatenate([self._session.run(self._out_names, {mf.INPUT_NAME: row[None]})[0] for row in obs32])

    def infer(self, observation: np.ndarray) -> np.ndarray:
        """Proposed joint rates, rad/s: ``(7,)`` for an observation ``(OBS_DIM,)``, ``(N, 7)`` for
        ``(N, OBS_DIM)`` (float64 out; the model computes in float32)."""
        obs = np.asarray(observation)
        single = obs.ndim == 1
        obs2 = obs[None] if single else obs
        if obs2.ndim != 2 or obs2.shape[1] != mf.OBS_DIM:
            raise ValueError(f"observation: expected shape ({mf.OBS_DIM},) or (N, {mf.OBS_DIM}), got {obs.shape}")
        out = self._run(np.ascontiguousarray(obs2, dtype=np.float32)).astype(np.float64)
        return out[0] if single else out

    def describe(self) -> dict[str, Any]:
        """The metadata a client may see (``GET /v1/model``)."""
        return {
            "id": self.model_id, "version": self.version, "path": str(self.path), "git_commit": self.git_commit,
            "format_version": self.metadata[mf.KEY_FORMAT_VERSION],
            "observation_layout": [list(r) for r in self.observation_layout],
            "action_limit": self.action_limit, "dt": self.dt, "target_domain": self.target_domain.to_json(),
            "training_config": self.training_config, "evaluation": self.evaluation,
        }
