"""The self-collision barrier and the projection onto it (NumPy only, batched over runs).

The one implementation: the runtime's safety filter (:mod:`runtime.safety`), the training
teacher and the baselines all use it.

**Barrier** (a constraint object in the style of mink's limits: it returns its half-spaces).
For every link pair k of Eq. (20) closer than ``d_active``, the distance rate
``ḋ_k = G_k · φ̇`` (``G_k = ∂d_k/∂φ``, :func:`plant.collision.pair_distance_gradients`) must
satisfy

    ``G_k · φ̇ ≥ bound_k = -γ' (d_k - d_safe - d_margin)``,   ``γ' = min(γ, 1/dt)``,

so that the linear prediction ``d_k + dt ḋ_k`` never falls below ``d_safe + d_margin`` from above
(and, below it, only moves back up). ``d_safe`` is the contact distance (two link radii,
:data:`plant.params.SAFE_DISTANCE`); the margin :data:`plant.params.BARRIER_MARGIN` is room for
the estimation error and the curvature of ``d(φ)`` that the linear prediction leaves out.

**Projection.** :meth:`CollisionBarrier.project` moves joint rates into the box
``lo ≤ φ̇ ≤ hi`` ∩ the active half-spaces by Dykstra's alternating projections (pairs in order,
then the box), stopping a row at the first iterate that satisfies every active half-space.
That iterate is the Euclidean projection when one half-space is violated and the box does not
bind (the closed form ``φ̇ + max(0, b - g·φ̇) g / |g|²``); where the box binds or several pairs
act it is a feasible point that may lie farther from the proposal than the projection (the
iterations stop before Dykstra's corrections have converged). A row whose box-clipped rates
already satisfy every active half-space gets the box clip itself (a row inside both comes back
unchanged); only the other rows iterate, and each row stops on its own, so that its result does
not depend on the other rows of the batch.

**Boxes and the combined projection.** :class:`RateBox` (``|φ̇| ≤ limit``) and
:class:`JointRangeBox` (``lower ≤ φ + dt φ̇ ≤ upper``) give per-joint rate :class:`Bounds`;
:class:`SafeRates` intersects both and projects onto box ∩ barrier — the one projection that the
runtime's safety filter (:mod:`runtime.safety`) and the joint-range-aware controller
(:func:`plant.controllers.dls_limits_rates`) share.

Shapes: ``N`` runs first; rates ``(N, 7)``, the 9 pairs of :data:`plant.params.LINK_PAIRS`.

Production path: :meth:`CollisionBarrier.project_onto` runs the compiled kernel
:func:`plant.kernels.project_onto` (row by row, the same Dykstra iterations);
:meth:`CollisionBarrier.project_onto_reference` and :func:`dykstra` are the NumPy reference the
tests hold it to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from plant import kernels
from plant.collision import pair_distance_gradients
from plant.kinematics import ArmPoseB
from plant.params import BARRIER_MARGIN, CONTROL_DT, N_JOINTS, SAFE_DISTANCE

FEASIBLE_TOL = kernels.FEASIBLE_TOL
"""A row needs projecting when its box-clipped rates violate an active half-space by more than
this (rad/s · m/rad = m/s)."""
CONVERGED_TOL = kernels.CONVERGED_TOL
"""Dykstra stops iterating a row once no active half-space is violated by more than this."""
PROJECTION_ITERATIONS = 60
"""Dykstra sweeps per row of the projection onto the rate box and the barrier half-spaces (at most)."""


@dataclass(frozen=True)
class BarrierHalfSpaces:
    """The barrier's half-spaces ``G_k · φ̇ ≥ bound_k`` at one batch of configurations."""

    distances: np.ndarray
    """Pair distances ``d_k`` of Eq. (20), ``(N, 9)``, m."""
    gradients: np.ndarray
    """``G_k = ∂d_k/∂φ``, ``(N, 9, 7)``, m/rad: ``ḋ = G @ φ̇``."""
    bound: np.ndarray
    """``-γ' (d_k - d_safe - d_margin)``, ``(N, 9)``, m/s."""
    active: np.ndarray
    """The pair is constrained (``d_k < d_active``), ``(N, 9)`` bool."""

    def slack(self, rates: np.ndarray) -> np.ndarray:
        """``G_k · φ̇ - bound_k`` ``(N, 9)`` of rates ``(N, 7)``: ≥ 0 where the half-space holds."""
        return (self.gradients @ rates[:, :, None])[:, :, 0] - self.bound

    def violated(self, rates: np.ndarray, tol: float = FEASIBLE_TOL) -> np.ndarray:
        """``(N,)``: some active half-space is violated by more than ``tol``."""
        return np.asarray((self.active & (self.slack(rates) < -tol)).any(axis=-1))

    def take(self, rows: np.ndarray) -> BarrierHalfSpaces:
        """The half-spaces of the runs ``rows`` only."""
        return BarrierHalfSpaces(self.distances[rows], self.gradients[rows], self.bound[rows], self.active[rows])


