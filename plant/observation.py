"""The one observation builder (Eq. 16) and its inverse: the env and the runtime both call it.

Layout (physical units, float; a batch axis first where given). Eq. (16) lists
``r_0, θ_0, v_0, ω_0, φ, a, p_e, v_e, ω_e, p_t, d_et, a_et, U``; ffsm writes the base
attitude as a quaternion (no Euler singularity), the target as point and pointing
vector, and adds four features a learner needs and the state already determines:

* ``ee_direction``: the end-effector pointing vector;
* ``target_minus_ee``: the vector from the tip to the target;
* ``d_min`` (Eq. 20), so that the policy can see how close the links are to each other;
* ``dls_rates``: the joint rates that resolved-motion-rate control with the generalized
  Jacobian would command for the current task error (:func:`plant.controllers.dls_rates`),
  a model-based feature that tells the policy which joint motion reduces the error; or, where
  :attr:`ObservationParams.limits` is set, the rates of the DLS that respects the joint range
  and the self-collision barrier (:func:`plant.controllers.dls_limits_rates`, the teacher
  ``dls-limits``), the base a residual policy corrects.

Two features depend on parameters beyond the state and the target: ``dls_rates`` on the
DLS gains, damping and rate limit (and the joint-range-aware DLS's settings where it is that
one), ``potential`` on ``K_d`` and ``K_a`` of Eq. (17). They are
:class:`ObservationParams`, which a policy file records (:mod:`plant.model_format`) so that
the runtime builds exactly the observation the policy was trained on.

:func:`build_observation` runs one compiled kernel (:func:`plant.kernels.observation`: task
errors, U, ``d_min``, ``dls_rates`` and the vector at once); :func:`build_observation_reference`
is the NumPy reference the tests hold it to.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant import kernels
from plant.barrier import PROJECTION_ITERATIONS, CollisionBarrier
from plant.collision import pair_distances_reference
from plant.controllers import DLSConfig, LimitsConfig, dls_limits_rates_reference, dls_rates_reference
from plant.dynamics import Kinematics, PlantState, base_velocity, ee_velocity, kinematics
from plant.kinematics import ArmKinematicsB, check_array
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from plant.potential import RewardParams, potential, task_errors

OBSERVATION_LAYOUT: tuple[tuple[str, int, str], ...] = (
    ("base_position", 3, "m"),
    ("base_quaternion_wxyz", 4, "1"),
    ("base_linear_velocity", 3, "m/s"),
    ("base_angular_velocity", 3, "rad/s"),
    ("joint_angles", 7, "rad"),
    ("last_action", 7, "rad/s"),
    ("ee_position", 3, "m"),
    ("ee_direction", 3, "1"),
    ("ee_linear_velocity", 3, "m/s"),
    ("ee_angular_velocity", 3, "rad/s"),
    ("target_position", 3, "m"),
    ("target_direction", 3, "1"),
    ("target_minus_ee", 3, "m"),
    ("d_et", 1, "m"),
    ("a_et", 1, "rad"),
    ("potential", 1, "1"),
    ("d_min", 1, "m"),
    ("dls_rates", 7, "rad/s"),
)
"""(name, size, unit) of each block of the observation vector, in order."""

OBS_DIM = sum(size for _, size, _ in OBSERVATION_LAYOUT)


def observation_slices() -> dict[str, slice]:
    """Where each named block sits in the observation vector."""
    out, i = {}, 0
    for name, size, _ in OBSERVATION_LAYOUT:
        out[name] = slice(i, i + size)
        i += size
    return out


_SLICES = observation_slices()


CANDIDATE_BLOCK = "candidate_rates"
"""Name of the block that follows the observation in a choosing policy's input (:attr:`ObservationParams.candidates`)."""

_LIMITS_FIELDS = ("joint_margin", "limit_zone", "min_weight", "limit_gain", "barrier_gain")
"""The fields of :class:`plant.controllers.LimitsConfig` that ``limits`` records besides its DLS and barrier."""
_BARRIER_FIELDS = tuple(f.name for f in dataclasses.fields(CollisionBarrier))


