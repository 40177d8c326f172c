"""One control step: observation → policy → safety filter → command.

:class:`Controller` is stateless (:meth:`Controller.act`: a whole state in, a command out);
:meth:`Controller.session` returns a :class:`ControlSession` that keeps a
:class:`runtime.StateEstimator` between steps and remembers the commands it sent. Both are
batched: ``N`` runs go through numpy together (a single run ``(7,)`` works too and gives
results without the batch axis).

A step is two compiled calls around the policy: before it, :func:`plant.kernels.estimate_and_observe`
(a session: the estimator update, the kinematics and the observation of the estimate) or
:func:`plant.kernels.kinematics_and_observe` (stateless); after it, :func:`plant.kernels.safety_filter`.
What the caller passes is checked at the boundary, as strictly as ever (the same ``ValueError`` naming
the argument); what the runtime made itself (its estimator state, commands, targets) goes to the kernels
as it is. A single run's result is built without the batch axis from the kernels' outputs directly.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from plant import kernels
from plant.dynamics import PlantState, batched_state
from plant.kinematics import check_array
from plant.observation import OBS_DIM
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from plant.potential import DEFAULT_SUCCESS, SuccessCriterion
from runtime.config import RuntimeConfig
from runtime.estimator import CameraMeasurement, Estimate, StateEstimator, _check_sensors
from runtime.policy import PolicyLike, TargetOutsideDomain, TargetViolation
from runtime.records import maker
from runtime.safety import SafetyFilter, SafetyReport, at_run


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
    """The controller's success criterion met (by default Section 4.2's: ``d_et < 0.05`` m and
    ``a_et < 1°``), ``(N,)``."""
    model_id: str
    version: str
    estimate: Estimate | None = None
    """The estimator's output (sessions only)."""

    def row(self, i: int = 0) -> dict[str, Any]:
        """Run ``i`` as plain JSON-able values."""
        rates = self.joint_rates if self.joint_rates.ndim == 1 else self.joint_rates[i]
        return {
            "joint_rates": rates.tolist(),
            "safety": self.safety.row(i),
            "d_et": float(at_run(self.d_et, i)), "a_et": float(at_run(self.a_et, i)),
            "done": bool(at_run(self.done, i)), "model_id": self.model_id, "model_version": self.version,
        }


_new_result, _new_state = maker(ControlResult), maker(PlantState)


@dataclass(frozen=True)
class RunValues:
    """An optional value per run: ``values`` ``(N, width)``, meaningful where ``given`` ``(N,)`` is set."""

    values: np.ndarray
    given: np.ndarray
    count: int = -1
    """How many runs have a value (counted from ``given`` when not passed)."""

    def __post_init__(self) -> None:
        if self.count < 0:
            object.__setattr__(self, "count", int(np.count_nonzero(self.given)))

    @property
    def all_given(self) -> bool:
        return self.count == self.given.shape[0]

    @property
    def any_given(self) -> bool:
        return self.count > 0

    @classmethod
    def parse(cls, name: str, value: object, n: int, width: int) -> RunValues:
        """From ``None`` (no run has one), ``(width,)`` (every run the same), ``(N, width)``, or a
        sequence of ``N`` rows each ``(width,)`` or ``None`` (that run has none); checked finite."""
        if value is None:
            return cls.absent(n, width)
        given, count = np.ones(n, bool), n
        if isinstance(value, list | tuple) and any(row is None for row in value):
            if len(value) != n:
                raise ValueError(f"{name}: expected {n} rows (each ({width},) or None), got {len(value)}")
            given = np.array([row is not None for row in value])
            count = int(given.sum())
            value = [np.zeros(width) if row is None else row for row in value]
        arr = check_array(name, value, (width,))
        if arr.shape not in ((width,), (n, width)):
            raise ValueError(f"{name}: expected shape ({width},) or ({n}, {width}), got {arr.shape}")
        return cls(np.broadcast_to(arr, (n, width)), given, count)

    @classmethod
    def absent(cls, n: int, width: int) -> RunValues:
        """No run has a value."""
        return cls(np.zeros((n, width)), np.zeros(n, bool), 0)

    def or_else(self, default: np.ndarray) -> np.ndarray:
        """``(N, width)``: the given values, ``default`` ``(N, width)`` elsewhere."""
        if self.all_given:
            return self.values
        return default if not self.any_given else np.where(self.given[:, None], self.values, default)


