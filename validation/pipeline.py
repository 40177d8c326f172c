"""What sits between a plant's measurement and its joint-rate command, for a batch of runs.

A closed-loop controller for the harness implements :class:`LoopController`: ``reset`` for a
batch of runs, then ``step`` with the measurements of the runs still going. Two
implementations:

* :class:`StackController` — estimator, rate policy, safety filter, in this process. The
  policy is anything with the rate-policy contract (``obs (k, OBS_DIM) -> rates (k, 7)``): the
  ONNX policy or a baseline of :mod:`validation.baselines`, so that all of them are judged
  behind the same estimator and safety filter. It uses the runtime's ``Controller`` when
  that is available (:func:`make_controller`), and otherwise the small stand-in
  estimator and safety filter of this module, which do what the runtime documents:
  pass measurements through, dead-reckon with the plant model over dropouts, clip the
  rates and project them onto the self-collision barrier.
* :class:`validation.http_client.HttpController` — the same, through the service's
  sessions API.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from plant.controllers import barrier_project
from plant.dynamics import PlantState, kinematics
from plant.observation import build_observation
from plant.params import DEFAULT_PARAMS, RobotParams


class RatePolicy(Protocol):
    """Observation ``(k, OBS_DIM)`` float, physical units -> joint rates ``(k, 7)`` rad/s."""

    def __call__(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass
class Measurement:
    """What a plant reports for the ``k`` active runs of one step (all in I)."""

    base_position: np.ndarray
    """``(k, 3)`` m."""
    base_quaternion_wxyz: np.ndarray
    """``(k, 4)``."""
    joint_angles: np.ndarray
    """``(k, 7)`` rad, with the measurement error already added."""
    valid: np.ndarray
    """``(k,)`` bool; False where the joint-angle measurement dropped out (its values are then
    meaningless and must not be used)."""


@dataclass
class StepOutput:
    """A controller's answer for the ``k`` active runs."""

    rates: np.ndarray
    """Joint-rate command to apply, ``(k, 7)`` rad/s."""
    intervened: np.ndarray
    """``(k,)`` bool: the safety filter changed the policy's command (beyond the rate clip)."""


class LoopController(Protocol):
    """A batch controller the harness drives; ``idx`` selects the active runs (0..n-1)."""

    name: str

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None: ...

    def step(self, idx: np.ndarray, measurement: Measurement) -> StepOutput: ...


@dataclass(frozen=True)
class SafetyConfig:
    """The safety filter between policy and plant."""

    qdot_max: float = 0.15
    """Every joint rate is clipped to ±qdot_max, rad/s."""
    barrier_gamma: float = 1.0
    """Decay rate γ of the barrier ``ḋ ≥ -γ (d - d_safe)``, 1/s."""
    d_safe: float = 0.12
    """Barrier distance, m (contact is at 0.1 m)."""
    dt: float = 0.03
    """Step length, s."""


class StackController:
    """Estimator + rate policy + safety filter for a batch of runs (in-process stand-in)."""

    def __init__(self, policy: RatePolicy, name: str, safety: SafetyConfig = SafetyConfig(),
                 params: RobotParams = DEFAULT_PARAMS) -> None:
        self.policy = policy
        self.name = name
        self.safety = safety
        self.params = params

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None:
        self.target_position = np.broadcast_to(np.asarray(target_position, float), (n, 3)).copy()
        td = np.broadcast_to(np.asarray(target_direction, float), (n, 3))
        self.target_direction = td / np.linalg.norm(td, axis=-1, keepdims=True)
        self.last_rates = np.zeros((n, 7))
        self._phi = np.zeros((n, 7))
        self._seen = np.zeros(n, dtype=bool)

    def estimate_state(self, idx: np.ndarray, m: Measurement) -> PlantState:
        """Pass measurements through; over a joint-angle dropout, predict the joints from the
        previous estimate and the last command (dead reckoning); the base is measured."""
        phi = m.joint_angles.copy()
        lost = ~m.valid & self._seen[idx]  # the very first measurement is always used
        phi[lost] = self._phi[idx][lost] + self.safety.dt * self.last_rates[idx][lost]
        self._phi[idx] = phi
        self._seen[idx] = True
        return PlantState(m.base_position, m.base_quaternion_wxyz, phi)

    def step(self, idx: np.ndarray, measurement: Measurement) -> StepOutput:
        est = self.estimate_state(idx, measurement)
        kin = kinematics(est, self.params)
        obs, _ = build_observation(est, kin, self.last_rates[idx], self.target_position[idx],
                                   self.target_direction[idx])
        raw = np.asarray(self.policy(obs), dtype=float).reshape(len(idx), 7)
        if not np.all(np.isfinite(raw)):
            raise ValueError(f"{self.name}: the policy returned non-finite joint rates")
        s = self.safety
        clipped = np.clip(raw, -s.qdot_max, s.qdot_max)
        safe, _, _ = barrier_project(clipped, kin, s.barrier_gamma, s.d_safe, s.dt)
        peak = np.max(np.abs(safe), axis=-1, keepdims=True)
        safe = safe * np.minimum(1.0, s.qdot_max / np.maximum(peak, 1e-12))
        intervened = np.any(np.abs(safe - clipped) > 1e-12, axis=-1)
        self.last_rates[idx] = safe
        return StepOutput(safe, intervened)


