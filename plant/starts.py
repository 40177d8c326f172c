"""Start distributions of the task: the one place that says where an episode starts.

Every set draws joint angles (joints 2..8) uniformly in ``[low, high]`` and keeps a draw by
rejection (vectorised) while it meets the set's conditions; the base starts at rest at
``base_position`` with identity attitude, so the tip's start position is
``base_position + p_E__B(φ)``.

| set | joints | kept while | what it is for |
|---|---|---|---|
| ``random`` | ±π/2 | ``d_min > 0.2 m`` | the paper's random starts (Section 4.1) |
| ``near-collision`` | ±π | ``0.20 < d_min < 0.26 m`` | starts near self-collision: none of ``random`` has ``d_min`` below 0.283 m, such starts need joints 3 or 7 beyond ±π/2 |
| ``beyond`` | ±π | ``d_min > 0.2 m`` and some joint of 2..7 beyond ±π/2 | starts that reach into the joint range beyond ±π/2, where the limits at ±π bind |
| ``far`` | ±π/2 | ``d_min > 0.2 m`` and ``d_et ≥ 3.0 m`` | the tip far from the target (about the farthest 10 % of ``random``) |

``mixed`` draws every start from one of the four, chosen uniformly at random.

The ``d_min > 0.2 m`` rejection keeps starts out of the collision penalty's range (Eq. 21
acts below 0.2 m). It never rejects a start of ``random`` (no start in ±π/2 comes closer than
0.283 m) and is what keeps the wider sets out of contact.

:func:`sample` is the entry point (``sample("far", 500, rng)``); :data:`START_SETS` names the sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.collision import min_link_distance
from plant.kinematics import arm_pose_B
from plant.params import DEFAULT_PARAMS, N_JOINTS, PAPER_BASE_POSITION, PAPER_TARGET_POSITION, RobotParams


@dataclass(frozen=True)
class StartDistribution:
    """One start distribution: uniform joint angles, kept by rejection while they meet every condition."""

    low: float = -np.pi / 2
    """Joint angles are drawn uniformly in ``[low, high]``, rad (within the joint limits ±π)."""
    high: float = np.pi / 2
    """Upper end of the uniform draw, rad."""
    d_min_low: float = 0.2
    """Kept while ``d_min > d_min_low``, m."""
    d_min_high: float = np.inf
    """Kept while ``d_min < d_min_high``, m."""
    beyond: float | None = None
    """Kept only where some joint of 2..7 has ``|φ| > beyond``, rad (``None``: no condition)."""
    d_et_min: float = 0.0
    """Kept while the tip is at least this far from the target, m."""

    def __post_init__(self) -> None:
        rules = {
            "low": (-np.pi <= self.low < self.high, "in [-π, high)"), "high": (self.high <= np.pi, "<= π"),
            "d_min_high": (self.d_min_high > self.d_min_low, "> d_min_low"),
            "beyond": (self.beyond is None or 0 <= self.beyond < max(-self.low, self.high), "None or in [0, max(-low, high))"),
            "d_et_min": (self.d_et_min >= 0, ">= 0"),
        }
        bad = [f"{name} = {getattr(self, name)!r} (must be {rule})" for name, (ok, rule) in rules.items() if not ok]
        if bad:
            raise ValueError(f"StartDistribution: {'; '.join(bad)}")

    def keep(self, q: np.ndarray, params: RobotParams = DEFAULT_PARAMS,
             base_position: np.ndarray | tuple[float, ...] = PAPER_BASE_POSITION,
             target_position: np.ndarray | tuple[float, ...] = PAPER_TARGET_POSITION) -> np.ndarray:
        """``(M,)`` bool: the draws ``q`` ``(M, 7)`` that meet every condition."""
        arm = arm_pose_B(q, params)
        d, _ = min_link_distance(arm.joint_positions)
        ok = (d > self.d_min_low) & (d < self.d_min_high)
        if self.beyond is not None:
            ok &= (np.abs(q[:, :6]) > self.beyond).any(axis=-1)
        if self.d_et_min > 0:
            tip = np.asarray(base_position, float) + arm.ee_position
            ok &= np.linalg.norm(tip - np.asarray(target_position, float), axis=-1) >= self.d_et_min
        return np.asarray(ok)

    def sample(self, count: int, rng: np.random.Generator, params: RobotParams = DEFAULT_PARAMS,
               base_position: np.ndarray | tuple[float, ...] = PAPER_BASE_POSITION,
               target_position: np.ndarray | tuple[float, ...] = PAPER_TARGET_POSITION,
               max_draws: int = 10_000_000) -> np.ndarray:
        """``count`` starts ``(count, 7)`` rad (rejection in batches of ``max(2 × missing, 8)``).

        ``ValueError`` if ``max_draws`` draws do not give ``count`` starts (conditions that
        (almost) nothing meets).
        """
        if count < 0:
            raise ValueError(f"count: expected >= 0 starts, got {count}")
        out = np.empty((0, N_JOINTS))
        drawn = 0
        while out.shape[0] < count:
            if drawn >= max_draws:
                raise ValueError(f"{self}: {max_draws} draws gave only {out.shape[0]} of {count} starts")
            m = max(2 * (count - out.shape[0]), 8)
            q = rng.uniform(self.low, self.high, size=(m, N_JOINTS))
            drawn += m
            out = np.concatenate((out, q[self.keep(q, params, base_position, target_position)]))
        return out[:count]


START_DISTRIBUTIONS: dict[str, StartDistribution] = {
    "random": StartDistribution(),
    "near-collision": StartDistribution(-np.pi, np.pi, d_min_high=0.26),
    "beyond": StartDistribution(-np.pi, np.pi, beyond=np.pi / 2),
    "far": StartDistribution(d_et_min=3.0),
}
"""The start sets by name (module docstring)."""
START_SETS = (*START_DISTRIBUTIONS, "mixed")
"""Names accepted wherever a start set is chosen (``EnvConfig.start_set``, ``--starts``)."""


def distribution(name: str) -> StartDistribution:
    """The set called ``name`` (one of :data:`START_DISTRIBUTIONS`)."""
    if name not in START_DISTRIBUTIONS:
        raise ValueError(f"start set: expected one of {list(START_DISTRIBUTIONS)}, got {name!r}")
    return START_DISTRIBUTIONS[name]


def sample(name: str, count: int, rng: np.random.Generator, params: RobotParams = DEFAULT_PARAMS,
           base_position: np.ndarray | tuple[float, ...] = PAPER_BASE_POSITION,
           target_position: np.ndarray | tuple[float, ...] = PAPER_TARGET_POSITION) -> np.ndarray:
    """``count`` starts ``(count, 7)`` of the set ``name`` (one of :data:`START_SETS`); ``mixed``
    picks each start's set uniformly, then draws the starts of each set together."""
    if name != "mixed":
        return distribution(name).sample(count, rng, params, base_position, target_position)
    if count < 0:
        raise ValueError(f"count: expected >= 0 starts, got {count}")
    names = list(START_DISTRIBUTIONS)
    pick = rng.integers(len(names), size=count)
    out = np.empty((count, N_JOINTS))
    for i, n in enumerate(names):
        rows = np.flatnonzero(pick == i)
        out[rows] = START_DISTRIBUTIONS[n].sample(rows.size, rng, params, base_position, target_position)
    return out