def _velocity_rows(name: str, value: object, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A measured base velocity argument (as :meth:`RunValues.parse` takes it) as the observation kernels take
    it: ``(values (1 or N, 3), given (N,))`` (the model's velocity where a run has none)."""
    if value is None:
        return _NO_VELOCITY, _NO_RUN if n == 1 else np.zeros(n, dtype=bool)
    v = RunValues.parse(name, value, n, 3)
    return kernels.rows(v.values, (n,), (3,)), v.given


_NO_VELOCITY = np.zeros((1, 3))
"""Stands in for measured base velocities that no run has (never read)."""
_NO_RUN = np.zeros(1, dtype=bool)
"""A single run without a measured base velocity (the kernels only read it)."""


class Controller:
    """Runs a policy (anything with :class:`runtime.PolicyLike`'s attributes) behind the safety filter."""

    def __init__(self, policy: PolicyLike, config: RuntimeConfig = RuntimeConfig(),
                 params: RobotParams = DEFAULT_PARAMS, success: SuccessCriterion = DEFAULT_SUCCESS) -> None:
        missing = [a for a in ("infer", "action_limit", "dt", "target_domain", "model_id", "version",
                               "observation_params") if not hasattr(policy, a)]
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
        self.success = success
        """What ``ControlResult.done`` reports."""
        self._packed = kernels.packed_params(params)
        self._features = np.array(policy.observation_params.kernel_params, dtype=float)
        """The observation's feature parameters as the kernels take them."""
        self._default_target: tuple[np.ndarray, np.ndarray] | None = None
        tp, td, inside, _ = self.resolve_targets(None, None, 1)
        if inside.all():  # the domain's default target, resolved and checked once: (1, 3) each, kernel-ready
            self._default_target = (kernels.rows(tp, (1,), (3,)), kernels.rows(td, (1,), (3,)))

    # -- targets ---------------------------------------------------------------------------
    def resolve_targets(self, target_position: object, target_direction: object, n: int
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[TargetViolation]]:
        """``(targets (N, 3), unit directions (N, 3), inside (N,), violations)``.

        Each argument is ``None`` (the domain's default target for every run), ``(3,)``,
        ``(N, 3)``, or a sequence of ``N`` rows each ``(3,)`` or ``None`` (the default for that
        run). ``inside`` says which runs' targets lie in the model's target domain (all of them
        when ``RuntimeConfig.check_target_domain`` is off) and ``violations`` why each other one
        does not. A malformed or zero direction raises ``ValueError``.
        """
        if target_position is None and target_direction is None and self._default_target is not None:
            tp, td = self._default_target
            return np.repeat(tp, n, axis=0), np.repeat(td, n, axis=0), np.ones(n, bool), []
        dp, dd = self.policy.target_domain.default_target
        tp = RunValues.parse("target_position", target_position, n, 3).or_else(np.broadcast_to(dp, (n, 3)))
        td = RunValues.parse("target_direction", target_direction, n, 3).or_else(np.broadcast_to(dd, (n, 3)))
        norm = np.linalg.norm(td, axis=-1, keepdims=True)
        if np.any(norm < 1e-9):
            raise ValueError("target_direction: expected a non-zero vector")
        td = td / norm
        if not self.config.check_target_domain:
            return tp, td, np.ones(n, bool), []
        inside, violations = self.policy.target_domain.violations(tp, td)
        return tp, td, inside, violations

    def _targets_inside(self, target_position: object, target_direction: object,
                        n: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`resolve_targets`, refusing with :class:`runtime.TargetOutsideDomain` any target outside."""
        tp, td, _, violations = self.resolve_targets(target_position, target_direction, n)
        if violations:
            raise TargetOutsideDomain(violations, n)
        return tp, td

    # -- one step ----------------------------------------------------------------------------
    def act(self, state: PlantState, last_action: object = None, target_position: object = None,
            target_direction: object = None, base_linear_velocity: object = None,
            base_angular_velocity: object = None) -> ControlResult:
        """Stateless: the command for ``state`` (the true or measured state, single or batched).

        ``last_action`` ``(N, 7)`` rad/s is the command being applied (zero if omitted); the base
        velocities of the observation are derived from it by the model (Eq. 12) unless
        ``base_linear_velocity`` / ``base_angular_velocity`` ``(N, 3)`` are given. Every optional
        argument may also be a sequence of ``N`` rows with ``None`` for the runs that lack it.
        """
        st, single, joints, axes, obs, task = self._observe(state, last_action, target_position, target_direction,
                                                            base_linear_velocity, base_angular_velocity)
        return self._finish(st, st.joint_angles, joints, axes, obs, task[0], task[1], single)

    def observation(self, state: PlantState, last_action: object = None, target_position: object = None,
                    target_direction: object = None, base_linear_velocity: object = None,
                    base_angular_velocity: object = None) -> np.ndarray:
        """The observation ``(N, OBS_DIM)`` that :meth:`act` would hand the policy for these arguments (always
        batched; the targets checked against the domain as there), without running the policy."""
        return self._observe(state, last_action, target_position, target_direction, base_linear_velocity,
                             base_angular_velocity)[4]

    def _observe(self, state: PlantState, last_action: object, target_position: object, target_direction: object,
                 base_linear_velocity: object, base_angular_velocity: object
                 ) -> tuple[PlantState, bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`act`'s checks and its observation kernel: the batched state, whether it was one run, the
        B-frame joint positions and axes, the observation and the task errors ``(2, N)``."""
        st, single = batched_state(state)  # checked: a zero or non-unit quaternion is refused here
        n = st.joint_angles.shape[0]
        qd = np.zeros((n, N_JOINTS)) if last_action is None else kernels.rows(
            RunValues.parse("last_action", last_action, n, N_JOINTS).or_else(np.zeros((n, N_JOINTS))), (n,),
            (N_JOINTS,))
        lin = _velocity_rows("base_linear_velocity", base_linear_velocity, n)
        ang = _velocity_rows("base_angular_velocity", base_angular_velocity, n)
        if target_position is None and target_direction is None and n == 1 and self._default_target is not None:
            tp, td = self._default_target  # checked once; the kernel only reads them
        else:
            tp, td = self._targets_inside(target_position, target_direction, n)
            tp, td = kernels.rows(tp, (n,), (3,)), kernels.rows(td, (n,), (3,))
        joints, axes, obs, task = kernels.kinematics_and_observe(
            st.base_position, st.base_quaternion_wxyz, st.joint_angles, qd, tp, td, *lin, *ang, self._packed,
            self._features)
        return st, single, joints, axes, obs, task

    def _finish(self, state: PlantState, phi: np.ndarray, joints: np.ndarray, axes: np.ndarray, obs: np.ndarray,
                d_et: np.ndarray, a_et: np.ndarray, single: bool, estimate: Estimate | None = None,
                joint_var: np.ndarray | None = None, streak: np.ndarray | None = None) -> ControlResult:
        """The policy and the safety filter on an observation ``(N, OBS_DIM)`` made by a kernel (``phi``,
        ``joints``, ``axes``: the kernel-ready joint angles and B-frame joint positions and axes; ``joint_var``,
        ``streak``: the estimate's variances and rejection streaks, ``None`` for an exact state); the result
        without the batch axis where ``single`` (``state`` and ``estimate`` are then given that way too,
        ``estimate.arm`` batched)."""
        n = obs.shape[0]
        proposed = np.asarray(self.policy.infer(obs), dtype=float)
        if proposed.shape != (n, N_JOINTS):
            raise RuntimeError(f"policy {self.policy.model_id}: returned shape {proposed.shape}, expected ({n}, 7)")
        command, flags, values, closest = self.safety.filter_rows(kernels.rows(proposed, (n,), (N_JOINTS,)), phi,
                                                                  joints, axes, joint_var, streak)
        if single:
            report = SafetyReport.of_blocks(flags[:, 0], values[:, 0], closest[0])
            st = state if estimate is not None else _new_state(state.base_position[0], state.base_quaternion_wxyz[0],
                                                               state.joint_angles[0])
            d, a = d_et[0], a_et[0]
            return _new_result(command[0], proposed[0], report, obs[0], st, d, a, self.success.met(d, a),
                               str(self.policy.model_id), str(self.policy.version), estimate)
        report = SafetyReport.of_blocks(flags, values, closest)
        return _new_result(command, proposed, report, obs, state, d_et, a_et, self.success.met(d_et, a_et),
                           str(self.policy.model_id), str(self.policy.version), estimate)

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
        tp, td = controller._targets_inside(target_position, target_direction, self.num_runs)
        self.target_position = kernels.rows(tp, (self.num_runs,), (3,)).copy()
        self.target_direction = kernels.rows(td, (self.num_runs,), (3,)).copy()
        self.estimator = StateEstimator(st, controller.dt, controller.config, controller.params)
        self.last_command = RunValues.parse("initial_rates", initial_rates, self.num_runs, N_JOINTS).or_else(
            np.zeros((self.num_runs, N_JOINTS))).copy()
        self.steps = 0
        """Number of :meth:`step` calls."""
        self.run_steps = np.zeros(self.num_runs, dtype=np.int64)
        """Steps taken by each run."""
        self._unstarted = True
        """Some run has taken no step yet."""

    def step(self, joint_angles: ArrayLike | None = None, joint_mask: ArrayLike | None = None,
             base_quaternion_wxyz: ArrayLike | None = None, base_position: ArrayLike | None = None,
             base_linear_velocity: ArrayLike | None = None, base_angular_velocity: ArrayLike | None = None,
             rows: ArrayLike | None = None, target_position_E: object = None, target_direction_E: object = None,
             camera_std: object = None) -> ControlResult:
        """The command for this instant from a (possibly partial) measurement; every argument
        may be ``None`` (a lost measurement: the estimator predicts). ``rows`` (run indices or a
        boolean mask): step only these runs — finished Monte Carlo runs drop out of the batch —
        with every array argument and the result for ``len(rows)`` runs.

        ``target_position_E`` / ``target_direction_E`` ``(N, 3)`` (or rows with ``None``): a hand camera's
        view of the session's target from the end-effector (its point, m, and pointing direction in the
        end-effector frame, link 8's); ``camera_std`` ``(N, 2)``: its noise (m, rad; default
        :attr:`RuntimeConfig.camera_position_std`, ``camera_direction_std``). The estimator learns from
        it the joint-angle offset (encoder bias) that the joint measurements cannot show."""
        est = self.estimator
        idx = est.row_indices(rows)
        n = self.num_runs if idx is None else idx.size
        # checked before the estimator moves on
        lin = _velocity_rows("base_linear_velocity", base_linear_velocity, n)
        ang = _velocity_rows("base_angular_velocity", base_angular_velocity, n)
        camera = self._camera(idx, n, target_position_E, target_direction_E, camera_std)
        if idx is None:
            last, tp, td = self.last_command, self.target_position, self.target_direction
        else:
            last, tp, td = self.last_command[idx], self.target_position[idx], self.target_direction[idx]
        rates = last
        if self._unstarted:  # a run's first step is its initial instant: nothing was commanded before it
            first = (self.run_steps if idx is None else self.run_steps[idx]) == 0
            rates = np.where(first[:, None], 0.0, last)
        m = _check_sensors(n, rates, joint_angles, joint_mask, base_quaternion_wxyz, base_position)
        view = (last, tp, td, *lin, *ang, self.controller._features)
        estimate, phi, arm, var, streak, obs, d_et, a_et = est._advance(idx, m, camera, view, self.single)
        result = self.controller._finish(estimate.state, phi, arm.joint_positions, arm.joint_axes, obs, d_et, a_et,
                                         self.single, estimate, var, streak)
        self._record(idx, result.joint_rates)
        return result

    def _camera(self, idx: np.ndarray | None, n: int, position_E: object, direction_E: object,
                camera_std: object) -> CameraMeasurement | None:
        """The camera inputs of :meth:`step` checked (``None`` where no run has one)."""
        if position_E is None and direction_E is None:
            return None
        p = RunValues.parse("target_position_E", position_E, n, 3)
        d = RunValues.parse("target_direction_E", direction_E, n, 3)
        if not np.array_equal(p.given, d.given):
            raise ValueError("target_position_E, target_direction_E: expected both or neither for each run")
        if np.any(np.linalg.norm(d.values[d.given], axis=-1) < 1e-9):
            raise ValueError("target_direction_E: expected a non-zero vector")
        cfg = self.controller.config
        std = RunValues.parse("camera_std", camera_std, n, 2).or_else(
            np.broadcast_to([cfg.camera_position_std, cfg.camera_direction_std], (n, 2)))
        if np.any(std <= 0):
            raise ValueError("camera_std: expected positive standard deviations (m, rad)")
        tp = self.target_position if idx is None else self.target_position[idx]
        td = self.target_direction if idx is None else self.target_direction[idx]
        return CameraMeasurement(p.values, np.where(d.given[:, None], d.values, 1.0), p.given, tp, td,
                                 std[:, 0].copy(), std[:, 1].copy())

    def _record(self, idx: np.ndarray | None, joint_rates: np.ndarray) -> None:
        """Remember the commands sent to runs ``idx`` (``None``: all) and count the step."""
        if idx is None:  # a copy: the session never shares an array with a result
            self.last_command = np.array(joint_rates, dtype=float).reshape(self.num_runs, N_JOINTS)
            self.run_steps += 1
            self.steps += 1
            self._unstarted = False
            return
        command = self.last_command.copy()  # never write into arrays handed out with an earlier result
        command[idx] = joint_rates
        self.run_steps[idx] += 1
        self.last_command = command
        self.steps += 1
        self._unstarted = self._unstarted and not self.run_steps.all()


def _rows_of(obj: Any, part: slice) -> Any:
    """The runs ``part`` of a frozen dataclass of ``(N, ...)`` arrays (views, no copy)."""
    return type(obj)(*(getattr(obj, f.name)[part] for f in dataclasses.fields(obj)))


def _stacked(obj: Any, parts: list[Any]) -> Any:
    """One frozen dataclass of ``type(obj)`` with the runs of ``parts`` concatenated in order."""
    return type(obj)(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(obj)))


def step_sessions(sessions: list[ControlSession], joint_angles: ArrayLike | None = None,
                  joint_mask: ArrayLike | None = None, base_quaternion_wxyz: ArrayLike | None = None,
                  base_position: ArrayLike | None = None, base_linear_velocity: ArrayLike | None = None,
                  base_angular_velocity: ArrayLike | None = None, target_position_E: object = None,
                  target_direction_E: object = None, camera_std: object = None) -> ControlResult:
    """One :meth:`ControlSession.step` of several distinct sessions of one controller in one batched
    call (the service's micro-batch of concurrent session steps): the runs of every session stacked in
    order, the arguments as :meth:`ControlSession.step` takes them for all those runs, the result
    batched over them. Each session ends exactly as if it had been stepped alone (same estimate, same
    command, one more step), at the cost of one batched step plus a stack and a split of its state."""
    if not sessions:
        raise ValueError("sessions: expected at least one session")
    first = sessions[0]
    if any(s.controller is not first.controller for s in sessions) or len({id(s) for s in sessions}) != len(sessions):
        raise ValueError("sessions: expected distinct sessions of one controller")
    if len(sessions) == 1:  # no stacking; batched result all the same
        single, first.single = first.single, False
        try:
            return first.step(joint_angles, joint_mask, base_quaternion_wxyz, base_position, base_linear_velocity,
                              base_angular_velocity, None, target_position_E, target_direction_E, camera_std)
        finally:
            first.single = single
    merged = _merge(sessions)
    result = merged.step(joint_angles, joint_mask, base_quaternion_wxyz, base_position, base_linear_velocity,
                         base_angular_velocity, None, target_position_E, target_direction_E, camera_std)
    start = 0
    for s in sessions:  # each session takes its runs back (views of the merged state: nothing writes in place)
        part = slice(start, start + s.num_runs)
        s.estimator._run = _rows_of(merged.estimator._run, part)
        s.estimator._offset_applied = merged.estimator._offset_applied  # True: only the offset is no longer skipped
        s.last_command = merged.last_command[part]
        s.run_steps = merged.run_steps[part].copy()
        s._unstarted = not s.run_steps.all()
        s.steps += 1
        start = part.stop
    return result


def _merge(sessions: list[ControlSession]) -> ControlSession:
    """A batched session holding the runs of ``sessions`` (their estimator state, targets, commands)."""
    first = sessions[0]
    merged = copy.copy(first)
    merged.single = False
    merged.num_runs = sum(s.num_runs for s in sessions)
    merged.target_position = np.concatenate([s.target_position for s in sessions])
    merged.target_direction = np.concatenate([s.target_direction for s in sessions])
    merged.last_command = np.concatenate([s.last_command for s in sessions])
    merged.run_steps = np.concatenate([s.run_steps for s in sessions])
    merged._unstarted = any(s._unstarted for s in sessions)
    merged.estimator = copy.copy(first.estimator)
    merged.estimator.num_runs = merged.num_runs
    merged.estimator._run = _stacked(first.estimator._run, [s.estimator._run for s in sessions])
    merged.estimator._offset_applied = any(s.estimator._offset_applied for s in sessions)
    return merged


__all__ = ["Controller", "ControlSession", "ControlResult", "OBS_DIM", "step_sessions"]
