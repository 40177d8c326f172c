"""Request and response bodies of the HTTP API (pydantic, strict: numbers only, finite, bounded)."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from plant.dynamics import PlantState
from plant.kinematics import QUATERNION_NORM_TOLERANCE, check_quaternion

TWO_PI = 2.0 * math.pi
_Angle = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-TWO_PI, le=TWO_PI)]
_Big = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-1e4, le=1e4)]
_Unit = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-1.001, le=1.001)]
_Rate = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-10.0, le=10.0)]
_Speed = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-100.0, le=100.0)]

JointAngles = Annotated[list[_Angle], Field(min_length=7, max_length=7,
                                            description="Angles of joints 2..8, rad, |φ| ≤ 2π.")]
BasePosition = Annotated[list[_Big], Field(min_length=3, max_length=3,
                                           description="Base CoM r_0 in the inertial frame I, m.")]
Quaternion = Annotated[list[_Unit], Field(min_length=4, max_length=4, description=(
    f"Base attitude q_IB, unit quaternion in wxyz order (norm 1 ± {QUATERNION_NORM_TOLERANCE:g})."))]
JointRates = Annotated[list[_Rate], Field(min_length=7, max_length=7, description=(
    "The joint-rate command being applied (the last one sent), rad/s."))]
LinearVelocity = Annotated[list[_Speed], Field(min_length=3, max_length=3, description=(
    "Base linear velocity in I, m/s (derived from the model when absent)."))]
AngularVelocity = Annotated[list[_Speed], Field(min_length=3, max_length=3, description=(
    "Base angular velocity in I, rad/s (derived from the model when absent)."))]
TargetPosition = Annotated[list[_Big], Field(min_length=3, max_length=3, description=(
    "Target point in I, m (default: the paper's, Section 4.1)."))]
TargetDirection = Annotated[list[_Big], Field(min_length=3, max_length=3, description=(
    "Target pointing vector in I, non-zero (normalised by the server)."))]


def _check_quaternion(v: list[float] | None) -> list[float] | None:
    if v is not None:
        check_quaternion("base_quaternion_wxyz", v)  # the runtime's one check and tolerance
    return v


def _check_direction(v: list[float] | None) -> list[float] | None:
    if v is not None and math.sqrt(sum(x * x for x in v)) < 1e-9:
        raise ValueError("expected a non-zero direction vector")
    return v


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


_EXAMPLE_STATE: dict[str, Any] = {"joint_angles": [0.635, -0.474, -0.423, -0.19, 0.727, -0.072, 0.0],
                  "base_position": [0.0, 0.0, 1.0], "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


class ActRequest(_Strict):
    """A whole measured state (stateless ``POST /v1/act``; also the initial state of a session)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        _EXAMPLE_STATE, _EXAMPLE_STATE | {"joint_rates": [0.0] * 7, "target_position": [0.5, 1.6, 1.0],
                                          "target_direction": [0.0, 1.0, 0.0]}]})

    joint_angles: JointAngles
    base_position: BasePosition
    base_quaternion_wxyz: Quaternion
    joint_rates: JointRates | None = None
    base_linear_velocity: LinearVelocity | None = None
    base_angular_velocity: AngularVelocity | None = None
    target_position: TargetPosition | None = None
    target_direction: TargetDirection | None = None

    _q = field_validator("base_quaternion_wxyz")(_check_quaternion)
    _d = field_validator("target_direction")(_check_direction)

    def plant_state(self) -> PlantState:
        """The measured state as the runtime takes it."""
        return PlantState(np.asarray(self.base_position, float), np.asarray(self.base_quaternion_wxyz, float),
                          np.asarray(self.joint_angles, float))


class SessionCreate(ActRequest):
    """Initial state and target of a session (the same fields as ``/v1/act``), and what flies it."""

    controller: Literal["policy", "dls-plan"] = Field("policy", description=(
        "What flies the session behind the estimator and the safety filter: 'policy', the served ONNX policy; "
        "'dls-plan', the path planner (dls-limits after a joint path planned with the base's motion, its "
        "proposals ranked by the path ranker; the controller to fly for targets deep in the reach domain). "
        "A dls-plan session plans when it is created (about half a second of CPU), from the initial state; "
        "its steps only follow the plan."))


_Std = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0.0, le=10.0)]


class TargetInEE(_Strict):
    """A hand camera's view of the session's target from the end-effector (frame E: link 8's, its
    y axis the pointing vector)."""

    position: Annotated[list[_Big], Field(min_length=3, max_length=3, description=(
        "Target point in E, m: R_I_Eᵀ (p_T − p_E)."))]
    direction: Annotated[list[_Big], Field(min_length=3, max_length=3, description=(
        "Target pointing direction in E, non-zero: R_I_Eᵀ d_T."))]
    position_std: _Std | None = Field(None, description="Its position noise, m (default the runtime's, 0.005).")
    direction_std: _Std | None = Field(None, description="Its direction noise, rad (default the runtime's, 0.2°).")

    _d = field_validator("direction")(_check_direction)


class StepRequest(_Strict):
    """One measurement of a session; every field is optional (``{}``: the measurement was lost)."""

    joint_angles: JointAngles | None = None
    base_position: BasePosition | None = None
    base_quaternion_wxyz: Quaternion | None = None
    base_linear_velocity: LinearVelocity | None = None
    base_angular_velocity: AngularVelocity | None = None
    target_in_ee: TargetInEE | None = Field(None, description=(
        "A hand camera's measurement of the target relative to the end-effector; the session corrects its "
        "joint-angle offset (encoder bias) with it."))

    _q = field_validator("base_quaternion_wxyz")(_check_quaternion)