@dataclass(frozen=True)
class CollisionBarrier:
    """The self-collision barrier (module docstring) and the projection onto it.

    ``CollisionBarrier(dt=env.config.dt).project(rates, arm, -qmax, qmax)``: a command within
    the rate box near ``rates`` that keeps every close link pair off its barrier.
    """

    gamma: float = 1.0
    """γ of ``ḋ ≥ -γ (d - d_safe - d_margin)``, 1/s (capped at ``1/dt``)."""
    d_safe: float = SAFE_DISTANCE
    """Contact distance of two links, m (two link radii)."""
    d_margin: float = BARRIER_MARGIN
    """The barrier aims at ``d_safe + d_margin``, m."""
    d_active: float = 0.3
    """Pairs farther apart than this are not constrained, m."""
    dt: float = CONTROL_DT
    """Control step over which the command is held, s."""

    def __post_init__(self) -> None:
        rules = {
            "gamma": (self.gamma > 0, "> 0"), "d_safe": (self.d_safe > 0, "> 0"),
            "d_margin": (self.d_margin >= 0, ">= 0"), "dt": (self.dt > 0, "> 0"),
            "d_active": (self.d_active > self.d_safe + self.d_margin, "> d_safe + d_margin"),
        }
        bad = [f"{name} = {getattr(self, name)!r} (must be {rule})" for name, (ok, rule) in rules.items() if not ok]
        if bad:
            raise ValueError(f"CollisionBarrier: {'; '.join(bad)}")

    @property
    def d_target(self) -> float:
        """``d_safe + d_margin``, m: the distance the barrier aims at."""
        return self.d_safe + self.d_margin

    @property
    def rate_gain(self) -> float:
        """``γ' = min(γ, 1/dt)``, 1/s."""
        return min(self.gamma, 1.0 / self.dt)

    def half_spaces(self, arm: ArmPoseB) -> BarrierHalfSpaces:
        """The half-spaces at the configurations of ``arm`` (B-frame pose, ``(N, ...)``)."""
        d, G = pair_distance_gradients(arm.joint_positions, arm.joint_axes)
        return BarrierHalfSpaces(d, G, -self.rate_gain * (d - self.d_target), d < self.d_active)

    def project(self, rates: np.ndarray, arm: ArmPoseB, lo: np.ndarray | float, hi: np.ndarray | float,
                iterations: int = PROJECTION_ITERATIONS) -> np.ndarray:
        """``rates`` ``(N, 7)`` moved into ``lo ≤ φ̇ ≤ hi`` ∩ the barrier, ``(N, 7)`` (module docstring:
        the box clip where that is feasible, else Dykstra's first feasible iterate).

        ``lo``, ``hi``: rad/s, broadcastable to ``(N, 7)``, with ``lo ≤ 0 ≤ hi`` (zero rates are in
        the box). ``iterations``: at most this many Dykstra sweeps per row.
        """
        u = np.asarray(rates, dtype=float)
        if u.ndim != 2 or u.shape[1] != N_JOINTS:
            raise ValueError(f"rates: expected shape (N, 7), got {u.shape}")
        lo_n, hi_n = np.broadcast_to(lo, u.shape), np.broadcast_to(hi, u.shape)
        return self.project_onto(u, np.clip(u, lo_n, hi_n), self.half_spaces(arm), lo_n, hi_n, iterations)[0]

    @staticmethod
    def project_onto(rates: np.ndarray, clipped: np.ndarray, half_spaces: BarrierHalfSpaces, lo: np.ndarray,
                     hi: np.ndarray, iterations: int = PROJECTION_ITERATIONS,
                     eligible: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`project` with the half-spaces and the box clip ``clipped`` already computed (compiled).

        All arrays ``(N, ...)``. ``eligible`` ``(N,)``: only these rows may be projected (the
        others get ``clipped``). Returns ``(command (N, 7), projected (N,))``: a new array, and
        the rows that needed the projection.
        """
        n = np.shape(clipped)[0]

        def rows(x: np.ndarray, tail: tuple[int, ...], dtype: type = np.float64) -> np.ndarray:
            return kernels.rows(x, (n,), tail, dtype)

        ok = np.ones(n, dtype=bool) if eligible is None else rows(eligible, (), np.bool_)
        hs = half_spaces
        return kernels.project_onto(rows(rates, (N_JOINTS,)), rows(clipped, (N_JOINTS,)),
                                    rows(hs.gradients, hs.gradients.shape[1:]), rows(hs.bound, hs.bound.shape[1:]),
                                    rows(hs.active, hs.active.shape[1:], np.bool_), rows(lo, (N_JOINTS,)),
                                    rows(hi, (N_JOINTS,)), int(iterations), ok)

    @staticmethod
    def project_onto_reference(rates: np.ndarray, clipped: np.ndarray, half_spaces: BarrierHalfSpaces,
                               lo: np.ndarray, hi: np.ndarray, iterations: int = PROJECTION_ITERATIONS,
                               eligible: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """NumPy reference of :meth:`project_onto`."""
        projected = half_spaces.violated(clipped)
        if eligible is not None:
            projected &= eligible
        command = clipped.copy()
        if projected.any():
            rows = np.flatnonzero(projected)
            command[rows] = dykstra(rates[rows], lo[rows], hi[rows], half_spaces.take(rows), iterations)
        return command, projected


class Bounds(NamedTuple):
    """Per-joint rate bounds ``lo ≤ φ̇ ≤ hi``, rad/s (floats or arrays broadcastable to ``(N, 7)``)."""

    lo: np.ndarray | float
    hi: np.ndarray | float

    def clip(self, rates: np.ndarray) -> np.ndarray:
        """``rates`` clipped into the bounds."""
        return np.clip(rates, self.lo, self.hi)

    def intersect(self, other: Bounds) -> Bounds:
        """Both bounds at once."""
        return Bounds(np.maximum(self.lo, other.lo), np.minimum(self.hi, other.hi))


@dataclass(frozen=True)
class RateBox:
    """The joint-rate limit ``|φ̇| ≤ limit`` (rad/s), a constraint object giving its bounds."""

    limit: float

    def bounds(self) -> Bounds:
        return Bounds(-self.limit, self.limit)


@dataclass(frozen=True, eq=False)
class JointRangeBox:
    """The joint range at the end of the step, ``lower ≤ φ + dt φ̇ ≤ upper`` (rad, ``(7,)``);
    a joint already outside may only move back (its bounds keep zero rates)."""

    lower: np.ndarray
    upper: np.ndarray
    dt: float

    def bounds(self, joint_angles: np.ndarray) -> Bounds:
        """The rate bounds ``(N, 7)`` at ``joint_angles`` ``(N, 7)``."""
        return Bounds(np.minimum((self.lower - joint_angles) / self.dt, 0.0),
                      np.maximum((self.upper - joint_angles) / self.dt, 0.0))


@dataclass(frozen=True, eq=False)
class SafeRates:
    """The rate box ∩ the joint-range box ∩ the self-collision barrier, and the projection onto it.

    ``SafeRates.of(rate_limit, dt, barrier, lower, upper)`` for the joint range ``[lower, upper]``
    (rad, ``(7,)``, already shrunk by any margin).
    """

    rate_box: RateBox
    joint_box: JointRangeBox
    barrier: CollisionBarrier

    @classmethod
    def of(cls, rate_limit: float, barrier: CollisionBarrier, lower: np.ndarray, upper: np.ndarray) -> SafeRates:
        """The set at the barrier's ``dt``; ``lower < upper`` rad ``(7,)``, ``rate_limit > 0`` rad/s."""
        lo, hi = np.asarray(lower, dtype=float).reshape(-1), np.asarray(upper, dtype=float).reshape(-1)
        if lo.shape != (N_JOINTS,) or hi.shape != (N_JOINTS,) or not np.all(lo < hi):
            raise ValueError(f"SafeRates: expected joint limits lower < upper of shape (7,), got {lo} and {hi}")
        if not rate_limit > 0:
            raise ValueError(f"SafeRates: rate_limit must be > 0 rad/s, got {rate_limit!r}")
        return cls(RateBox(float(rate_limit)), JointRangeBox(lo, hi, barrier.dt), barrier)

    def bounds(self, joint_angles: np.ndarray) -> Bounds:
        """Both boxes at ``joint_angles`` ``(N, 7)``: arrays ``(N, 7)`` rad/s."""
        b = self.rate_box.bounds().intersect(self.joint_box.bounds(joint_angles))
        return Bounds(np.asarray(b.lo), np.asarray(b.hi))

    def project(self, rates: np.ndarray, joint_angles: np.ndarray, arm: ArmPoseB,
                iterations: int = PROJECTION_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
        """``rates`` ``(N, 7)`` moved into the set at ``joint_angles`` ``(N, 7)`` (B-frame pose ``arm``):
        the box clip where it satisfies the barrier, else :meth:`CollisionBarrier.project_onto`
        (compiled). Returns ``(command (N, 7), projected (N,))``."""
        u = np.asarray(rates, dtype=float)
        if u.ndim != 2 or u.shape[1] != N_JOINTS:
            raise ValueError(f"rates: expected shape (N, 7), got {u.shape}")
        box = self.bounds(np.broadcast_to(joint_angles, u.shape))
        lo, hi = np.broadcast_to(box.lo, u.shape), np.broadcast_to(box.hi, u.shape)
        return self.barrier.project_onto(u, np.clip(u, lo, hi), self.barrier.half_spaces(arm), lo, hi, iterations)


def _half_space_sweep(x: np.ndarray, increments: np.ndarray, hs: BarrierHalfSpaces, gg: np.ndarray,
                      pairs: list[int]) -> np.ndarray:
    """One Dykstra pass over the half-spaces ``pairs`` in order; updates ``increments`` in place."""
    for slot, k in enumerate(pairs):
        y = x + increments[:, slot]
        s = (hs.gradients[:, k] * y).sum(-1) - hs.bound[:, k]
        step = np.where(hs.active[:, k] & (s < 0), s / gg[:, k], 0.0)
        x = y - step[:, None] * hs.gradients[:, k]
        increments[:, slot] = y - x
    return x


def _box_step(x: np.ndarray, increment: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Dykstra step onto the box: ``(x, increment)`` after it."""
    y = x + increment
    x = np.clip(y, lo, hi)
    return x, y - x


def _feasible(x: np.ndarray, hs: BarrierHalfSpaces) -> np.ndarray:
    """``(M,)``: ``x`` violates no active half-space by more than :data:`CONVERGED_TOL`."""
    slack = (hs.gradients * x[:, None, :]).sum(-1) - hs.bound
    return ~np.any(hs.active & (slack < -CONVERGED_TOL), axis=-1)


def dykstra(start: np.ndarray, lo: np.ndarray, hi: np.ndarray, half_spaces: BarrierHalfSpaces,
            iterations: int) -> np.ndarray:
    """Dykstra's iterations from ``start`` ``(M, 7)`` toward ``{lo ≤ x ≤ hi} ∩ {G_k · x ≥ bound_k, active k}``.

    Each sweep projects onto the active half-spaces in pair order, then onto the box (whose
    clip therefore always holds). A row is frozen at its first iterate that is feasible
    (:func:`_feasible`), so that it does not depend on the other rows, and is left where it is
    after ``iterations`` sweeps. The frozen iterate is feasible but, where the box binds or
    several pairs act, not always the Euclidean projection (see the module docstring).
    """
    m = start.shape[0]
    pairs = [k for k in range(half_spaces.gradients.shape[1]) if half_spaces.active[:, k].any()]
    gg = np.maximum((half_spaces.gradients * half_spaces.gradients).sum(-1), 1e-12)
    x = start.copy()
    increments = np.zeros((m, len(pairs) + 1, N_JOINTS))  # one per half-space, the last the box's
    live = np.ones(m, dtype=bool)
    for _ in range(iterations):
        hs, inc = half_spaces.take(live), increments[live]
        xs = _half_space_sweep(x[live], inc, hs, gg[live], pairs)
        xs, inc[:, -1] = _box_step(xs, inc[:, -1], lo[live], hi[live])
        x[live], increments[live] = xs, inc
        live[np.flatnonzero(live)[_feasible(xs, hs)]] = False
        if not live.any():
            break
    return x
