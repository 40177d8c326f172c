"""Artificial potential field and rewards (Eqs. 17, 18, 21, 22) and the task errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.kinematics import angle_between
from plant.params import SAFE_DISTANCE


@dataclass(frozen=True)
class RewardParams:
    """Coefficients of the potential field and the self-collision penalty."""

    K_d: float = 10.0
    """Distance weight of Eq. (17)."""
    K_a: float = 100.0
    """Alignment weight of Eq. (17)."""
    k1: float = 2000.0
    """Penalty coefficient of Eq. (21), 1/m^2."""
    k2: float = 20.0
    """Penalty coefficient of Eq. (21)."""
    d_collision: float = SAFE_DISTANCE
    """Minimum safety distance of Eq. (21), m: at or below it the links are in contact."""
    d_warning: float = 0.2
    """Safety threshold of Eq. (21), m: above it there is no penalty."""
    collision_penalty_value: float = -0.1
    """Penalty of Eq. (21) at or below ``d_collision``."""


DEFAULT_REWARD = RewardParams()


def task_errors(
    ee_position: np.ndarray, ee_direction: np.ndarray, target_position: np.ndarray, target_direction: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``d_et`` (m) and ``a_et`` (rad) of Section 3.1: distance to the target point and the
    angle between the end-effector's pointing vector and the target vector."""
    d_et = np.linalg.norm(ee_position - target_position, axis=-1)
    return d_et, angle_between(ee_direction, target_direction)


def potential(d_et: np.ndarray, a_et: np.ndarray, p: RewardParams = DEFAULT_REWARD) -> np.ndarray:
    """Eq. (17): ``U = -K_d d_et + K_a / ((d_et + 1)(a_et + 1))``, ``a_et`` in rad."""
    return -p.K_d * d_et + p.K_a / ((d_et + 1.0) * (a_et + 1.0))


def shaping_reward(U_prev: np.ndarray, U: np.ndarray, shaping_gamma: float = 1.0) -> np.ndarray:
    """Eq. (18): ``r = γ_s U_{t+1} - U_t`` (``γ_s = 1`` in the paper; the discount gives
    potential-based shaping, Ng et al. 1999)."""
    return shaping_gamma * np.asarray(U) - np.asarray(U_prev)


def collision_penalty(d_min: np.ndarray, p: RewardParams = DEFAULT_REWARD) -> np.ndarray:
    """Eq. (21): ``r_d`` from the minimum link distance ``d_min`` (m)."""
    d = np.asarray(d_min, dtype=float)
    mid = -1.0 / (p.k1 * d * d + p.k2)
    return np.where(d <= p.d_collision, p.collision_penalty_value, np.where(d <= p.d_warning, mid, 0.0))


@dataclass(frozen=True)
class SuccessCriterion:
    """Section 4.2's success criterion: the tip within ``distance`` of the target point and its
    pointing vector within ``angle`` of the target direction. The one criterion of the env, the
    runtime's ``done`` flag, the evaluator and the validation harness."""

    distance: float = 0.05
    """Success when ``d_et`` is below this, m (Section 4.2)."""
    angle: float = float(np.deg2rad(1.0))
    """... and ``a_et`` below this, rad (Section 4.2: 1°)."""

    def __post_init__(self) -> None:
        if not (self.distance > 0 and 0 < self.angle <= np.pi):
            raise ValueError(f"SuccessCriterion: distance must be > 0 m and angle in (0, π] rad, "
                             f"got distance={self.distance}, angle={self.angle}")

    def met(self, d_et: np.ndarray, a_et: np.ndarray) -> np.ndarray:
        """``d_et < distance`` and ``a_et < angle``, elementwise."""
        return (np.asarray(d_et) < self.distance) & (np.asarray(a_et) < self.angle)


DEFAULT_SUCCESS = SuccessCriterion()
