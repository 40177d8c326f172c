"""The safety filter between the policy and the arm: the command actually sent.

In order, for every run of a batch (no loop over runs):

1. **non-finite** proposals (NaN, ±inf anywhere in the row) → stop (zero rates), reported;
2. **joint-rate limits** (:class:`plant.barrier.RateBox`): ``|φ̇| ≤ rate_limit`` (the policy's action limit);
3. **joint-position limits** (:class:`plant.barrier.JointRangeBox`): ``lower + m ≤ φ + dt φ̇ ≤ upper - m``, so that
   no command crosses a limit within the step (a joint already outside may only move back);
4. **self-collision** (:class:`plant.barrier.CollisionBarrier`): for every link pair of Eq. (20)
   closer than ``d_active``, ``ḋ = (∂d/∂φ) φ̇ ≥ -γ' (d - d_safe - d_margin)`` with
   ``γ' = min(γ, 1/dt)`` (so that the linear prediction ``d + dt ḋ`` does not fall below
   ``d_safe + d_margin``).

With an estimate's joint-angle variances ``P`` (a session), each pair's target rises by
``max(0, u_k - d_margin)``, ``u_k = κ √(G_kᵀ diag(P) G_k)``, the exact check below holds the lower
bounds ``d_k - u_k``, and a caution box ``|φ̇| ≤ speed · rate_limit`` (:func:`caution_speed`) slows
or stops the arm on an estimate it cannot trust.

The boxes give bounds ``lo, hi``; the barrier gives half-spaces (the rate and joint-range boxes, the
barrier and their intersection :class:`plant.barrier.SafeRates` live in :mod:`plant.barrier`). Then
three steps:

* :meth:`SafetyFilter._project`: where the box clip of the proposal violates a half-space, the
  barrier's projection onto box ∩ half-spaces (:meth:`plant.barrier.CollisionBarrier.project`:
  Dykstra's iterations, stopped at the first feasible iterate; the Euclidean projection for one
  violated half-space with a box that does not bind), else the box clip;
* :meth:`SafetyFilter._verify`: the exact check. The forward kinematics after the step
  ``φ + dt φ̇`` must give ``d_min ≥ d_safe`` when ``d_min`` is at least ``d_safe`` now, and must
  not decrease ``d_min`` when the state is already inside the unsafe set. ``d_safe`` is the
  contact distance (two link radii): the one distance no command is ever predicted to cross;
  the barrier aims ``d_margin`` above it. The check is skipped where a bound already proves it: a
  joint step ``Δφ_j`` moves every point of the links beyond joint j by at most ``ℓ_j |Δφ_j|``
  (``ℓ_j``: the length of the chain from joint j to the tip), so no distance can fall by more
  than ``Σ_j ℓ_j |Δφ_j|``;
* :meth:`SafetyFilter._back_off`: a command that fails is scaled back by ``backoff_scales``;
  if none passes, the arm stops (zero rates keep every distance unchanged, so a stop always
  passes).

:attr:`SafetyReport.intervened_beyond_rate_clip` is what counts as an intervention.

Production path: :meth:`SafetyFilter.filter_batch` (and the controller, through :meth:`SafetyFilter.filter_rows`
on kernel-ready rows) runs the three steps in one compiled kernel (:func:`plant.kernels.safety_filter`, row
by row); :meth:`SafetyFilter.filter_batch_reference` is the NumPy reference (the methods below) that the
tests hold it to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plant import kernels
from plant.barrier import BarrierHalfSpaces, Bounds, CollisionBarrier, JointRangeBox, RateBox, SafeRates
from plant.collision import PAIR_NAMES, pair_distance_gradients_reference, pair_distances_reference
from plant.kinematics import ArmPoseB, arm_pose_B, arm_pose_B_reference, check_array
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from runtime.config import RuntimeConfig
from runtime.records import maker


def _lower_distance(joint_angles: np.ndarray, unc: np.ndarray, params: RobotParams) -> np.ndarray:
    """``min_k (d_k - unc_k)`` ``(N,)`` at ``joint_angles`` ``(N, 7)`` (the exact forward kinematics)."""
    d, _, _ = pair_distances_reference(arm_pose_B_reference(joint_angles, params).joint_positions)
    return (d - unc).min(axis=-1)


@dataclass(frozen=True)
class SafetyReport:
    """What the filter did, per run ``(N,)``."""

    non_finite: np.ndarray
    """The proposal had NaN or infinity: the arm was stopped."""
    rate_limited: np.ndarray
    """The joint-rate limit clipped the proposal."""
    joint_limited: np.ndarray
    """A joint-position limit clipped the proposal."""
    collision_active: np.ndarray
    """A self-collision barrier constraint changed the command."""
    backed_off: np.ndarray
    """The projected command failed the exact check and was scaled back."""
    stopped: np.ndarray
    """The command sent is zero because no safe command was found (or the proposal was not finite)."""
    d_min: np.ndarray
    """Minimum link distance now (Eq. 20), m."""
    d_min_predicted: np.ndarray
    """Minimum link distance after one step of the command sent, m: from the exact forward
    kinematics where ``predicted_exact``, else first order ``min_k (d_k + dt ∂d_k/∂φ · φ̇)``."""
    predicted_exact: np.ndarray
    """``d_min_predicted`` comes from the exact kinematics (not needed where the bound proves safety)."""
    closest_pair: np.ndarray
    """Index into :data:`plant.collision.PAIR_NAMES` of the closest pair now."""
    change_norm: np.ndarray
    """``‖sent - proposed‖`` in rad/s (non-finite proposal entries counted as 0)."""
    slowed: np.ndarray | None = None
    """The caution box ``|φ̇| ≤ speed · rate_limit`` (an estimate the filter does not fully trust)
    clipped the proposal."""
    d_min_lower: np.ndarray | None = None
    """``min_k (d_k - u_k)`` now, m: the minimum link distance less each pair's uncertainty margin
    ``u_k`` (equal to ``d_min`` for an exact estimate); ``d_min_predicted`` is that lower bound after the step."""
    speed: np.ndarray | None = None
    """The caution factor of the rate box ``(N,)``, in [0, 1] (1: full speed)."""

    @classmethod
    def of_blocks(cls, flags: Any, values: Any, closest: Any) -> SafetyReport:
        """The report from the blocks of :func:`plant.kernels.safety_filter` (rows
        :data:`plant.kernels.SAFETY_FLAGS` and :data:`plant.kernels.SAFETY_VALUES`): ``(8, N)``, ``(5, N)``,
        ``(N,)`` for a batch, or one column of each, ``(8,)``, ``(5,)`` and a scalar, for one run without the
        batch axis."""
        non_finite, rate_limited, joint_limited, collision_active, backed_off, stopped, exact, slowed = flags
        d_min, d_min_predicted, change_norm, d_min_lower, speed = values
        return _new_report(non_finite, rate_limited, joint_limited, collision_active, backed_off, stopped, d_min,
                           d_min_predicted, exact, closest, change_norm, slowed, d_min_lower, speed)

    @property
    def intervened(self) -> np.ndarray:
        """``(N,)``: the command sent differs from the proposal in any way, the plain rate clip
        included (for "the safety filter intervened" see :attr:`intervened_beyond_rate_clip`)."""
        out = self.non_finite | self.rate_limited | self.joint_limited | self.collision_active | self.stopped
        return out if self.slowed is None else out | self.slowed

    @property
    def intervened_beyond_rate_clip(self) -> np.ndarray:
        """``(N,)``: THE definition of "the safety filter intervened": a joint limit, the
        collision barrier, a back-off, a stop or a non-finite proposal changed the command, i.e.
        the command sent is not the plain rate clip of the proposal. Clipping an over-limit
        proposal into ``|φ̇| ≤ rate_limit`` alone is not an intervention: the policy's own
        output layer saturates there. Validation, the HTTP client and the service count this."""
        out = self.non_finite | self.joint_limited | self.collision_active | self.backed_off | self.stopped
        return out if self.slowed is None else out | self.slowed

    def active_constraints(self, i: int = 0) -> list[str]:
        """Names of the constraints that acted on run ``i``."""
        flags = (self.non_finite, self.rate_limited, self.slowed, self.joint_limited, self.collision_active,
                 self.backed_off, self.stopped)
        return [n for n, f in zip(CONSTRAINT_NAMES, flags, strict=True) if f is not None and at_run(f, i)]

    def row(self, i: int = 0) -> dict[str, Any]:
        """Run ``i`` as plain JSON-able values (of a batched report, or of a single run's without the batch axis)."""
        d_min_lower = self.d_min if self.d_min_lower is None else self.d_min_lower
        return {
            "active": self.active_constraints(i), "intervened": bool(at_run(self.intervened, i)),
            "intervened_beyond_rate_clip": bool(at_run(self.intervened_beyond_rate_clip, i)),
            "stopped": bool(at_run(self.stopped, i)), "non_finite_proposal": bool(at_run(self.non_finite, i)),
            "d_min": float(at_run(self.d_min, i)), "d_min_predicted": float(at_run(self.d_min_predicted, i)),
            "predicted_exact": bool(at_run(self.predicted_exact, i)),
            "closest_pair": PAIR_NAMES[int(at_run(self.closest_pair, i))],
            "change_norm": float(at_run(self.change_norm, i)), "d_min_lower": float(at_run(d_min_lower, i)),
            "speed": 1.0 if self.speed is None else float(at_run(self.speed, i)),
        }


CONSTRAINT_NAMES = ("non_finite", "rate_limit", "caution", "joint_limit", "self_collision", "backoff", "stop")
"""The names :meth:`SafetyReport.active_constraints` reports, in its order."""


def at_run(x: Any, i: int) -> Any:
    """Run ``i`` of a per-run value: ``x[i]`` of an ``(N, ...)`` array, ``x`` itself for a single run's scalar
    (a report or result without the batch axis); what ``np.atleast_1d(x)[i]`` gives, at a tenth of its cost."""
    return x[i] if getattr(x, "ndim", 0) else x


_new_report = maker(SafetyReport)


@dataclass(frozen=True)
class _Proposal:
    """The policy's proposal, split by finiteness."""

    rates: np.ndarray
    """The proposal with its non-finite rows set to zero ``(N, 7)`` (what is filtered)."""
    finite_part: np.ndarray
    """The proposal with its non-finite entries set to zero ``(N, 7)`` (what ``change_norm`` compares)."""
    non_finite: np.ndarray
    """``(N,)``: the row has a NaN or an infinity."""

    @classmethod
    def of(cls, proposed: np.ndarray) -> _Proposal:
        finite = np.isfinite(proposed)
        non_finite = ~finite.all(axis=-1)
        if not non_finite.any():
            return cls(proposed, proposed, non_finite)
        return cls(np.where(non_finite[:, None], 0.0, proposed), np.where(finite, proposed, 0.0), non_finite)


@dataclass(frozen=True)
class _Verdict:
    """The one-step check of a command ``(N, 7)``."""

    command: np.ndarray
    d_min_predicted: np.ndarray
    """``(N,)`` m: exact where ``exact``, else the first-order prediction."""
    exact: np.ndarray
    """``(N,)``: checked with the exact forward kinematics."""
    safe: np.ndarray
    """``(N,)``: the command passes (:meth:`SafetyFilter._safe`)."""


def caution_speed(joint_std: np.ndarray, rejection_streak: np.ndarray | None, config: RuntimeConfig) -> np.ndarray:
    """The fraction of the rate limit the filter allows, ``(N,)`` in [0, 1], for an estimate whose
    joints have standard deviations ``joint_std`` ``(N, 7)`` rad and ``rejection_streak`` ``(N, 7)``
    consecutive gate rejections: 1 while every ``σ ≤ caution_std_full``, 0 once some ``σ ≥
    caution_std_stop``, linear in the largest ``σ`` between; at most ``distrust_speed`` while some
    streak reaches ``distrust_rejections`` (the filter does not move the arm fast on an estimate it
    cannot trust)."""
    worst = joint_std.max(axis=-1)
    speed = np.clip((config.caution_std_stop - worst) / (config.caution_std_stop - config.caution_std_full), 0.0, 1.0)
    if rejection_streak is not None:
        distrusted = (rejection_streak >= config.distrust_rejections).any(axis=-1)
        speed = np.where(distrusted, np.minimum(speed, config.distrust_speed), speed)
    return speed


class SafetyFilter:
    """Turns proposed joint rates into the command sent (see the module docstring).

    Built from three constraint objects, a :class:`RateBox`, a :class:`JointRangeBox` and the
    :class:`plant.barrier.CollisionBarrier`; :meth:`filter_batch` then projects, verifies and
    backs off. ``rate_limit`` rad/s and ``dt`` s come from the policy; the rest from ``config``.
    """

    def __init__(self, rate_limit: float, dt: float, config: RuntimeConfig = RuntimeConfig(),
                 params: RobotParams = DEFAULT_PARAMS) -> None:
        if not (rate_limit > 0 and dt > 0):
            raise ValueError(f"rate_limit and dt must be positive, got {rate_limit}, {dt}")
        if config.rate_limit is not None and config.rate_limit > rate_limit:
            raise ValueError(f"RuntimeConfig.rate_limit {config.rate_limit} rad/s exceeds the policy's action "
                             f"limit {rate_limit} rad/s")
        self.rate_limit = float(config.rate_limit if config.rate_limit is not None else rate_limit)
        self.dt = float(dt)
        self.config = config
        self.params = params
        lower, upper = params.joint_limits
        self.rate_box = RateBox(self.rate_limit)
        self.joint_box = JointRangeBox(lower + config.joint_margin, upper - config.joint_margin, self.dt)
        self.barrier = CollisionBarrier(gamma=config.barrier_gamma, d_safe=config.d_safe, d_margin=config.d_margin,
                                        d_active=config.d_active, dt=self.dt)
        self.safe_rates = SafeRates(self.rate_box, self.joint_box, self.barrier)
        # ℓ_j: length of the chain from joint j (2..8) to the tip: links j..8.
        self.chain_length = np.ascontiguousarray(np.cumsum(params.lengths[::-1])[::-1][1:])
        self._lower = np.ascontiguousarray(self.joint_box.lower, dtype=float)
        self._upper = np.ascontiguousarray(self.joint_box.upper, dtype=float)
        self._backoff = np.asarray(config.backoff_scales, dtype=float).reshape(-1)
        self._packed = kernels.packed_params(params)
        self._kappa = float(config.uncertainty_kappa)
        self._caution = np.array([config.caution_std_full, config.caution_std_stop,
                                  float(min(config.distrust_rejections, 2**62)), config.distrust_speed])
        self._zero_var = np.zeros((1, N_JOINTS))
        self._zero_streak = np.zeros((1, N_JOINTS), dtype=np.int64)
        b = self.barrier
        self._kernel_constants = (self.rate_limit, self._lower, self._upper, self.dt, b.rate_gain, b.d_target,
                                  b.d_active, config.d_safe, int(config.projection_iterations), self.chain_length,
                                  self._backoff, self._packed)
        """The filter's constants as :func:`plant.kernels.safety_filter` takes them (fixed at construction)."""

    def __call__(self, proposed: np.ndarray, joint_angles: np.ndarray,
                 arm: ArmPoseB | None = None) -> tuple[np.ndarray, SafetyReport]:
        """``(command, report)`` for proposals ``(N, 7)`` (or ``(7,)``) at ``joint_angles``.

        ``arm``: the B-frame kinematics at ``joint_angles`` if already computed. The command
        has the proposal's shape; the report is always batched ``(N,)``.
        """
        single = np.ndim(proposed) == 1
        u_in = np.atleast_2d(np.asarray(proposed, dtype=float))
        if u_in.ndim != 2 or u_in.shape[1] != N_JOINTS:
            raise ValueError(f"proposed: expected shape (7,) or (N, 7), got {np.shape(proposed)}")
        phi = np.broadcast_to(np.atleast_2d(check_array("joint_angles", joint_angles, (N_JOINTS,))), u_in.shape)
        if arm is None:
            arm = arm_pose_B(phi, self.params)
        cmd, report = self.filter_batch(u_in, phi, arm)
        return (cmd[0] if single else cmd), report

    def filter_batch(self, u_in: np.ndarray, phi: np.ndarray, arm: ArmPoseB, joint_var: np.ndarray | None = None,
                     rejection_streak: np.ndarray | None = None) -> tuple[np.ndarray, SafetyReport]:
        """:meth:`__call__` on already-checked ``(N, 7)`` float arrays (the controller's path); compiled.

        ``joint_var`` ``(N, 7)`` rad²: the variances of the joint-angle estimate ``phi`` (``None``: an
        exact state); each link pair's margin grows by ``κ √(G_kᵀ diag(joint_var) G_k)`` and the rate
        box shrinks by :func:`caution_speed` of them and of ``rejection_streak`` ``(N, 7)`` (the
        gate's consecutive rejections; ``None``: none)."""
        n = u_in.shape[0]
        var = None if joint_var is None else kernels.rows(joint_var, (n,), (N_JOINTS,))
        streak = None if rejection_streak is None else kernels.rows(rejection_streak, (n,), (N_JOINTS,), np.int64)
        cmd, flags, values, closest = self.filter_rows(
            kernels.rows(u_in, (n,), (N_JOINTS,)), kernels.rows(phi, (n,), (N_JOINTS,)),
            kernels.rows(arm.joint_positions, (n,), (9, 3)), kernels.rows(arm.joint_axes, (n,), (N_JOINTS, 3)), var,
            streak)
        return cmd, SafetyReport.of_blocks(flags, values, closest)

    def filter_rows(self, u_in: np.ndarray, phi: np.ndarray, joints: np.ndarray, axes: np.ndarray,
                    joint_var: np.ndarray | None = None, rejection_streak: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`filter_batch` on kernel-ready rows (C-contiguous ``(N, 7)``, ``(N, 9, 3)``, ``(N, 7, 3)``
        float arrays, the streaks int64) as the kernel returns it: ``(command, flags, values, closest_pair)``
        (:func:`plant.kernels.safety_filter`; :meth:`SafetyReport.of_blocks` makes the report)."""
        n = u_in.shape[0]
        return kernels.safety_filter(
            u_in, phi, joints, axes, *self._kernel_constants, self._zeros(n) if joint_var is None else joint_var,
            self._kappa, self._no_streak(n) if rejection_streak is None else rejection_streak, self._caution)

    def _zeros(self, n: int) -> np.ndarray:
        """Zero joint variances ``(n, 7)`` (an exact state); one array kept for a single run (never written)."""
        return self._zero_var if n == 1 else np.zeros((n, N_JOINTS))

    def _no_streak(self, n: int) -> np.ndarray:
        return self._zero_streak if n == 1 else np.zeros((n, N_JOINTS), dtype=np.int64)

    def uncertainty_margins(self, gradients: np.ndarray, joint_var: np.ndarray) -> np.ndarray:
        """``u_k = κ √(G_kᵀ diag(P) G_k)`` ``(N, 9)`` m of distance gradients ``(N, 9, 7)`` and joint variances ``(N, 7)``."""
        return self.config.uncertainty_kappa * np.sqrt((gradients ** 2 * joint_var[:, None, :]).sum(-1))

    def filter_batch_reference(self, u_in: np.ndarray, phi: np.ndarray, arm: ArmPoseB,
                               joint_var: np.ndarray | None = None,
                               rejection_streak: np.ndarray | None = None) -> tuple[np.ndarray, SafetyReport]:
        """NumPy reference of :meth:`filter_batch` (steps :meth:`_project`, :meth:`_verify`, :meth:`_back_off`)."""
        n = u_in.shape[0]
        var = np.zeros((n, N_JOINTS)) if joint_var is None else np.broadcast_to(joint_var, (n, N_JOINTS))
        sp = caution_speed(np.sqrt(var), rejection_streak, self.config)
        proposal = _Proposal.of(u_in)
        rate = self.rate_box.bounds()
        caution = Bounds(-self.rate_limit * sp[:, None], self.rate_limit * sp[:, None])
        box = caution.intersect(self.safe_rates.bounds(phi))  # the caution box lies inside the rate box
        u_rate = rate.clip(proposal.rates)
        u_slow = caution.clip(u_rate)
        u_box = box.clip(u_slow)
        d_pairs, grads = pair_distance_gradients_reference(arm.joint_positions, arm.joint_axes)
        unc = self.uncertainty_margins(grads, var)
        extra = np.maximum(0.0, unc - self.config.d_margin)
        half_spaces = BarrierHalfSpaces(
            d_pairs, grads, -self.barrier.rate_gain * (d_pairs - self.barrier.d_target - extra),
            d_pairs < self.barrier.d_active + extra)
        d_lower = (d_pairs - unc).min(axis=-1)
        cmd, projected = self._project(proposal, u_box, box, half_spaces)
        verdict = self._verify(cmd, phi, half_spaces, d_lower, unc)
        final, backed_off = self._back_off(verdict, phi, d_lower, unc)
        nf = proposal.non_finite
        report = SafetyReport(
            non_finite=nf, rate_limited=(u_rate != proposal.rates).any(axis=-1) & ~nf,
            joint_limited=(u_box != u_slow).any(axis=-1) & ~nf,
            collision_active=(projected | backed_off) & (final.command != u_box).any(axis=-1),
            backed_off=backed_off, stopped=~final.safe | nf, d_min=d_pairs.min(axis=-1),
            d_min_predicted=final.d_min_predicted, predicted_exact=final.exact,
            closest_pair=half_spaces.distances.argmin(axis=-1),
            change_norm=np.sqrt(((final.command - proposal.finite_part) ** 2).sum(axis=-1)),
            slowed=(u_slow != u_rate).any(axis=-1) & ~nf, d_min_lower=d_lower, speed=sp,
        )
        return final.command, report

    def _project(self, proposal: _Proposal, u_box: np.ndarray, box: Bounds,
                 half_spaces: BarrierHalfSpaces) -> tuple[np.ndarray, np.ndarray]:
        """Step 1: the projection onto the box ∩ the barrier (only where the box clip violates a
        half-space; never for a non-finite proposal). Returns ``(command, projected (N,))``."""
        lo, hi = np.asarray(box.lo), np.asarray(box.hi)  # (N, 7): the joint range's bounds are per run
        return self.barrier.project_onto_reference(proposal.rates, u_box, half_spaces, lo, hi,
                                                   self.config.projection_iterations, eligible=~proposal.non_finite)

    def _verify(self, cmd: np.ndarray, phi: np.ndarray, half_spaces: BarrierHalfSpaces,
                d_now: np.ndarray, unc: np.ndarray) -> _Verdict:
        """Step 2: the exact one-step check on the lower bounds ``d_k - u_k`` (``d_now``: their minimum
        now, ``unc`` ``(N, 9)`` the margins ``u_k``), where the displacement bound does not already prove
        the command safe. Its mask is :attr:`_Verdict.safe`."""
        dt, d_safe = self.dt, self.config.d_safe
        d_next = (half_spaces.distances + dt * (half_spaces.gradients @ cmd[:, :, None])[:, :, 0] - unc).min(axis=-1)
        drop_bound = dt * np.abs(cmd) @ self.chain_length  # no distance falls by more than Σ_j ℓ_j |Δφ_j|
        check = np.where(d_now >= d_safe, d_now - drop_bound < d_safe, (cmd != 0).any(axis=-1))
        ok = np.ones_like(check)
        if check.any():
            rows = np.flatnonzero(check)
            d_next[rows] = _lower_distance(phi[rows] + dt * cmd[rows], unc[rows], self.params)
            ok[rows] = self._safe(d_now[rows], d_next[rows])
        return _Verdict(cmd, d_next, check, ok)

    def _back_off(self, verdict: _Verdict, phi: np.ndarray, d_now: np.ndarray,
                  unc: np.ndarray) -> tuple[_Verdict, np.ndarray]:
        """Step 3: scale a failing command back by ``backoff_scales`` (each trial checked exactly),
        else stop the arm (zero rates keep every distance, so a stop is always safe and exact).
        Returns the final verdict (``~safe``: stopped) and the ``backed_off`` mask."""
        backed_off = np.zeros_like(verdict.safe)
        cmd, d_next, ok = verdict.command, verdict.d_min_predicted, verdict.safe
        if not ok.all():
            cmd, d_next, ok = cmd.copy(), d_next.copy(), ok.copy()
            for scale in self.config.backoff_scales:
                rows = np.flatnonzero(~ok)
                trial = scale * cmd[rows]
                d_trial = _lower_distance(phi[rows] + self.dt * trial, unc[rows], self.params)
                good = self._safe(d_now[rows], d_trial)
                passed = rows[good]
                cmd[passed], d_next[passed] = trial[good], d_trial[good]
                backed_off[passed] = ok[passed] = True
                if np.all(ok):
                    break
            cmd[~ok] = 0.0
            d_next[~ok] = d_now[~ok]
        exact = verdict.exact | (cmd == 0).all(axis=-1)  # zero rates: the distances stay exactly as they are
        return _Verdict(cmd, d_next, exact, ok), backed_off

    def _safe(self, d_now: np.ndarray, d_next: np.ndarray) -> np.ndarray:
        d_safe = self.config.d_safe
        return np.where(d_now >= d_safe, d_next >= d_safe, d_next >= d_now)
