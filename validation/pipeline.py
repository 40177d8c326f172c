"""What sits between a plant's measurement and its joint-rate command, for a batch of runs.

A closed-loop controller for the harness implements :class:`LoopController`: ``reset`` for a
batch of runs, ``step`` with the measurements of the runs still going, ``close`` at the end.
Two implementations, both the deployed code path:

* :class:`RuntimeLoopController` — the runtime's :class:`runtime.Controller` (state estimator,
  policy, safety filter) in this process, built by :func:`make_controller` with
  ``RuntimeConfig(control_dt=dt)``. The policy is the ONNX policy (:class:`runtime.Policy`) or
  a baseline of :mod:`validation.baselines` dressed as :class:`runtime.PolicyLike`
  (:class:`BaselinePolicy`), so that all of them are judged behind the same estimator and
  the same safety filter.
* :class:`validation.http_client.HttpController` — the same, through the service's sessions API.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from plant.barrier import CollisionBarrier
from plant.controllers import (
    CLASSICAL_CONTROLLERS,
    LOOKAHEAD_HORIZONS,
    DLSConfig,
    LimitsConfig,
    candidate_settings,
)
from plant.dynamics import PlantState
from plant.params import CONTROL_DT, JOINT_RATE_LIMIT, N_JOINTS
from runtime import Controller, ControlSession, Policy, PolicyLike, RuntimeConfig, resolve_model
from runtime.planner import DlsPlan, PlanConfig
from runtime.policy import BaselinePolicy, RatePolicy
from validation.baselines import (
    ApfConfig,
    ApfGreedy,
    DlsBarrier,
    DlsLimits,
    DlsLookahead,
    GjmDls,
)


@dataclass
class Measurement:
    """What a plant reports for the ``k`` active runs of one step (all in I)."""

    base_position: np.ndarray
    """``(k, 3)`` m."""
    base_quaternion_wxyz: np.ndarray | None
    """``(k, 4)``; ``None`` where the attitude is not measured at this step (an outage,
    :attr:`validation.noise.NoiseConfig.attitude_outages`; never at the first step)."""
    joint_angles: np.ndarray
    """``(k, 7)`` rad, with the measurement error already added."""
    valid: np.ndarray
    """``(k,)`` bool; False where the joint-angle measurement dropped out (its values are then
    meaningless and must not be used)."""
    target_position_E: np.ndarray | None = None
    """A hand camera's target point in the end-effector frame ``(k, 3)`` m, or ``None`` (no camera)."""
    target_direction_E: np.ndarray | None = None
    """Its target pointing direction in the end-effector frame ``(k, 3)``."""
    camera_seen: np.ndarray | None = None
    """``(k,)`` bool: the camera saw the target (where not, its two arrays must not be used)."""
    camera_std: tuple[float, float] | None = None
    """The camera's noise ``(m, rad)``, as the plant's campaign declares it."""

    def camera_rows(self) -> tuple[list[np.ndarray | None], list[np.ndarray | None]] | tuple[None, None]:
        """The camera's two inputs as rows with ``None`` where it saw nothing (``(None, None)``: no camera)."""
        if self.target_position_E is None or self.target_direction_E is None or self.camera_seen is None:
            return None, None
        seen = self.camera_seen
        return ([p if s else None for p, s in zip(self.target_position_E, seen, strict=True)],
                [d if s else None for d, s in zip(self.target_direction_E, seen, strict=True)])


@dataclass
class StepOutput:
    """A controller's answer for the ``k`` active runs."""

    rates: np.ndarray
    """Joint-rate command to apply, ``(k, 7)`` rad/s."""
    intervened: np.ndarray
    """``(k,)`` bool: the safety filter intervened beyond the rate clip
    (:attr:`runtime.SafetyReport.intervened_beyond_rate_clip`)."""
    joint_offset: np.ndarray | None = None
    """Where the runtime learns the joint-angle offset (from a hand camera or the base's attitude): its
    estimate ``(k, 7)`` rad after this step (:attr:`runtime.Estimate.joint_offset`); ``None`` otherwise."""
    base_inertia_error: np.ndarray | None = None
    """With it, the base's principal moments' relative error learnt from the attitude ``(k, 3)``
    (:attr:`runtime.Estimate.base_inertia_error`)."""
    attitude_refused: np.ndarray | None = None
    """With it, ``(k,)`` bool: the runtime refused the run the attitude's offset
    (:attr:`runtime.Estimate.attitude_refused`)."""


def check_first_measurement(measurement: Measurement, runs: int) -> np.ndarray:
    """A loop's first step measures all ``runs`` runs, their base attitude included (a session starts from it):
    its attitudes ``(runs, 4)``, else ``ValueError``. Every :class:`LoopController` checks it before it starts
    its runs."""
    q = measurement.base_quaternion_wxyz
    if measurement.joint_angles.shape[0] != runs or q is None:
        raise ValueError("the first step must measure every run, its base attitude included")
    return q


class LoopController(Protocol):
    """A batch controller the harness drives; ``idx`` selects the active runs (0..n-1)."""

    name: str
    """The controller's name (one of :data:`CONTROLLERS`)."""
    stack: str
    """Where it runs (``runtime`` in process, ``http`` through the service); in every report."""

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None: ...

    def step(self, idx: np.ndarray, measurement: Measurement) -> StepOutput: ...

    def close(self) -> None:
        """Release what the campaign held (sessions); called once when the loop ends."""
        ...


