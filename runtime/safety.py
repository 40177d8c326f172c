"""The safety filter between the policy and the arm: the command actually sent.

In order, for every run of a batch (no loop over runs):

1. **non-finite** proposals (NaN, ±inf anywhere in the row) → stop (zero rates), reported;
2. **joint-rate limits**: the box ``|φ̇| ≤ rate_limit`` (the policy's action limit);
3. **joint-position limits**: ``lower + m ≤ φ + dt φ̇ ≤ upper - m``, so that no command crosses a
   limit within the step (a joint already outside may only move back);
4. **self-collision**: for every link pair of Eq. (20) closer than ``d_active``, the barrier
   constraint ``ḋ = (∂d/∂φ) φ̇ ≥ -γ' (d - d_safe - d_margin)`` with ``γ' = min(γ, 1/dt)``
   (so that even the linear prediction ``d + dt ḋ`` stays above ``d_safe + d_margin``).

The command is the Euclidean projection of the proposal onto the intersection of the box
(2, 3) and the barrier half-spaces (4), by Dykstra's alternating projections (exact for one
active pair, converging for several), only for the runs where the clipped proposal violates
a half-space. Then every command is checked exactly: the forward kinematics after the step
``φ + dt φ̇`` must give ``d_min ≥ d_safe`` when ``d_min`` is at least ``d_safe`` now, and must not
decrease ``d_min`` when the state is already inside the unsafe set. The check is skipped where
a bound already proves it: a joint step ``Δφ_j`` moves every point of the links beyond joint j
by at most ``ℓ_j |Δφ_j|`` (``ℓ_j``: the length of the chain from joint j to the tip), so no
distance can fall by more than ``Σ_j ℓ_j |Δφ_j|``. A command that fails is
scaled back by ``backoff_scales``; if none passes, the arm stops (zero rates keep every
distance unchanged, so a stop always passes).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.collision import PAIR_NAMES, pair_distance_gradients, pair_distances
from plant.kinematics import ArmKinematicsB, arm_kinematics_B, check_array
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams
from runtime.config import RuntimeConfig


def _min_distance(joint_angles: np.ndarray, params: RobotParams) -> np.ndarray:
    d, _, _ = pair_distances(arm_kinematics_B(joint_angles, params, jacobians=False).joint_positions)
    return d.min(axis=-1)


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

    @property
    def intervened(self) -> np.ndarray:
        """``(N,)``: the command sent differs from the proposal."""
        return self.non_finite | self.rate_limited | self.joint_limited | self.collision_active | self.stopped

    def active_constraints(self, i: int = 0) -> list[str]:
        """Names of the constraints that acted on run ``i``."""
        names = ("non_finite", "rate_limit", "joint_limit", "self_collision", "backoff", "stop")
        flags = (self.non_finite, self.rate_limited, self.joint_limited, self.collision_active, self.backed_off,
                 self.stopped)
        return [n for n, f in zip(names, flags, strict=True) if np.atleast_1d(f)[i]]

    def row(self, i: int = 0) -> dict[str, Any]:
        """Run ``i`` as plain JSON-able values."""
        at = lambda x: np.atleast_1d(x)[i]  # noqa: E731 (works for a squeezed single-run report too)
        return {
            "active": self.active_constraints(i), "intervened": bool(at(self.intervened)),
            "stopped": bool(at(self.stopped)), "non_finite_proposal": bool(at(self.non_finite)),
            "d_min": float(at(self.d_min)), "d_min_predicted": float(at(self.d_min_predicted)),
            "predicted_exact": bool(at(self.predicted_exact)),
            "closest_pair": PAIR_NAMES[int(at(self.closest_pair))], "change_norm": float(at(self.change_norm)),
        }


def _dykstra(y0: np.ndarray, lo: np.ndarray, hi: np.ndarray, G: np.ndarray, bound: np.ndarray,
             active: np.ndarray, iterations: int) -> np.ndarray:
    """Project ``y0`` ``(M, 7)`` onto ``{lo ≤ x ≤ hi} ∩ {G_k · x ≥ bound_k for active k}``."""
    m = y0.shape[0]
    pairs = [k for k in range(G.shape[1]) if active[:, k].any()]
    gg = np.maximum((G * G).sum(-1), 1e-12)
    x = y0.copy()
    inc = np.zeros((m, len(pairs) + 1, N_JOINTS))
    live = np.ones(m, dtype=bool)  # rows still iterating (a converged row is frozen, so that a
    for _ in range(iterations):  # run's command does not depend on the other runs of the batch)
        xs, incs = x[live], inc[live]
        Gs, bs, acts, ggs = G[live], bound[live], active[live], gg[live]
        for slot, k in enumerate(pairs):
            y = xs + incs[:, slot]
            s = (Gs[:, k] * y).sum(-1) - bs[:, k]
            step = np.where(acts[:, k] & (s < 0), s / ggs[:, k], 0.0)
            xs = y - step[:, None] * Gs[:, k]
            incs[:, slot] = y - xs
        y = xs + incs[:, -1]
        xs = np.clip(y, lo[live], hi[live])
        incs[:, -1] = y - xs
        x[live], inc[live] = xs, incs
        slack = (Gs * xs[:, None, :]).sum(-1) - bs
        converged = ~np.any(acts & (slack < -1e-10), axis=-1)
        live[np.flatnonzero(live)[converged]] = False
        if not live.any():
            break
    return x


class SafetyFilter:
    """Turns proposed joint rates into the command sent (see the module docstring).

    ``rate_limit`` rad/s and ``dt`` s come from the policy; the rest from ``config``.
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
        self.lower = lower + config.joint_margin
        self.upper = upper - config.joint_margin
        self.d_target = config.d_safe + config.d_margin
        self.gamma = min(config.barrier_gamma, 1.0 / self.dt)
        # ℓ_j: length of the chain from joint j (2..8) to the tip: links j..8.
        self.chain_length = np.cumsum(params.lengths[::-1])[::-1][1:]

    def __call__(self, proposed: np.ndarray, joint_angles: np.ndarray,
                 arm: ArmKinematicsB | None = None) -> tuple[np.ndarray, SafetyReport]:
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
            arm = arm_kinematics_B(phi, self.params, jacobians=False)
        cmd, report = self.filter_batch(u_in, phi, arm)
        return (cmd[0] if single else cmd), report

    def filter_batch(self, u_in: np.ndarray, phi: np.ndarray, arm: ArmKinematicsB) -> tuple[np.ndarray, SafetyReport]:
        """:meth:`__call__` on already-checked ``(N, 7)`` float arrays (the controller's path)."""
        cfg, dt = self.config, self.dt
        finite = np.isfinite(u_in)
        non_finite = ~finite.all(axis=-1)
        any_non_finite = bool(non_finite.any())
        u = np.where(non_finite[:, None], 0.0, u_in) if any_non_finite else u_in
        u_finite = np.where(finite, u_in, 0.0) if any_non_finite else u_in
        lim = self.rate_limit
        lo = np.maximum(-lim, np.minimum((self.lower - phi) / dt, 0.0))
        hi = np.minimum(lim, np.maximum((self.upper - phi) / dt, 0.0))
        u_rate = np.clip(u, -lim, lim)
        u_box = np.clip(u_rate, lo, hi)
        rate_limited = (u_rate != u).any(axis=-1)
        joint_limited = (u_box != u_rate).any(axis=-1)
        # Barrier half-spaces of the close link pairs (Eq. 20 distances, gradients via the Jacobians).
        d, G = pair_distance_gradients(arm.joint_positions, arm.joint_axes)
        d_now = d.min(axis=-1)
        closest = d.argmin(axis=-1)
        bound = -self.gamma * (d - self.d_target)
        active = d < cfg.d_active
        slack = (G @ u_box[:, :, None])[:, :, 0] - bound
        project = (active & (slack < -1e-12)).any(axis=-1) & ~non_finite
        cmd = u_box.copy()
        if project.any():
            rows = np.flatnonzero(project)
            cmd[rows] = _dykstra(u[rows], lo[rows], hi[rows], G[rows], bound[rows], active[rows],
                                 cfg.projection_iterations)
        # Exact one-step check where the displacement bound does not prove safety; back off, then stop.
        d_next = (d + dt * (G @ cmd[:, :, None])[:, :, 0]).min(axis=-1)
        drop_bound = dt * np.abs(cmd) @ self.chain_length
        check = np.where(d_now >= cfg.d_safe, d_now - drop_bound < cfg.d_safe, (cmd != 0).any(axis=-1))
        exact = check.copy()
        ok = np.ones_like(check)
        if check.any():
            rows = np.flatnonzero(check)
            d_next[rows] = _min_distance(phi[rows] + dt * cmd[rows], self.params)
            ok[rows] = self._safe(d_now[rows], d_next[rows])
        backed_off = np.zeros_like(ok)
        if not ok.all():
            for scale in cfg.backoff_scales:
                rows = np.flatnonzero(~ok)
                trial = scale * cmd[rows]
                d_trial = _min_distance(phi[rows] + dt * trial, self.params)
                good = self._safe(d_now[rows], d_trial)
                cmd[rows[good]] = trial[good]
                d_next[rows[good]] = d_trial[good]
                backed_off[rows[good]] = True
                ok[rows[good]] = True
                if np.all(ok):
                    break
        stopped = ~ok | non_finite
        if not ok.all():
            cmd[~ok] = 0.0
            d_next[~ok] = d_now[~ok]  # zero rates leave every distance unchanged
        exact |= (cmd == 0).all(axis=-1)  # zero rates: the distances stay exactly as they are
        changed = (cmd != u_box).any(axis=-1)
        report = SafetyReport(
            non_finite=non_finite, rate_limited=rate_limited & ~non_finite, joint_limited=joint_limited & ~non_finite,
            collision_active=(project | backed_off) & changed, backed_off=backed_off, stopped=stopped,
            d_min=d_now, d_min_predicted=d_next, predicted_exact=exact, closest_pair=closest,
            change_norm=np.sqrt(((cmd - u_finite) ** 2).sum(axis=-1)),
        )
        return cmd, report

    def _safe(self, d_now: np.ndarray, d_next: np.ndarray) -> np.ndarray:
        d_safe = self.config.d_safe
        return np.where(d_now >= d_safe, d_next >= d_safe, d_next >= d_now)
