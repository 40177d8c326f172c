"""The closed loop: a controller drives a plant, step by step, for a batch of runs at once.

Every step, for all runs still going: the plant's true state is measured (with the
errors of :mod:`validation.noise`), the controller answers with joint rates, the plant
advances by ``dt``, and the run is judged on the *true* state:

* ``success`` — :class:`plant.potential.SuccessCriterion` (``d_et < 0.05 m`` and ``a_et < 1°``,
  paper Section 4.2); the run ends;
* ``collision`` — minimum link distance ``≤ SAFE_DISTANCE = 0.1 m`` (Eq. 20); the run ends
  (configurable);
* ``stuck`` — the applied command was exactly zero for ``stuck_steps`` steps in a row, all on
  the same measurement, without success: the controller is in a fixed point (the state never
  changes again, nor what the controller sees), e.g. the APF planner in a local maximum of U.
  A stop on measurements that change (the safety filter's caution stop while a noisy estimate
  settles) is not stuck: the run goes on;
* ``timeout`` — ``max_steps`` steps (paper: 8000 = 240 s) without any of the above.

Where one step meets several, :class:`Outcome` says which one counts.

The plant and the controller are both batched: one NumPy plant call and one controller
call per step for all active runs, so a 1000-run Monte Carlo costs about as many Python
iterations as one run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, NamedTuple

import numpy as np

from plant.collision import min_link_distance
from plant.dynamics import PlantState
from plant.kinematics import ArmPoseB, TurnTracker, quat_rotate_body, quat_to_rotation, rotate_vector
from plant.params import (
    CONTROL_DT,
    N_JOINTS,
    PAPER_BASE_POSITION,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
    SAFE_DISTANCE,
)
from plant.potential import DEFAULT_SUCCESS, SuccessCriterion, task_errors
from validation.noise import NoiseConfig, camera_view, draw_attitude_errors, draw_joint_error_rows, draw_joint_errors
from validation.pipeline import LoopController, Measurement
from validation.plants import BatchPlant, arm_of


@dataclass(frozen=True)
class LoopConfig:
    """Settings of a closed-loop campaign (defaults: the paper's)."""

    dt: float = CONTROL_DT
    """Step length, s (Section 4.1)."""
    max_steps: int = 8000
    """A run that has not converged after this many steps times out (Section 4.1: 240 s)."""
    success: SuccessCriterion = DEFAULT_SUCCESS
    """When a run has reached the target (Section 4.2: ``d_et < 0.05`` m and ``a_et < 1°``)."""
    d_collision: float = SAFE_DISTANCE
    """Links at or closer than this are in contact, m (Eq. 21)."""
    stop_on_collision: bool = True
    """A self-collision ends the run (as a failure)."""
    stuck_steps: int = 10
    """A run whose applied command is exactly zero this many steps in a row, on the same measured joint
    angles, is ``stuck``."""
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

    def targets(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The target point ``(n, 3)`` and unit direction ``(n, 3)`` of every run."""
        td = np.asarray(self.target_direction, float)
        return np.tile(np.asarray(self.target_position, float), (n, 1)), np.tile(td / np.linalg.norm(td), (n, 1))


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
    final_state: PlantState | None = None
    """The true plant state of every run ``(n, ·)`` where it ended (its last step); a campaign merged from shards
    has its shards' in order."""

    @property
    def controller_us_per_step(self) -> float:
        """Controller compute per run and step, µs (batched: amortised over the active runs)."""
        return 1e6 * self.controller_s / max(self.run_steps, 1)


class TrueErrors(NamedTuple):
    """What the judge reads from true states ``(k, ...)``."""

    d_et: np.ndarray
    """Distance from the tip to the target point, ``(k,)`` m."""
    a_et: np.ndarray
    """Angle between the pointing vector and the target direction, ``(k,)`` rad."""
    d_min: np.ndarray
    """Minimum link distance (Eq. 20), ``(k,)`` m."""


def true_errors(state: PlantState, arm: ArmPoseB, target_position: np.ndarray,
                target_direction: np.ndarray) -> TrueErrors:
    """``d_et``, ``a_et`` and ``d_min`` of true states ``(k, ...)`` with their B-frame pose ``arm``."""
    R_I_B = quat_to_rotation(state.base_quaternion_wxyz)
    p_E__I = state.base_position + rotate_vector(R_I_B, arm.ee_position)
    d_et, a_et = task_errors(p_E__I, rotate_vector(R_I_B, arm.ee_direction), target_position, target_direction)
    d_min, _ = min_link_distance(arm.joint_positions)
    return TrueErrors(d_et, a_et, d_min)


class Outcome(Enum):
    """How a run ended.

    Precedence: where one step meets several events, the first of ``collision``, ``stuck``,
    ``success`` counts (:meth:`of_step`); the outcome of a run is that of the last step that
    had an event (only a run that goes on after a collision, ``stop_on_collision=False``, can
    have two). A run still going after ``max_steps`` times out, unless it collided.
    """

    COLLISION = "collision"
    STUCK = "stuck"
    SUCCESS = "success"
    TIMEOUT = "timeout"

    @classmethod
    def of_step(cls, collision: np.ndarray, stuck: np.ndarray, success: np.ndarray) -> np.ndarray:
        """The event of each run in one step, ``(k,)`` object array of :class:`Outcome` or ``None``."""
        event = np.full(np.shape(success), None, dtype=object)
        undecided = np.ones(np.shape(success), dtype=bool)
        for outcome, happened in ((cls.COLLISION, collision), (cls.STUCK, stuck), (cls.SUCCESS, success)):
            event[undecided & happened] = outcome  # the first in this order wins
            undecided &= ~happened
        return event


TRACE_FIELDS: tuple[str, ...] = ("time", "d_et", "a_et", "d_min", "base_position", "base_rpy_deg", "joint_angles")
"""Keys of every trace (see :attr:`LoopResult.traces`)."""


@dataclass
class _Trace:
    """The time history of one traced run, one entry per step."""

    rows: dict[str, list[Any]] = field(default_factory=lambda: {k: [] for k in TRACE_FIELDS})

    def append(self, **values: Any) -> None:
        for k, v in values.items():
            self.rows[k].append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.array(v) for k, v in self.rows.items()}


@dataclass
class RunTracker:
    """Everything the harness keeps per run of a campaign of ``n`` runs: the judged errors now,
    the closest link distance so far, the counters, the outcome, the traces of the first
    ``config.trace_runs`` runs.

    Built from the start state; :meth:`update` after every plant step with the runs it
    advanced; :meth:`finish` when the loop ends; then :meth:`records` and :meth:`traces`.
    """

    config: LoopConfig
    starts: np.ndarray
    """Start joint angles ``(n, 7)`` rad."""
    start: PlantState
    """The true start state ``(n, ...)`` (copied)."""
    errors: TrueErrors
    """The judged errors of every run now, ``(n,)`` each (updated in place)."""

    def __post_init__(self) -> None:
        n = self.starts.shape[0]
        self.start = PlantState(*(np.array(a, dtype=float) for a in (self.start.base_position,
                                 self.start.base_quaternion_wxyz, self.start.joint_angles)))
        self.errors = TrueErrors(*(np.array(a, dtype=float) for a in self.errors))
        self.min_d = self.errors.d_min.copy()
        self.turn = TurnTracker(self.start.base_quaternion_wxyz)
        """How far each run's base has turned from its start attitude."""
        self.steps = np.zeros(n, dtype=np.int64)
        self.interventions = np.zeros(n, dtype=np.int64)
        self.zero_run = np.zeros(n, dtype=np.int64)
        """Consecutive steps with an exactly zero command on the measurement of the run's first such step."""
        self.zero_measured = np.full((n, self.starts.shape[1]), np.nan)
        """The measured joint angles when the current run of zero commands began."""
        at_target = self.config.success.met(self.errors.d_et, self.errors.a_et)
        self.outcome = np.full(n, None, dtype=object)
        """Per run: the :class:`Outcome` so far, ``None`` while nothing has happened."""
        self.outcome[at_target] = Outcome.SUCCESS
        self.active = ~at_target
        """Per run: still going."""
        self.joint_offset: np.ndarray | None = None
        """``(n, 7)`` rad: the runtime's learnt joint-angle offset after each run's last step, where the controller
        reports one (:attr:`validation.pipeline.StepOutput.joint_offset`); ``None`` where it does not."""
        self.base_inertia_error: np.ndarray | None = None
        """``(n, 3)``: with it, the base's principal moments' relative error learnt from the attitude."""
        self.attitude_refused: np.ndarray | None = None
        """``(n,)`` bool: with it, the runtime refused the run the attitude's offset (its limit)."""
        self._traces = [_Trace() for _ in range(min(n, self.config.trace_runs))]
        self._trace(np.arange(len(self._traces)), self.start, np.arange(len(self._traces)))

    def update(self, idx: np.ndarray, state: PlantState, errors: TrueErrors, rates: np.ndarray,
               intervened: np.ndarray, measured: np.ndarray,
               learnt: tuple[np.ndarray | None, ...] = (None, None, None)) -> None:
        """Runs ``idx`` ``(k,)`` took one step under ``rates`` ``(k, 7)`` to ``state`` ``(k, ...)``
        with ``errors``; ``intervened`` ``(k,)``: the safety filter acted beyond the rate clip;
        ``measured`` ``(k, 7)``: the joint angles the controller was given for this step; ``learnt``: the
        runtime's joint-angle offset ``(k, 7)``, base moments' error ``(k, 3)`` and whether it refused the attitude's
        offset ``(k,)`` after it, where reported."""
        cfg = self.config
        offset, inertia, refused = learnt
        if offset is not None and inertia is not None:
            n = self.starts.shape[0]
            if self.joint_offset is None or self.base_inertia_error is None or self.attitude_refused is None:
                self.joint_offset, self.base_inertia_error = np.zeros((n, 7)), np.zeros((n, 3))
                self.attitude_refused = np.zeros(n, dtype=bool)
            self.joint_offset[idx], self.base_inertia_error[idx] = offset, inertia
            if refused is not None:
                self.attitude_refused[idx] = refused
        self.steps[idx] += 1
        self.interventions[idx] += np.asarray(intervened, dtype=bool)
        zero = np.all(rates == 0.0, axis=-1)
        same = np.all(measured == self.zero_measured[idx], axis=-1)  # NaN (none yet, a dropout) is never the same
        held = zero & (self.zero_run[idx] > 0) & same
        self.zero_run[idx] = np.where(held, self.zero_run[idx] + 1, zero.astype(np.int64))
        began = zero & ~held
        self.zero_measured[idx[began]] = measured[began]
        for now, new in zip(self.errors, errors, strict=True):
            now[idx] = new
        self.min_d[idx] = np.minimum(self.min_d[idx], errors.d_min)
        self.turn.update(idx, state.base_quaternion_wxyz)
        success = cfg.success.met(errors.d_et, errors.a_et)
        collision = errors.d_min <= cfg.d_collision
        stuck = (self.zero_run[idx] >= cfg.stuck_steps) & ~success
        happened = collision | stuck | success
        self.outcome[idx[happened]] = Outcome.of_step(collision, stuck, success)[happened]
        done = success | stuck | (collision & cfg.stop_on_collision)
        self.active[idx[done]] = False
        traced = np.flatnonzero(idx < len(self._traces))
        self._trace(idx[traced], state, traced)

    def _trace(self, runs: np.ndarray, state: PlantState, rows: np.ndarray) -> None:
        """Append the current values of ``runs`` (their states: rows ``rows`` of ``state``)."""
        rpy = quat_to_rpy_deg(state.base_quaternion_wxyz[rows])
        e = self.errors
        for j, (i, r) in enumerate(zip(runs, rows, strict=True)):
            self._traces[i].append(time=self.steps[i] * self.config.dt, d_et=e.d_et[i], a_et=e.a_et[i],
                                   d_min=e.d_min[i], base_position=state.base_position[r].copy(),
                                   base_rpy_deg=rpy[j], joint_angles=state.joint_angles[r].copy())

    def finish(self) -> None:
        """The loop has ended: runs still going time out, unless they collided."""
        self.outcome[self.active & (self.outcome != Outcome.COLLISION)] = Outcome.TIMEOUT

    def records(self, final: PlantState) -> list[dict[str, Any]]:
        """One record per run (the keys of :data:`validation.report.RECORD_FIELDS` but ``label``)."""
        collided = self.min_d <= self.config.d_collision
        att = np.rad2deg(self.turn.net)
        dpos = np.linalg.norm(final.base_position - self.start.base_position, axis=-1)
        peak = np.rad2deg(self.turn.peak)
        records = []
        for i in range(self.starts.shape[0]):
            ok = self.outcome[i] is Outcome.SUCCESS and not collided[i]
            records.append({
                "run": i,
                "start_joint_angles": [float(v) for v in self.starts[i]],
                "success": bool(ok),
                "outcome": self.outcome[i].value,
                "self_collision": bool(collided[i]),
                "time_to_converge_s": float(self.steps[i] * self.config.dt) if ok else None,
                "final_d_et_m": float(self.errors.d_et[i]),
                "final_a_et_deg": float(np.rad2deg(self.errors.a_et[i])),
                "min_link_distance_m": float(self.min_d[i]),
                "base_position_change_m": float(dpos[i]),
                "base_attitude_change_deg": float(att[i]),
                "peak_base_attitude_change_deg": float(peak[i]),
                "safety_interventions": int(self.interventions[i]),
                "steps": int(self.steps[i]),
            })
            if self.joint_offset is not None and self.base_inertia_error is not None \
                    and self.attitude_refused is not None:
                records[-1] |= {"final_joint_offset_deg": [float(v) for v in np.rad2deg(self.joint_offset[i])],
                                "final_base_inertia_error": [float(v) for v in self.base_inertia_error[i]],
                                "attitude_refused": bool(self.attitude_refused[i])}
        return records

    def traces(self) -> list[dict[str, np.ndarray]]:
        """The time histories of the traced runs (see :attr:`LoopResult.traces`)."""
        return [t.arrays() for t in self._traces]


def quat_to_rpy_deg(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (x-y-z Tait–Bryan, R = Rz Ry Rx) of ``q_IB`` in degrees, ``(..., 3)``."""
    w, x, y, z = (q_wxyz[..., i] for i in range(4))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.rad2deg(np.stack((roll, pitch, yaw), axis=-1))


def _checked_starts(starts: np.ndarray) -> np.ndarray:
    starts = np.asarray(starts, dtype=float)
    if starts.ndim != 2 or starts.shape[1] != N_JOINTS or not np.all(np.isfinite(starts)):
        raise ValueError(f"starts: expected finite joint angles of shape (n, {N_JOINTS}), got {starts.shape}")
    return starts


def _measure(state: PlantState, idx: np.ndarray, errors: np.ndarray, valid: np.ndarray) -> Measurement:
    """What the controller sees of runs ``idx``: the true base, the joint angles plus ``errors``."""
    return Measurement(state.base_position[idx].copy(), state.base_quaternion_wxyz[idx].copy(),
                       state.joint_angles[idx] + errors[idx], valid[idx])


def _add_camera(meas: Measurement, noise: NoiseConfig, rng: np.random.Generator, state: PlantState,
                idx: np.ndarray, tp: np.ndarray, td: np.ndarray) -> None:
    """The hand camera's view of runs ``idx`` (:func:`validation.noise.camera_view`) into ``meas``."""
    sub = state.take(idx)
    meas.target_position_E, meas.target_direction_E, meas.camera_seen = camera_view(
        noise, rng, sub, arm_of(sub, None), tp, td)
    meas.camera_std = (max(noise.camera_position_std, 1e-6), max(np.deg2rad(noise.camera_direction_std_deg), 1e-6))


def run_closed_loop(
    controller: LoopController,
    plant: BatchPlant,
    starts: np.ndarray,
    noise: NoiseConfig = NoiseConfig(),
    seed: int = 0,
    config: LoopConfig = LoopConfig(),
    targets: tuple[np.ndarray, np.ndarray] | None = None,
    shard_of: tuple[int, int] | None = None,
) -> LoopResult:
    """Run every start ``(n, 7)`` in closed loop until it ends; see the module docstring.

    The measurement errors of every step are drawn for all ``n`` runs, active or not, so that
    a run's errors do not depend on when the others end. ``targets``: each run's target point and
    unit direction, ``(n, 3)`` each (default: ``config``'s for all). ``shard_of=(first, total)``: these
    runs are runs ``first..first+n-1`` of a campaign of ``total`` runs, and see that campaign's
    measurement errors (:func:`validation.noise.draw_joint_error_rows`; :mod:`validation.distributed`).
    """
    starts = _checked_starts(starts)
    n = starts.shape[0]
    rng = np.random.default_rng(seed)
    camera_rng = np.random.default_rng((seed, 1))  # its own stream: the joint errors stay those of the seed
    attitude_rng = np.random.default_rng((seed, 2))  # the attitude sensor's, likewise
    tp, td = config.targets(n) if targets is None else (np.asarray(targets[0], float), np.asarray(targets[1], float))
    first, total = (0, n) if shard_of is None else shard_of
    t_wall = time.perf_counter()
    plant.reset(starts, np.asarray(config.base_position, float))
    controller.reset(n, tp, td)
    s0 = plant.state
    tracker = RunTracker(config, starts, s0, true_errors(s0, arm_of(s0, None), tp, td))
    controller_s, loop_steps = 0.0, 0
    for k in range(config.max_steps):
        idx = np.flatnonzero(tracker.active)
        if idx.size == 0:
            break
        loop_steps += 1
        errors = draw_joint_errors(noise, rng, n) if shard_of is None else \
            draw_joint_error_rows(noise, rng, total, first, n)
        meas = _measure(plant.state, idx, *errors)
        att = draw_attitude_errors(noise, attitude_rng, total)  # drawn in an outage too: the stream stays aligned
        if not noise.attitude_measured(k * config.dt):
            meas.base_quaternion_wxyz = None  # an outage: the runtime predicts the attitude
        elif att is not None:
            meas.base_quaternion_wxyz = quat_rotate_body(plant.state.base_quaternion_wxyz[idx], att[first + idx])
        if noise.camera:
            _add_camera(meas, noise, camera_rng, plant.state, idx, tp[idx], td[idx])
        t0 = time.perf_counter()
        out = controller.step(idx, meas)
        controller_s += time.perf_counter() - t0
        rates = np.asarray(out.rates, dtype=float)
        new, arm = plant.step(idx, rates)
        tracker.update(idx, new, true_errors(new, arm_of(new, arm), tp[idx], td[idx]), rates, out.intervened,
                       meas.joint_angles, (out.joint_offset, out.base_inertia_error, out.attitude_refused))
    wall = time.perf_counter() - t_wall
    final = plant.state
    plant.close()
    controller.close()
    tracker.finish()
    return LoopResult(tracker.records(final), tracker.traces(), wall, controller_s, int(tracker.steps.sum()),
                      loop_steps, final_state=final.take(np.arange(n)))
