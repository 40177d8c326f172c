"""One control step: observation → policy → safety filter → command.

:class:`Controller` is stateless (:meth:`Controller.act`: a whole state in, a command out);
:meth:`Controller.session` returns a :class:`ControlSession` that keeps a
:class:`runtime.StateEstimator` between steps and remembers the commands it sent. Both are
batched: ``N`` runs go through numpy together (a single run ``(7,)`` works too and gives
results without the batch axis).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from plant.dynamics import PlantState, batched_state, kinematics
from plant.kinematics import ArmKinematicsB, arm_kinematics_B, check_array
from plant.observation import OBS_DIM, build_observation, observation_slices
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from plant.potential import SuccessCriterion
from runtime.config import RuntimeConfig
from runtime.estimator import Estimate, StateEstimator
from runtime.policy import PolicyLike
from runtime.safety import SafetyFilter, SafetyReport

_SLICES = observation_slices()


@dataclass(frozen=True)
class ControlResult:
    """The outcome of one control step (batch axis first unless the input was a single run)."""

    joint_rates: np.ndarray
    """The safe command to send, ``(N, 7)`` rad/s."""
    proposed: np.ndarray
    """The policy's raw output, ``(N, 7)`` rad/s."""
    safety: SafetyReport
    """What the safety filter did."""
    observation: np.ndarray
    """The observation the policy saw, ``(N, OBS_DIM)``."""
    state: PlantState
    """The state the step was computed for (the estimate in a session)."""
    d_et: np.ndarray
    """Distance from the tip to the target point, ``(N,)`` m."""
    a_et: np.ndarray
    """Angle between the pointing vector and the target direction, ``(N,)`` rad."""
    done: np.ndarray
    """Section 4.2's success criterion met (``d_et < 0.05`` m and ``a_et < 1°``), ``(N,)``."""
    model_id: str
    version: str
    estimate: Estimate | None = None
    """The estimator's output (sessions only)."""

    def row(self, i: int = 0) -> dict[str, Any]:
        """Run ``i`` as plain JSON-able values."""
        rates = self.joint_rates if self.joint_rates.ndim == 1 else self.joint_rates[i]
        return {
            "joint_rates": [float(v) for v in rates],
            "safety": self.safety.row(i),
            "d_et": float(np.atleast_1d(self.d_et)[i]), "a_et": float(np.atleast_1d(self.a_et)[i]),
            "done": bool(np.atleast_1d(self.done)[i]), "model_id": self.model_id, "model_version": self.version,
        }


_INIT_FIELDS: dict[type, tuple[str, ...]] = {}


def _squeeze(obj: Any) -> Any:
    """Drop the batch axis (of size 1) from every array of a (nested) frozen dataclass; the
    estimate's B-frame kinematics (``Estimate.arm``) stay batched ``(1, ...)``."""
    if isinstance(obj, np.ndarray):
        return obj[0]
    if isinstance(obj, ArmKinematicsB) or not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        return obj
    cls = type(obj)
    names = _INIT_FIELDS.get(cls)
    if names is None:
        names = _INIT_FIELDS[cls] = tuple(f.name for f in dataclasses.fields(cls) if f.init)
    return cls(*[_squeeze(getattr(obj, name)) for name in names])  # fields in __init__ order