def _joint_range(params: RobotParams = DEFAULT_PARAMS) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(lower, upper)`` joint limits of ``params`` as the plain floats :attr:`ObservationParams.joint_range` holds."""
    lower, upper = params.joint_limits
    return tuple(float(v) for v in lower), tuple(float(v) for v in upper)


@dataclass(frozen=True)
class ObservationParams:
    """Everything besides the state and the target that defines the observation."""

    dls: DLSConfig = field(default_factory=DLSConfig)
    """Gains, damping and rate limit of the ``dls_rates`` feature."""
    K_d: float = RewardParams.K_d
    """Distance weight of Eq. (17) in the ``potential`` feature."""
    K_a: float = RewardParams.K_a
    """Alignment weight of Eq. (17) in the ``potential`` feature."""
    limits: LimitsConfig | None = None
    """``None``: ``dls_rates`` is the plain DLS (:func:`plant.controllers.dls_rates` with ``dls``).
    Set: it is the DLS that respects the joint range and the barrier
    (:func:`plant.controllers.dls_limits_rates` with these settings, whose ``dls`` must be ``dls``)."""
    joint_range: tuple[tuple[float, ...], tuple[float, ...]] = field(default_factory=_joint_range)
    """``(lower, upper)`` joint limits of joints 2..8 that ``limits`` (and ``candidates``) keep to, rad (the robot's)."""
    candidates: tuple[LimitsConfig, ...] = ()
    """Empty: the policy's input is the observation of :data:`OBSERVATION_LAYOUT`. Set (a choosing
    policy's, :mod:`training.chooser`): the input is that observation followed by the block
    ``candidate_rates``, the command of :func:`plant.controllers.dls_limits_rates` with each of
    these settings in turn (``7 × len(candidates)`` values, rad/s; :func:`with_candidates`)."""

    def __post_init__(self) -> None:
        checks = {"K_d": np.isfinite(self.K_d), "K_a": np.isfinite(self.K_a)}
        for name, d in (("dls", self.dls), *((f"candidates[{i}].dls", c.dls) for i, c in enumerate(self.candidates))):
            checks |= {f"{name}.position_gain": d.position_gain > 0, f"{name}.pointing_gain": d.pointing_gain > 0,
                       f"{name}.damping": d.damping >= 0, f"{name}.qdot_max": d.qdot_max > 0}
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"observation params: invalid {', '.join(bad)} (gains and qdot_max must be > 0, "
                             f"damping >= 0, K_d and K_a finite), got {self.to_json()}")
        if self.limits is not None and self.limits.dls != self.dls:
            raise ValueError(f"observation params: limits.dls must be the feature's dls {self.dls}, "
                             f"got {self.limits.dls}")
        lower, upper = (np.asarray(v, dtype=float) for v in self.joint_range)
        if lower.shape != (N_JOINTS,) or upper.shape != (N_JOINTS,) or not np.all(lower < upper):
            raise ValueError(f"observation params: joint_range must be (lower, upper) of {N_JOINTS} values each "
                             f"with lower < upper, got {self.joint_range}")

    @property
    def input_layout(self) -> tuple[tuple[str, int, str], ...]:
        """(name, size, unit) of each block of a policy's input: :data:`OBSERVATION_LAYOUT`, then
        ``candidate_rates`` where :attr:`candidates` is set."""
        if not self.candidates:
            return OBSERVATION_LAYOUT
        return (*OBSERVATION_LAYOUT, (CANDIDATE_BLOCK, N_JOINTS * len(self.candidates), "rad/s"))

    @property
    def input_dim(self) -> int:
        """Size of a policy's input: ``OBS_DIM``, plus ``7 × len(candidates)``."""
        return OBS_DIM + N_JOINTS * len(self.candidates)

    def for_robot(self, params: RobotParams) -> ObservationParams:
        """These parameters with the joint range of ``params`` (the range ``limits`` keeps to)."""
        return dataclasses.replace(self, joint_range=_joint_range(params))

    @functools.cached_property
    def kernel_params(self) -> np.ndarray:
        """The feature parameters as the observation kernels take them (:data:`plant.kernels.N_FEATURES`
        values): ``(kp, kw, lam, qmax, K_d, K_a)``, the kind of ``dls_rates`` (0 plain, 1 with
        limits), the joint-range-aware DLS's settings and the joint range."""
        d = self.dls
        f = np.zeros(kernels.N_FEATURES)
        f[:kernels.FEATURE_KIND] = (d.position_gain, d.pointing_gain, d.damping, d.qdot_max, self.K_d, self.K_a)
        c = self.limits if self.limits is not None else LimitsConfig(dls=d)
        b = c.barrier
        f[kernels.FEATURE_KIND] = 0.0 if self.limits is None else 1.0
        f[kernels.FEATURE_LIMITS:kernels.FEATURE_LOWER] = (
            c.joint_margin, b.dt, c.limit_zone, c.min_weight, c.limit_gain, c.barrier_gain, b.rate_gain, b.d_target,
            b.d_active, PROJECTION_ITERATIONS)
        f[kernels.FEATURE_LOWER:kernels.FEATURE_UPPER], f[kernels.FEATURE_UPPER:] = self.joint_range
        return f  # writable, so that the kernels see one array type (callers do not change it)

    @functools.cached_property
    def candidate_kernel_params(self) -> np.ndarray:
        """:attr:`kernel_params` of each candidate's ``dls_rates`` feature, ``(K, N_FEATURES)``
        (:func:`plant.kernels.candidate_rates`)."""
        return np.stack([dataclasses.replace(self, dls=c.dls, limits=c, candidates=()).kernel_params
                         for c in self.candidates]) if self.candidates else np.zeros((0, kernels.N_FEATURES))

    @property
    def reward(self) -> RewardParams:
        """Reward parameters with this ``K_d`` and ``K_a`` (only those enter the observation)."""
        return RewardParams(K_d=self.K_d, K_a=self.K_a)

    def to_json(self) -> dict[str, Any]:
        """Plain JSON: ``{"dls": {...}, "K_d": ..., "K_a": ...}``, and ``"limits": {...}`` (its settings, barrier
        and the joint range) where the feature is the joint-range-aware DLS, and ``"candidates": [...]``
        (each one's ``dls``, settings and barrier) where a candidate block follows the observation."""
        out: dict[str, Any] = {"dls": dataclasses.asdict(self.dls), "K_d": self.K_d, "K_a": self.K_a}
        if self.limits is not None:
            c = self.limits
            out["limits"] = {**{k: getattr(c, k) for k in _LIMITS_FIELDS}, "barrier": dataclasses.asdict(c.barrier),
                             "joint_lower": list(self.joint_range[0]), "joint_upper": list(self.joint_range[1])}
        if self.candidates:
            out["candidates"] = [_settings_json(c) for c in self.candidates]
        return out

    @classmethod
    def from_json(cls, value: object) -> ObservationParams:
        """Parse :meth:`to_json`'s form; ``ValueError`` names a missing, unknown or invalid field."""
        if not isinstance(value, dict):
            raise ValueError(f"observation params: expected a JSON object, got {type(value).__name__}")
        want, optional = {"dls", "K_d", "K_a"}, {"limits", "candidates"}
        missing, unknown = sorted(want - set(value)), sorted(set(value) - want - optional)
        numbers: dict[str, Any] = {"K_d": value.get("K_d"), "K_a": value.get("K_a")}
        numbers |= _fields("dls", value.get("dls", {}), _DLS_FIELDS, missing, unknown)
        limits = value.get("limits")
        limit_fields = {*_LIMITS_FIELDS, "barrier", "joint_lower", "joint_upper"}
        if limits is not None:
            numbers |= _fields("limits", limits, limit_fields, missing, unknown, nested=("barrier",))
            numbers |= _fields("limits.barrier", limits.get("barrier", {}), set(_BARRIER_FIELDS), missing, unknown)
        candidates = value.get("candidates", [])
        if not isinstance(candidates, list):
            raise ValueError(f"observation params: field 'candidates' must be a list of settings objects with "
                             f"{sorted(_SETTINGS_FIELDS)}, got {candidates!r}")
        for i, c in enumerate(candidates):
            numbers |= _fields(f"candidates[{i}]", c, _SETTINGS_FIELDS, missing, unknown, nested=("dls", "barrier"))
            numbers |= _fields(f"candidates[{i}].dls", c.get("dls", {}), _DLS_FIELDS, missing, unknown)
            numbers |= _fields(f"candidates[{i}].barrier", c.get("barrier", {}), set(_BARRIER_FIELDS), missing,
                               unknown)
        if missing or unknown:
            raise ValueError(f"observation params: missing field(s) {missing}, unknown field(s) {unknown}; "
                             f"this runtime reproduces exactly {sorted(want)}, dls.{sorted(_DLS_FIELDS)}, the "
                             f"optional limits.{sorted(limit_fields)} and the optional candidates "
                             f"[{{{', '.join(sorted(_SETTINGS_FIELDS))}}}, ...]")
        if limits is not None:
            for side in ("joint_lower", "joint_upper"):
                row = limits[side]
                if not isinstance(row, list) or len(row) != N_JOINTS:
                    raise ValueError(f"observation params: field 'limits.{side}' must be a list of {N_JOINTS} "
                                     f"numbers, got {row!r}")
                numbers |= {f"limits.{side}[{j}]": v for j, v in enumerate(row)}
        for name, v in numbers.items():
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"observation params: field {name!r} must be a number, got {v!r}")
        dls_config = DLSConfig(**{k: float(v) for k, v in value["dls"].items()})
        settings = tuple(_settings_from_json(c) for c in candidates)
        if limits is None:
            return cls(dls_config, float(value["K_d"]), float(value["K_a"]), candidates=settings)
        limits_config = _settings_from_json({**limits, "dls": value["dls"]})
        joint_range = (tuple(float(v) for v in limits["joint_lower"]), tuple(float(v) for v in limits["joint_upper"]))
        return cls(dls_config, float(value["K_d"]), float(value["K_a"]), limits_config, joint_range, settings)