CONTROLLERS = ("policy", *CLASSICAL_CONTROLLERS, "apf-greedy", "zero")
"""Names accepted by ``--controller``: the model, :data:`plant.controllers.CLASSICAL_CONTROLLERS`, the paper's
APF planner and ``zero``, which commands no motion (a controller the validation must reject, to show
that it does)."""

STACKS = ("runtime",)
"""The in-process stack (``--stack``): the runtime's controller, the only one."""

class ZeroPolicy:
    """Commands zero rates: never reaches the target (the harness must report it ``stuck``)."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros((np.atleast_2d(obs).shape[0], N_JOINTS))


def make_rate_policy(name: str, qdot_max: float = JOINT_RATE_LIMIT, dt: float = CONTROL_DT,
                     apf_prediction: str = "linear", plan: PlanConfig = PlanConfig()) -> RatePolicy:
    """The baseline called ``name`` (one of :data:`CONTROLLERS` except ``policy``) at the rate limit
    ``qdot_max`` and control step ``dt``; ``apf_prediction`` is ``apf-greedy``'s
    (:attr:`validation.baselines.ApfConfig.prediction`), ``plan`` the settings of ``dls-plan`` (its
    plans per run and what it chooses among them)."""
    limits = LimitsConfig.at(qdot_max, dt)  # dls-limits'
    if name == "gjm-dls":
        return GjmDls(DLSConfig(qdot_max=qdot_max))
    if name == "dls-limits":
        return DlsLimits(limits)
    if name == "dls-barrier":
        return DlsBarrier(qdot_max, CollisionBarrier(dt=dt))
    if name in LOOKAHEAD_HORIZONS:
        return DlsLookahead(candidate_settings(limits), horizon_steps=LOOKAHEAD_HORIZONS[name], dt=dt)
    if name == "dls-plan":
        return DlsPlan(plan, limits=limits, dt=dt)
    if name == "apf-greedy":
        return ApfGreedy(ApfConfig(qdot_max=qdot_max, dt=dt, prediction=apf_prediction))
    if name == "zero":
        return ZeroPolicy()
    raise ValueError(f"controller: expected one of {CONTROLLERS}, got {name!r}")


class RuntimeLoopController:
    """The runtime's ``Controller`` and ``ControlSession`` (estimator + policy + safety filter)
    as a :class:`LoopController`.

    One session holds all ``n`` runs; each step advances only the runs still going
    (``ControlSession.step(rows=...)``), so finished runs drop out of the batch.
    """

    stack: str = "runtime"

    def __init__(self, controller: Controller, name: str) -> None:
        self.controller = controller
        self.name = name
        self.session: ControlSession | None = None

    def reset(self, n: int, target_position: np.ndarray, target_direction: np.ndarray) -> None:
        self.n = n
        self.target_position = np.asarray(target_position, float)
        self.target_direction = np.asarray(target_direction, float)
        self.session = None  # created at the first measurement

    def step(self, idx: np.ndarray, measurement: Measurement) -> StepOutput:
        m = measurement
        if self.session is None:
            quat = check_first_measurement(m, self.n)
            self.session = self.controller.session(
                PlantState(m.base_position.copy(), quat.copy(), m.joint_angles.copy()),
                self.target_position, self.target_direction)
        cam_p, cam_d = m.camera_rows()
        if isinstance(self.controller.policy, BaselinePolicy):
            self.controller.policy.follow(idx)
        res = self.session.step(joint_angles=m.joint_angles, joint_mask=m.valid,
                                base_quaternion_wxyz=m.base_quaternion_wxyz, base_position=m.base_position, rows=idx,
                                target_position_E=cam_p, target_direction_E=cam_d, camera_std=m.camera_std)
        out = StepOutput(np.asarray(res.joint_rates), np.asarray(res.safety.intervened_beyond_rate_clip))
        est = res.estimate
        if (self.controller.config.attitude_offset or cam_p is not None) and est is not None \
                and est.joint_offset is not None and est.base_inertia_error is not None:
            out.joint_offset, out.base_inertia_error = np.asarray(est.joint_offset), np.asarray(est.base_inertia_error)
            if est.attitude_refused is not None:
                out.attitude_refused = np.asarray(est.attitude_refused, dtype=bool)
        return out

    def close(self) -> None:
        """Drop the session of the last campaign."""
        self.session = None


def make_controller(name: str, model: str | Path | None = None, config: RuntimeConfig = RuntimeConfig(),
                    apf_prediction: str = "linear", dt: float = CONTROL_DT,
                    plan: PlanConfig = PlanConfig()) -> RuntimeLoopController:
    """The runtime's controller (estimator + the named policy + safety filter) for a loop of step ``dt``.

    ``config`` holds the runtime's settings (safety filter, estimator); its ``control_dt`` is
    set to ``dt``, so that a policy made for another step is refused. A baseline's rate limit
    is ``config.rate_limit`` (default :data:`plant.params.JOINT_RATE_LIMIT`); ``apf_prediction`` and
    ``plan``: :func:`make_rate_policy`'s.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"controller: expected one of {CONTROLLERS}, got {name!r}")
    if config.control_dt is not None and abs(config.control_dt - dt) > 1e-9:
        raise ValueError(f"config.control_dt is {config.control_dt} s, the loop runs at dt = {dt} s")
    pol: PolicyLike
    if name == "policy":
        pol = Policy(resolve_model(model).path)  # None: the one resolution order of every command
    else:
        qdot_max = JOINT_RATE_LIMIT if config.rate_limit is None else config.rate_limit
        pol = BaselinePolicy(make_rate_policy(name, qdot_max, dt, apf_prediction, plan), name, qdot_max, dt)
    return RuntimeLoopController(Controller(pol, replace(config, control_dt=dt)), name)