class Controller:
    """Runs a policy (anything with :class:`runtime.PolicyLike`'s attributes) behind the safety filter."""

    def __init__(self, policy: PolicyLike, config: RuntimeConfig = RuntimeConfig(),
                 params: RobotParams = DEFAULT_PARAMS, success_distance: float = 0.05,
                 success_angle: float = float(np.deg2rad(1.0))) -> None:
        missing = [a for a in ("infer", "action_limit", "dt", "target_domain", "model_id", "version")
                   if not hasattr(policy, a)]
        if missing:
            raise TypeError(f"policy: lacks {missing} of the PolicyLike protocol")
        if config.control_dt is not None and abs(float(policy.dt) - config.control_dt) > 1e-9:
            raise ValueError(f"policy {policy.model_id}: its dt is {policy.dt} s, the system runs at "
                             f"control_dt = {config.control_dt} s")
        self.policy = policy
        self.config = config
        self.params = params
        self.dt = float(policy.dt)
        self.safety = SafetyFilter(float(policy.action_limit), self.dt, config, params)
        self.success_distance = success_distance
        self.success_angle = success_angle

    # -- targets ---------------------------------------------------------------------------
    def resolve_target(self, target_position: object, target_direction: object, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Targets ``(N, 3)`` and unit directions ``(N, 3)``: given, or the domain's default;
        refused with :class:`runtime.TargetOutsideDomain` when outside the model's domain."""
        dp, dd = self.policy.target_domain.default_target
        tp = dp if target_position is None else check_array("target_position", target_position, (3,))
        td = dd if target_direction is None else check_array("target_direction", target_direction, (3,))
        norm = np.linalg.norm(td, axis=-1, keepdims=True)
        if np.any(norm < 1e-9):
            raise ValueError("target_direction: expected a non-zero vector")
        tp = np.broadcast_to(tp, (n, 3)) if np.ndim(tp) == 1 else tp
        td = np.broadcast_to(td / norm, (n, 3)) if np.ndim(td) == 1 else td / norm
        if tp.shape != (n, 3) or td.shape != (n, 3):
            raise ValueError(f"target_position / target_direction: expected (3,) or ({n}, 3), got {tp.shape}, {td.shape}")
        if self.config.check_target_domain:
            self.policy.target_domain.check(tp, td)
        return tp, td

    # -- one step ----------------------------------------------------------------------------
    def act(self, state: PlantState, last_action: object = None, target_position: object = None,
            target_direction: object = None, base_linear_velocity: object = None,
            base_angular_velocity: object = None) -> ControlResult:
        """Stateless: the command for ``state`` (the true or measured state, single or batched).

        ``last_action`` ``(N, 7)`` rad/s is the command being applied (zero if omitted); the base
        velocities of the observation are derived from it by the model (Eq. 12) unless
        ``base_linear_velocity`` / ``base_angular_velocity`` ``(N, 3)`` are given.
        """
        st, single = batched_state(state)
        n = st.joint_angles.shape[0]
        last = self._rates("last_action", last_action, n)
        tp, td = self.resolve_target(target_position, target_direction, n)
        arm = arm_kinematics_B(st.joint_angles, self.params)
        result = self.control(st, arm, last, tp, td, base_linear_velocity, base_angular_velocity)
        return _squeeze(result) if single else result

    def control(self, state: PlantState, arm: ArmKinematicsB, last_action: np.ndarray, target_position: np.ndarray,
                target_direction: np.ndarray, base_linear_velocity: object = None, base_angular_velocity: object = None,
                estimate: Estimate | None = None) -> ControlResult:
        """The step on already-checked batched inputs (``arm``: B-frame kinematics of ``state``)."""
        n = state.joint_angles.shape[0]
        kin = kinematics(state, self.params, arm)
        obs, der = build_observation(state, kin, last_action, target_position, target_direction)
        for name, value in (("base_linear_velocity", base_linear_velocity),
                            ("base_angular_velocity", base_angular_velocity)):
            if value is not None:
                obs[:, _SLICES[name]] = np.broadcast_to(check_array(name, value, (3,)), (n, 3))
        proposed = np.asarray(self.policy.infer(obs), dtype=float)
        if proposed.shape != (n, N_JOINTS):
            raise RuntimeError(f"policy {self.policy.model_id}: returned shape {proposed.shape}, expected ({n}, 7)")
        command, report = self.safety.filter_batch(proposed, state.joint_angles, arm)
        done = SuccessCriterion(self.success_distance, self.success_angle).met(der["d_et"], der["a_et"])
        return ControlResult(command, proposed, report, obs, state, der["d_et"], der["a_et"], done,
                             str(self.policy.model_id), str(self.policy.version), estimate)

    @staticmethod
    def _rates(name: str, value: object, n: int) -> np.ndarray:
        if value is None:
            return np.zeros((n, N_JOINTS))
        arr = check_array(name, value, (N_JOINTS,))
        if arr.shape not in ((N_JOINTS,), (n, N_JOINTS)):
            raise ValueError(f"{name}: expected shape (7,) or ({n}, 7), got {arr.shape}")
        return np.broadcast_to(arr, (n, N_JOINTS))

    def session(self, initial_state: PlantState, target_position: object = None, target_direction: object = None,
                initial_rates: object = None) -> ControlSession:
        """A stateful session from ``initial_state`` (single or batched) toward a target."""
        return ControlSession(self, initial_state, target_position, target_direction, initial_rates)


class ControlSession:
    """Keeps the estimator between steps. Each :meth:`step` is one control instant: the first
    at the initial state, each later one ``dt`` after the previous, the arm having run the
    command returned last."""

    def __init__(self, controller: Controller, initial_state: PlantState, target_position: object = None,
                 target_direction: object = None, initial_rates: object = None) -> None:
        self.controller = controller
        st, self.single = batched_state(initial_state)
        self.num_runs = st.joint_angles.shape[0]
        self.target_position, self.target_direction = controller.resolve_target(
            target_position, target_direction, self.num_runs)
        self.estimator = StateEstimator(st, controller.dt, controller.config, controller.params)
        self.last_command = controller._rates("initial_rates", initial_rates, self.num_runs).copy()
        self.steps = 0
        """Number of :meth:`step` calls."""
        self.run_steps = np.zeros(self.num_runs, dtype=np.int64)
        """Steps taken by each run."""

    def step(self, joint_angles: ArrayLike | None = None, joint_mask: ArrayLike | None = None,
             base_quaternion_wxyz: ArrayLike | None = None, base_position: ArrayLike | None = None,
             base_linear_velocity: ArrayLike | None = None, base_angular_velocity: ArrayLike | None = None,
             rows: ArrayLike | None = None) -> ControlResult:
        """The command for this instant from a (possibly partial) measurement; every argument
        may be ``None`` (a lost measurement: the estimator predicts). ``rows`` (run indices or a
        boolean mask): step only these runs — finished Monte Carlo runs drop out of the batch —
        with every array argument and the result for ``len(rows)`` runs."""
        for name, value in (("base_linear_velocity", base_linear_velocity),
                            ("base_angular_velocity", base_angular_velocity)):
            if value is not None:  # checked before the estimator moves on
                check_array(name, value, (3,))
        idx = self.estimator.row_indices(rows)
        last = self.last_command if idx is None else self.last_command[idx]
        first = (self.run_steps if idx is None else self.run_steps[idx]) == 0
        rates = np.where(first[:, None], 0.0, last)  # the first step is the initial instant itself
        est = self.estimator.update(rates, joint_angles, joint_mask, base_quaternion_wxyz, base_position, rows=idx)
        tp = self.target_position if idx is None else self.target_position[idx]
        td = self.target_direction if idx is None else self.target_direction[idx]
        result = self.controller.control(est.state, est.arm, last, tp, td, base_linear_velocity,
                                         base_angular_velocity, est)
        command = self.last_command.copy()
        if idx is None:
            command[:] = result.joint_rates
            self.run_steps += 1
        else:
            command[idx] = result.joint_rates
            self.run_steps[idx] += 1
        self.last_command = command
        self.steps += 1
        return _squeeze(result) if self.single else result


__all__ = ["Controller", "ControlSession", "ControlResult", "OBS_DIM"]