_DLS_FIELDS = {f.name for f in dataclasses.fields(DLSConfig)}
_SETTINGS_FIELDS = {"dls", *_LIMITS_FIELDS, "barrier"}
"""The fields of one candidate setting's JSON (:func:`_settings_json`)."""


def _fields(name: str, obj: object, fields: set[str], missing: list[str], unknown: list[str],
            nested: tuple[str, ...] = ()) -> dict[str, Any]:
    """Check the JSON object ``obj`` (field ``name``) against ``fields``: add its missing and unknown
    fields to ``missing`` and ``unknown``; return its numbers by full name (all fields but ``nested``
    objects and the joint-range lists, which the caller checks)."""
    if not isinstance(obj, dict):
        raise ValueError(f"observation params: field {name!r} must be an object with {sorted(fields)}, got {obj!r}")
    missing += [f"{name}.{k}" for k in sorted(fields - set(obj))]
    unknown += [f"{name}.{k}" for k in sorted(set(obj) - fields)]
    skip = {*nested, "joint_lower", "joint_upper"}
    return {f"{name}.{k}": v for k, v in obj.items() if k in fields and k not in skip}


def _settings_json(c: LimitsConfig) -> dict[str, Any]:
    """One setting of :func:`plant.controllers.dls_limits_rates` as plain JSON: its DLS, its own fields, its barrier."""
    return {"dls": dataclasses.asdict(c.dls), **{k: getattr(c, k) for k in _LIMITS_FIELDS},
            "barrier": dataclasses.asdict(c.barrier)}


