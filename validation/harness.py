"""The closed loop: a controller drives a plant, step by step, for a batch of runs at once.

Every step, for all runs still going: the plant's true state is measured (with the
errors of :mod:`validation.noise`), the controller answers with joint rates, the plant
advances by ``dt``, and the run is judged on the *true* state:

* ``success`` — ``d_et < 0.05 m`` and ``a_et < 1°`` (paper, Section 4.2); the run ends;
* ``collision`` — minimum link distance ``≤ 0.1 m`` (Eq. 20); the run ends (configurable);
* ``stuck`` — the applied command was exactly zero for ``stuck_steps`` steps in a row
  without success (with exact measurements the state then never changes again: the
  controller is in a fixed point, e.g. the APF planner in a local maximum of U);
* ``timeout`` — ``max_steps`` steps (paper: 8000 = 240 s) without any of the above.

The plant and the controller are both batched: one NumPy plant call and one controller
call per step for all active runs, so a 1000-run Monte Carlo costs about as many Python
iterations as one run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant.collision import min_link_distance
from plant.dynamics import PlantState
from plant.kinematics import ArmKinematicsB, quat_multiply, quat_to_rotation, rotation_angle_of_quat
from plant.params import PAPER_BASE_POSITION, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from plant.potential import task_errors
from validation.noise import NoiseConfig, draw_joint_errors
from validation.pipeline import LoopController, Measurement
from validation.plants import BatchPlant, arm_of


@dataclass(frozen=True)
class LoopConfig:
    """Settings of a closed-loop campaign (defaults: the paper's)."""

    dt: float = 0.03
    """Step length, s (Section 4.1)."""
    max_steps: int = 8000
    """A run that has not converged after this many steps times out (Section 4.1: 240 s)."""
    success_distance: float = 0.05
    """Success needs ``d_et`` below this, m (Section 4.2)."""
    success_angle: float = float(np.deg2rad(1.0))
    """... and ``a_et`` below this, rad (Section 4.2)."""
    d_collision: float = 0.1
    """Links at or closer than this are in contact, m (Eq. 21)."""
    stop_on_collision: bool = True
    """A self-collision ends the run (as a failure)."""
    stuck_steps: int = 10
    """A run whose applied command is exactly zero this many steps in a row is ``stuck``."""
    target_position: tuple[float, float, float] = PAPER_TARGET_POSITION
    """Target point in I, m (Section 4.1)."""
    target_direction: tuple[float, float, float] = PAPER_TARGET_DIRECTION
    """Target pointing vector in I (Section 4.1)."""
    base_position: tuple[float, float, float] = PAPER_BASE_POSITION
    """Base CoM at the start (Table 3), m; the base starts at rest with identity attitude."""
    trace_runs: int = 8
    """Full time histories are kept for the first this-many runs (for the plots)."""

    def __post_init__(self) -> None:
        if not (self.dt > 0 and self.max_steps > 0 and self.stuck_steps > 0):
            raise ValueError("dt, max_steps and stuck_steps must be positive")


@dataclass
class LoopResult:
    """Outcome of a campaign: one record per run, time histories of the traced runs."""

    records: list[dict[str, Any]]
    traces: list[dict[str, np.ndarray]]
    """Per traced run: ``time`` (s), ``d_et`` (m), ``a_et`` (rad), ``d_min`` (m),
    ``base_position`` (T, 3) m, ``base_rpy_deg`` (T, 3), ``joint_angles`` (T, 7) rad."""
    wall_s: float
    """Wall-clock time of the whole loop, s."""
    controller_s: float
    """Time spent inside the controller, s."""
    run_steps: int
    """Sum of the steps of all runs."""
    loop_steps: int
    """Iterations of the batched loop (the longest run's steps)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def controller_us_per_step(self) -> float:
        """Controller compute per run and step, µs (batched: amortised over the active runs)."""
        return 1e6 * self.controller_s / max(self.run_steps, 1)


def true_errors(state: PlantState, arm: ArmKinematicsB, target_position: np.ndarray,
                target_direction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``d_et`` (m), ``a_et`` (rad) and ``d_min`` (m) of true states ``(k, ...)``."""
    R = quat_to_rotation(state.base_quaternion_wxyz)
    p_e = state.base_position + np.einsum("kab,kb->ka", R, arm.ee_position)
    n_e = np.einsum("kab,kb->ka", R, arm.ee_direction)
    d_et, a_et = task_errors(p_e, n_e, target_position, target_direction)
    d_min, _ = min_link_distance(arm.joint_positions)
    return d_et, a_et, d_min


def quat_to_rpy_deg(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (x-y-z Tait–Bryan, R = Rz Ry Rx) of ``q_IB`` in degrees, ``(..., 3)``."""
    w, x, y, z = (q_wxyz[..., i] for i in range(4))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.rad2deg(np.stack((roll, pitch, yaw), axis=-1))


def run_closed_loop(
    controller: LoopController,
    plant: BatchPlant,
    starts: np.ndarray,
    noise: NoiseConfig = NoiseConfig(),
    seed: int = 0,
    config: LoopConfig = LoopConfig(),
) -> LoopResult:
    """Run every start ``(n, 7)`` in closed loop until it ends; see the module docstring."""
    starts = np.asarray(starts, dtype=float)
    if starts.ndim != 2 or starts.shape[1] != 7 or not np.all(np.isfinite(starts)):
        raise ValueError(f"starts: expected finite joint angles of shape (n, 7), got {starts.shape}")
    n = starts.shape[0]
    rng = np.random.default_rng(seed)
    tp = np.tile(np.asarray(config.target_position, float), (n, 1))
    td = np.asarray(config.target_direction, float)
    td = np.tile(td / np.linalg.norm(td), (n, 1))
    t_wall = time.perf_counter()
    plant.reset(starts, np.asarray(config.base_position, float))
    controller.reset(n, tp, td)
    s0 = plant.state
    start_position = s0.base_position.copy()
    start_quat = s0.base_quaternion_wxyz.copy()
    d_et, a_et, d_min = true_errors(s0, arm_of(s0, None), tp, td)
    min_d = d_min.copy()
    steps = np.zeros(n, dtype=np.int64)
    interventions = np.zeros(n, dtype=np.int64)
    zero_run = np.zeros(n, dtype=np.int64)
    reason = np.array([""] * n, dtype=object)
    success = (d_et < config.success_distance) & (a_et < config.success_angle)
    reason[success] = "success"
    active = ~success
    n_trace = min(n, config.trace_runs)
    hist: list[list[np.ndarray]] = [[] for _ in range(n_trace)]

    def record_trace(state: PlantState, which: np.ndarray) -> None:
        rpy = quat_to_rpy_deg(state.base_quaternion_wxyz[which])
        for j, i in enumerate(which):
            hist[i].append(np.concatenate((
                [steps[i] * config.dt, d_et[i], a_et[i], d_min[i]],
                state.base_position[i], rpy[j], state.joint_angles[i])))

    record_trace(s0, np.arange(n_trace))
    controller_s = 0.0
    loop_steps = 0
    for _ in range(config.max_steps):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        loop_steps += 1
        err, valid = draw_joint_errors(noise, rng, n)
        s = plant.state
        meas = Measurement(s.base_position[idx].copy(), s.base_quaternion_wxyz[idx].copy(),
                           s.joint_angles[idx] + err[idx], valid[idx])
        t0 = time.perf_counter()
        out = controller.step(idx, meas)
        controller_s += time.perf_counter() - t0
        rates = np.asarray(out.rates, dtype=float)
        new, arm = plant.step(idx, rates)
        steps[idx] += 1
        interventions[idx] += np.asarray(out.intervened, dtype=bool)
        zero_run[idx] = np.where(np.all(rates == 0.0, axis=-1), zero_run[idx] + 1, 0)
        de, ae, dm = true_errors(new, arm_of(new, arm), tp[idx], td[idx])
        d_et[idx], a_et[idx], d_min[idx] = de, ae, dm
        min_d[idx] = np.minimum(min_d[idx], dm)
        ok = (de < config.success_distance) & (ae < config.success_angle)
        hit = dm <= config.d_collision
        stuck = (zero_run[idx] >= config.stuck_steps) & ~ok
        reason[idx[ok]] = "success"
        reason[idx[stuck]] = "stuck"
        reason[idx[hit]] = "collision"
        done = ok | (hit & config.stop_on_collision) | stuck
        active[idx[done]] = False
        record_trace(plant.state, idx[idx < n_trace])
    wall = time.perf_counter() - t_wall
    final = plant.state
    for owner in (plant, controller):
        close = getattr(owner, "close", None)
        if close is not None:
            close()
    timed_out = active & (reason != "collision")
    reason[timed_out] = "timeout"
    collided = min_d <= config.d_collision
    conj = start_quat * np.array([1.0, -1.0, -1.0, -1.0])
    att = np.rad2deg(rotation_angle_of_quat(quat_multiply(final.base_quaternion_wxyz, conj)))
    dpos = np.linalg.norm(final.base_position - start_position, axis=-1)
    records = []
    for i in range(n):
        ok_i = reason[i] == "success" and not collided[i]
        records.append({
            "run": i,
            "start_joint_angles": [float(v) for v in starts[i]],
            "success": bool(ok_i),
            "outcome": str(reason[i]),
            "self_collision": bool(collided[i]),
            "time_to_converge_s": float(steps[i] * config.dt) if ok_i else None,
            "final_d_et_m": float(d_et[i]),
            "final_a_et_deg": float(np.rad2deg(a_et[i])),
            "min_link_distance_m": float(min_d[i]),
            "base_position_change_m": float(dpos[i]),
            "base_attitude_change_deg": float(att[i]),
            "safety_interventions": int(interventions[i]),
            "steps": int(steps[i]),
        })
    traces = []
    for i in range(n_trace):
        h = np.array(hist[i])
        traces.append({"time": h[:, 0], "d_et": h[:, 1], "a_et": h[:, 2], "d_min": h[:, 3],
                       "base_position": h[:, 4:7], "base_rpy_deg": h[:, 7:10], "joint_angles": h[:, 10:17]})
    return LoopResult(records, traces, wall, controller_s, int(steps.sum()), loop_steps)