class SafetyOut(BaseModel):
    active: list[str] = Field(description="Constraints that acted: non_finite, rate_limit, caution, joint_limit, "
                                          "self_collision, backoff, stop.")
    intervened: bool = Field(description="The command sent differs from the proposal in any way, the rate clip included.")
    intervened_beyond_rate_clip: bool = Field(
        description="The safety filter intervened: joint limit, self-collision barrier, back-off, stop or non-finite "
                    "proposal (the plain rate clip does not count).")
    stopped: bool
    non_finite_proposal: bool
    d_min: float = Field(description="Minimum link distance now (Eq. 20), m.")
    d_min_predicted: float = Field(description="Minimum link distance after one step of the command, m.")
    predicted_exact: bool
    closest_pair: str
    change_norm: float = Field(description="‖sent − proposed‖, rad/s.")
    d_min_lower: float = Field(description="Minimum link distance less each pair's uncertainty margin, m.")
    speed: float = Field(description="The caution factor of the rate box, in [0, 1] (1: full speed).")


class ActResponse(BaseModel):
    joint_rates: list[float] = Field(description="The safe command, rad/s, joints 2..8.")
    safety: SafetyOut
    d_et: float = Field(description="Distance tip–target, m.")
    a_et: float = Field(description="Angle pointing vector–target direction, rad.")
    done: bool = Field(description="Section 4.2's success criterion met.")
    model_id: str = Field(description="sha256 of the ONNX policy file (a dls-plan session: 'dls-plan:' and the path "
                                      "ranker's sha256).")
    model_version: str


class EstimateOut(BaseModel):
    joint_angles: list[float]
    joint_std: list[float]
    base_position: list[float]
    base_quaternion_wxyz: list[float]
    rejected_joints: list[int] = Field(description="Joints (0-based) whose measurement the gate rejected.")
    missing_joints: list[int]
    joint_offset: list[float] | None = Field(None, description=(
        "The joint-angle offset the hand camera (or, where the service runs with FFSM_ATTITUDE_OFFSET, the base's "
        "measured attitude) revealed, rad (the estimate is the filtered measurement less it)."))
    base_inertia_error: list[float] | None = Field(None, description=(
        "Where the service runs with FFSM_ATTITUDE_OFFSET: the relative error of the base's three principal "
        "moments of inertia learnt with the offset from the base's attitude (the moments are I (1 + s)); zeros "
        "otherwise."))
    attitude_refused: bool = Field(False, description=(
        "Where the service runs with FFSM_ATTITUDE_OFFSET: the offset the attitude taught this session passed the "
        "runtime's limit (2°, twice a calibrated encoder's prior), so the session learns no more from the attitude "
        "and its offset and moments are back at zero: the model of the base does not describe this spacecraft."))


class StepResponse(ActResponse):
    session_id: str
    step: int
    estimate: EstimateOut


class PlanOut(BaseModel):
    """A ``dls-plan`` session's plan, as its roll-out on the plant model predicted it."""

    path_s: float = Field(description="How long the planned joint path takes at the rate limit, s (0: dls-limits "
                                      "from the start).")
    detour: bool = Field(description="The path goes through a via point first.")
    predicted_success_s: float | None = Field(description=(
        "When the followed plan met the success criterion in its roll-out on the plant model, s from the start; "
        "null: no plan did within the planner's 90 s horizon (the session follows the one that ended closest)."))
    planned: bool = Field(description="Plans were rolled out (false: the start is at the target or in contact, "
                                      "or the operator set no plans per run).")
    planning_s: float = Field(description="Wall time the planning took, s.")


class SessionCreated(BaseModel):
    id: str
    idle_timeout_s: float
    controller: str = Field(description="What flies the session: 'policy' or 'dls-plan'.")
    model_id: str = Field(description="What its step results name the controller by: the policy file's sha256, or "
                                      "'dls-plan:' and the path ranker's sha256 ('dls-plan' without one).")
    plan: PlanOut | None = Field(None, description="A dls-plan session's plan (null for 'policy').")


class ModelInfo(BaseModel):
    id: str
    version: str
    format_version: str
    observation_layout: list[list[Any]]
    action_limit: float
    dt: float
    target_domain: dict[str, Any]
    observation_params: dict[str, Any] | None = None
    """The settings the ``dls_rates`` feature is built with (``ffsm.observation_params``: the plain DLS, or
    the joint-range-aware command with its ``limits``); ``None`` for a policy that does not say."""
    training_config: Any = None
    evaluation: Any = None
    git_commit: str | None = None
    planner: dict[str, Any] | None = Field(None, description=(
        "The settings of the dls-plan sessions (\"plan\": runtime.planner.PlanConfig's fields, and "
        "\"plan_ranker_sha256\" with a path ranker); null where the service flies none."))
    attitude_offset: bool = Field(False, description=(
        "The sessions' estimator learns the joint-angle offset from the base attitude of each step "
        "(FFSM_ATTITUDE_OFFSET)."))
    attitude_inertia_prior_std: float | None = Field(None, description=(
        "Where it does: the prior standard deviation of the base's principal moments' relative error it learns "
        "with the offset (FFSM_ATTITUDE_INERTIA_STD; 0: the model's moments taken as exact); null otherwise."))
    attitude_offset_limit_deg: float | None = Field(None, description=(
        "Where it does: the largest offset the attitude may teach a session, deg, past which the session is refused "
        "the update (FFSM_ATTITUDE_OFFSET_LIMIT_DEG); null otherwise."))


class Status(BaseModel):
    status: str
    model_id: str | None = None
    reason: str | None = None


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ErrorBody(BaseModel):
    detail: list[ErrorItem] | str