def _settings_from_json(value: dict[str, Any]) -> LimitsConfig:
    """The inverse of :func:`_settings_json` (fields already checked)."""
    return LimitsConfig(dls=DLSConfig(**{k: float(v) for k, v in value["dls"].items()}),
                        barrier=CollisionBarrier(**{k: float(v) for k, v in value["barrier"].items()}),
                        **{k: float(value[k]) for k in _LIMITS_FIELDS})


DEFAULT_OBSERVATION_PARAMS = ObservationParams()


_NO_VELOCITY = np.zeros((1, 3))
"""Stands in for a measured base velocity that was not given (the kernel then uses the model's)."""


def _kernel_inputs(batch: tuple[int, ...], state: PlantState, last_action: np.ndarray, target_position: np.ndarray,
                   target_direction: np.ndarray, base_linear_velocity: np.ndarray | None,
                   base_angular_velocity: np.ndarray | None, params: ObservationParams
                   ) -> tuple[tuple[Any, ...], np.ndarray]:
    """The arguments both observation kernels share: the state, command, target and measured base
    velocities as ``(N, ·)`` rows (the state and target first, then the velocities and their
    flags), and the feature parameters."""
    def rows(x: object, tail: tuple[int, ...]) -> np.ndarray:
        return kernels.rows(x, batch, tail)

    v0 = w0 = _NO_VELOCITY
    if base_linear_velocity is not None:
        v0 = rows(check_array("base_linear_velocity", base_linear_velocity, (3,)), (3,))
    if base_angular_velocity is not None:
        w0 = rows(check_array("base_angular_velocity", base_angular_velocity, (3,)), (3,))
    inputs = (rows(state.base_position, (3,)), rows(state.base_quaternion_wxyz, (4,)), rows(state.joint_angles, (7,)),
              rows(last_action, (7,)), rows(target_position, (3,)), rows(target_direction, (3,)),
              v0, base_linear_velocity is not None, w0, base_angular_velocity is not None)
    return inputs, params.kernel_params