class OnnxRatePolicy:
    """The shipped ONNX policy (:mod:`plant.model_format`) as a rate policy, via onnxruntime."""

    def __init__(self, path: str | Path) -> None:
        import onnxruntime as ort

        from plant.model_format import INPUT_NAME, OUTPUT_NAME

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"policy model {path} not found (train one, or use --controller gjm-dls)")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.input_name, self.output_name = INPUT_NAME, OUTPUT_NAME

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(obs, dtype=np.float32)
        return self.session.run([self.output_name], {self.input_name: x})[0].astype(float)


CONTROLLERS = ("policy", "gjm-dls", "apf-greedy", "zero")
"""Names accepted by ``--controller`` (``zero`` commands no motion: a controller the
validation must reject, to show that it does)."""


class ZeroPolicy:
    """Commands zero rates: never reaches the target (the harness must report it ``stuck``)."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((np.atleast_2d(obs).shape[0], 7))

DEFAULT_MODEL = Path("models/policy.onnx")


def make_rate_policy(name: str, model: str | Path = DEFAULT_MODEL, qdot_max: float = 0.15, dt: float = 0.03,
                     apf_prediction: str = "linear") -> RatePolicy:
    """The rate policy called ``name`` (one of :data:`CONTROLLERS`)."""
    from validation.baselines import ApfConfig, ApfGreedy, GjmDls

    if name == "policy":
        return OnnxRatePolicy(model)
    if name == "gjm-dls":
        return GjmDls(qdot_max=qdot_max)
    if name == "apf-greedy":
        return ApfGreedy(ApfConfig(qdot_max=qdot_max, dt=dt, prediction=apf_prediction))
    if name == "zero":
        return ZeroPolicy()
    raise ValueError(f"controller: expected one of {CONTROLLERS}, got {name!r}")


class BaselinePolicy:
    """A rate policy dressed in the runtime's ``PolicyLike`` attributes, so that the runtime's
    ``Controller`` runs a baseline exactly as it runs the ONNX policy."""

    def __init__(self, rate_policy: RatePolicy, name: str, action_limit: float, dt: float) -> None:
        from runtime.policy import TargetDomain

        self.rate_policy = rate_policy
        self.action_limit = float(action_limit)
        self.dt = float(dt)
        self.target_domain = TargetDomain.from_json({"kind": "any"})
        self.model_id = name
        self.version = "baseline"

    def infer(self, observation: np.ndarray) -> np.ndarray:
        return self.rate_policy(np.atleast_2d(observation))


class RuntimeLoopController:
    """The runtime's ``Controller`` and ``ControlSession`` (estimator + policy + safety filter)
    as a :class:`LoopController`.

    One session holds all ``n`` runs; each step advances only the runs still going
    (``ControlSession.step(rows=...)``), so finished runs drop out of the batch.
    """

    def __init__(self, runtime_controller, name: str) -> None:  # noqa: ANN001 - runtime.Controller
        self.controller = runtime_controller
        self.name = name

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None:
        self.n = n
        self.target_position = np.asarray(target_position, float)
        self.target_direction = np.asarray(target_direction, float)
        self.session: Any = None  # runtime.ControlSession, created at the first measurement

    def step(self, idx: np.ndarray, measurement: Measurement) -> StepOutput:
        m = measurement
        if self.session is None:
            if idx.size != self.n:
                raise ValueError("the first step must measure every run")
            self.session = self.controller.session(
                PlantState(m.base_position.copy(), m.base_quaternion_wxyz.copy(), m.joint_angles.copy()),
                self.target_position, self.target_direction)
        res = self.session.step(joint_angles=m.joint_angles, joint_mask=m.valid, base_quaternion_wxyz=m.base_quaternion_wxyz,
                                base_position=m.base_position, rows=idx)
        rep = res.safety
        intervened = rep.collision_active | rep.joint_limited | rep.stopped | rep.non_finite | rep.backed_off
        return StepOutput(np.asarray(res.joint_rates), np.asarray(intervened))


STACKS = ("auto", "runtime", "standalone")
"""``--stack``: the runtime's controller, the stand-in of this module, or the runtime when it
can be imported."""


def runtime_available() -> bool:
    """True when the runtime package provides ``Controller`` (it is built alongside)."""
    try:
        import runtime

        return hasattr(runtime, "Controller")
    except ImportError:
        return False


def make_controller(name: str, model: str | Path = DEFAULT_MODEL, safety: SafetyConfig = SafetyConfig(),
                    apf_prediction: str = "linear", stack: str = "auto") -> LoopController:
    """The closed-loop controller: estimator + the named rate policy + safety filter.

    ``stack="runtime"`` runs it in the runtime's ``Controller`` (the deployed code path),
    ``"standalone"`` in :class:`StackController`, ``"auto"`` the runtime when available. The
    chosen stack is in the controller's ``stack`` attribute and in every report.
    """
    if stack not in STACKS:
        raise ValueError(f"stack: expected one of {STACKS}, got {stack!r}")
    use_runtime = stack == "runtime" or (stack == "auto" and runtime_available())
    if use_runtime:
        from runtime import Controller, Policy

        if name == "policy":
            path = Path(model)
            if not path.is_file():
                raise FileNotFoundError(f"policy model {path} not found (train one, or use --controller gjm-dls)")
            pol: Any = Policy(path)
        else:
            pol = BaselinePolicy(make_rate_policy(name, model, safety.qdot_max, safety.dt, apf_prediction),
                                 name, safety.qdot_max, safety.dt)
        ctrl: LoopController = RuntimeLoopController(Controller(pol), name)
    else:
        ctrl = StackController(make_rate_policy(name, model, safety.qdot_max, safety.dt, apf_prediction), name, safety)
    ctrl.stack = "runtime" if use_runtime else "standalone"  # type: ignore[attr-defined]
    return ctrl
