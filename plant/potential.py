"""Artificial potential field and rewards (Eqs. 17, 18, 21, 22) and the task errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    d_collision: float = 0.1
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
    n_t = target_direction / np.linalg.norm(target_direction, axis=-1, keepdims=True)
    n_e = ee_direction / np.linalg.norm(ee_direction, axis=-1, keepdims=True)
    # atan2 of |cross| and dot is accurate near 0 and π (arccos is not).
    c = (n_e * n_t).sum(-1)
    s = np.linalg.norm(np.cross(n_e, n_t), axis=-1)
    return d_et, np.arctan2(s, c)


def potential(d_et: np.ndarray, a_et: np.ndarray, p: RewardParams = DEFAULT_REWARD) -> np.ndarray:
    """Eq. (17): ``U = -K_d d_et + K_a / ((d_et + 1)(a_et + 1))``, ``a_et`` in rad."""
    return -p.K_d * d_et + p.K_a / ((d_et + 1.0) * (a_et + 1.0))


def collision_penalty(d_min: np.ndarray, p: RewardParams = DEFAULT_REWARD) -> np.ndarray:
    """Eq. (21): ``r_d`` from the minimum link distance ``d_min`` (m)."""
    d = np.asarray(d_min, dtype=float)
    mid = -1.0 / (p.k1 * d * d + p.k2)
    return np.where(d <= p.d_collision, p.collision_penalty_value, np.where(d <= p.d_warning, mid, 0.0))


def is_success(d_et: np.ndarray, a_et: np.ndarray, d_tol: float = 0.05, a_tol: float = np.deg2rad(1.0)) -> np.ndarray:
    """Section 4.2's criterion: ``d_et`` < 0.05 m and ``a_et`` < 1°."""
    return (np.asarray(d_et) < d_tol) & (np.asarray(a_et) < a_tol)