def _kernel_outputs(batch: tuple[int, ...], out: tuple[np.ndarray, ...]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The observation kernels' ``(obs, d_et, a_et, U, d_min, pair, dls_rates)`` reshaped to ``batch``."""
    obs, d_et, a_et, U, d_min, pair, rates_dls = out
    return obs.reshape(batch + (OBS_DIM,)), {
        "d_et": d_et.reshape(batch), "a_et": a_et.reshape(batch), "potential": U.reshape(batch),
        "d_min": d_min.reshape(batch), "closest_pair": pair.reshape(batch), "dls_rates": rates_dls.reshape(batch + (7,))}


def build_observation(
    state: PlantState,
    kin: Kinematics,
    last_action: np.ndarray,
    target_position: np.ndarray,
    target_direction: np.ndarray,
    params: ObservationParams = DEFAULT_OBSERVATION_PARAMS,
    *,
    base_linear_velocity: np.ndarray | None = None,
    base_angular_velocity: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Observation ``(..., OBS_DIM)`` of ``state`` (with its kinematics ``kin``) and a target.

    ``last_action`` ``(..., 7)`` is the joint-rate command being applied (rad/s): the base
    and end-effector velocities are those it produces (Eq. 12), except that measured base
    velocities ``(..., 3)`` in I, where given, replace the model's. Returns the observation
    and the derived quantities ``d_et``, ``a_et``, ``potential``, ``d_min``, ``closest_pair``,
    ``dls_rates``.
    """
    batch = kin.ee_position.shape[:-1]
    inputs, feature_params = _kernel_inputs(batch, state, last_action, target_position, target_direction,
                                            base_linear_velocity, base_angular_velocity, params)

    def rows(x: object, tail: tuple[int, ...]) -> np.ndarray:
        return kernels.rows(x, batch, tail)

    return _kernel_outputs(batch, kernels.observation(
        *inputs, rows(kin.ee_position, (3,)), rows(kin.ee_direction, (3,)), rows(kin.H_base__I, (6, 7)),
        rows(kin.J_gen_E__I, (6, 7)), rows(kin.arm.joint_positions, (9, 3)), rows(kin.arm.joint_axes, (7, 3)),
        feature_params))


def observe(
    state: PlantState,
    arm: ArmKinematicsB,
    last_action: np.ndarray,
    target_position: np.ndarray,
    target_direction: np.ndarray,
    params: ObservationParams = DEFAULT_OBSERVATION_PARAMS,
    *,
    base_linear_velocity: np.ndarray | None = None,
    base_angular_velocity: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """:func:`build_observation` from the B-frame kinematics ``arm`` of ``state`` (batched ``(N, ·)``):
    the same observation and derived quantities, with only what they need moved into I, in one
    compiled call (:func:`plant.kernels.observe_from_B`, whose rows the runtime's fused kernels share)."""
    batch = arm.com.shape[:-1]
    inputs, feature_params = _kernel_inputs(batch, state, last_action, target_position, target_direction,
                                            base_linear_velocity, base_angular_velocity, params)

    def rows(x: object, tail: tuple[int, ...]) -> np.ndarray:
        return kernels.rows(x, batch, tail)

    return _kernel_outputs(batch, kernels.observe_from_B(
        *inputs, rows(arm.link_rotations, (8, 3, 3)), rows(arm.joint_positions, (9, 3)), rows(arm.joint_axes, (7, 3)),
        rows(arm.H_base__B, (6, 7)), rows(arm.J_gen_E__B, (6, 7)), feature_params))


def build_observation_reference(
    state: PlantState,
    kin: Kinematics,
    last_action: np.ndarray,
    target_position: np.ndarray,
    target_direction: np.ndarray,
    params: ObservationParams = DEFAULT_OBSERVATION_PARAMS,
    *,
    base_linear_velocity: np.ndarray | None = None,
    base_angular_velocity: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """NumPy reference of :func:`build_observation`."""
    qd = np.asarray(last_action, dtype=float)
    batch = state.joint_angles.shape[:-1]
    tp = np.broadcast_to(np.asarray(target_position, float), batch + (3,))
    td = np.asarray(target_direction, float)
    td = np.broadcast_to(td / np.linalg.norm(td, axis=-1, keepdims=True), batch + (3,))
    v0, w0 = base_velocity(kin, qd)
    if base_linear_velocity is not None:
        v0 = check_array("base_linear_velocity", base_linear_velocity, (3,))
    if base_angular_velocity is not None:
        w0 = check_array("base_angular_velocity", base_angular_velocity, (3,))
    ve, we = ee_velocity(kin, qd)
    d_et, a_et = task_errors(kin.ee_position, kin.ee_direction, tp, td)
    U = potential(d_et, a_et, params.reward)
    d_pairs, _, _ = pair_distances_reference(kin.arm.joint_positions)
    pair = np.argmin(d_pairs, axis=-1)
    d_min = np.take_along_axis(d_pairs, pair[..., None], axis=-1)[..., 0]
    if params.limits is None:
        rates_dls = dls_rates_reference(kin, tp, td, params.dls)
    else:
        robot = dataclasses.replace(DEFAULT_PARAMS, joint_lower=params.joint_range[0], joint_upper=params.joint_range[1])
        k = int(np.prod(batch))
        flat = PlantState(np.broadcast_to(state.base_position, batch + (3,)).reshape(k, 3),
                          np.broadcast_to(state.base_quaternion_wxyz, batch + (4,)).reshape(k, 4),
                          state.joint_angles.reshape(k, N_JOINTS))  # the reference works on rows (k, ·)
        rates_dls = dls_limits_rates_reference(kinematics(flat, robot), flat.joint_angles, tp.reshape(k, 3),
                                               td.reshape(k, 3), params.limits, robot).reshape(batch + (N_JOINTS,))
    parts = (
        state.base_position, state.base_quaternion_wxyz, v0, w0, state.joint_angles, qd,
        kin.ee_position, kin.ee_direction, ve, we, tp, td, tp - kin.ee_position,
        d_et[..., None], a_et[..., None], U[..., None], d_min[..., None], rates_dls,
    )
    obs = np.concatenate([np.broadcast_to(p, batch + p.shape[-1:]) for p in parts], axis=-1)
    return obs, {"d_et": d_et, "a_et": a_et, "potential": U, "d_min": d_min, "closest_pair": pair,
                 "dls_rates": rates_dls}


@dataclass(frozen=True)
class ObservationParts:
    """What :func:`unpack_observation` reads back from observations ``(k, OBS_DIM)``."""

    state: PlantState
    """The state, ``(k, ...)`` (the quaternion renormalised)."""
    last_action: np.ndarray
    """``(k, 7)`` rad/s."""
    target_position: np.ndarray
    """``(k, 3)`` m."""
    target_direction: np.ndarray
    """``(k, 3)``, unit."""
    blocks: dict[str, np.ndarray]
    """Every block of :data:`OBSERVATION_LAYOUT` by name, ``(k, size)``."""


def unpack_observation(obs: np.ndarray) -> ObservationParts:
    """The inverse of :func:`build_observation`: the state, command and target behind
    observations ``(OBS_DIM,)`` or ``(k, OBS_DIM)``, and every block by name.

    This is what lets a classical baseline sit behind the same estimator and safety filter as
    the learned policy: both see the same observation and nothing else.
    """
    x = check_array("observation", obs, (OBS_DIM,)).reshape(-1, OBS_DIM)
    blocks = {name: x[:, sl] for name, sl in _SLICES.items()}
    q = blocks["base_quaternion_wxyz"]
    state = PlantState(blocks["base_position"], q / np.linalg.norm(q, axis=-1, keepdims=True), blocks["joint_angles"])
    td = blocks["target_direction"]
    return ObservationParts(state, blocks["last_action"], blocks["target_position"],
                            td / np.linalg.norm(td, axis=-1, keepdims=True), blocks)


def with_candidates(obs: np.ndarray, params: ObservationParams, robot: RobotParams = DEFAULT_PARAMS) -> np.ndarray:
    """A choosing policy's input ``(k, params.input_dim)`` from observations ``(k, OBS_DIM)``: each
    observation followed by its ``candidate_rates`` block, the command of
    :func:`plant.controllers.dls_limits_rates` with each of ``params.candidates`` in turn (on the
    state and target the observation carries, the kinematics of ``robot`` and ``params.joint_range``;
    one compiled kernel, :func:`plant.kernels.candidate_rates`). Without candidates: ``obs`` itself.
    The one builder of that block: the runtime, the training and the evaluation all call it."""
    x = check_array("observation", obs, (OBS_DIM,)).reshape(-1, OBS_DIM)
    if not params.candidates:
        return x
    parts = unpack_observation(x)
    kin = kinematics(parts.state, robot)
    n = (x.shape[0],)

    def rows(v: object, tail: tuple[int, ...]) -> np.ndarray:
        return kernels.rows(v, n, tail)

    block = kernels.candidate_rates(
        rows(kin.ee_position, (3,)), rows(kin.ee_direction, (3,)), rows(kin.J_gen_E__I, (6, N_JOINTS)),
        rows(parts.target_position, (3,)), rows(parts.target_direction, (3,)), rows(parts.state.joint_angles, (7,)),
        rows(kin.arm.joint_positions, (9, 3)), rows(kin.arm.joint_axes, (N_JOINTS, 3)), params.candidate_kernel_params)
    return np.concatenate([x, block], axis=1)
