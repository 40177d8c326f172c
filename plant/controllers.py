"""Classical controllers on the plant's kinematics (NumPy, batched).

* :func:`dls_rates`: resolved-motion-rate control with the generalized Jacobian
  (Umetani & Yoshida) on the 5-D task — tip position and pointing, roll about the
  pointing axis free — by damped least squares, rates scaled into the limit.

The self-collision barrier and its projection live in :mod:`plant.barrier`.
:func:`dls_rates` runs the compiled kernel of :mod:`plant.kernels` (the 6×6 damped system solved by
Cholesky); :func:`dls_rates_reference` is the NumPy reference the tests hold it to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant import kernels
from plant.dynamics import Kinematics
from plant.kinematics import cross
from plant.params import JOINT_RATE_LIMIT


@dataclass(frozen=True)
class DLSConfig:
    """Gains of the damped-least-squares controller."""

    position_gain: float = 1.0
    """Desired tip velocity per metre of position error, 1/s."""
    pointing_gain: float = 1.0
    """Desired angular rate per radian of pointing error, 1/s."""
    damping: float = 0.05
    """Damping λ of ``J^T (J J^T + λ² E)^{-1}``."""
    qdot_max: float = JOINT_RATE_LIMIT
    """Rates are scaled down uniformly so that none exceeds this, rad/s."""


def dls_rates(
    kin: Kinematics, target_position: np.ndarray, target_direction: np.ndarray, config: DLSConfig = DLSConfig()
) -> np.ndarray:
    """Joint rates ``(..., 7)`` toward the target with the generalized Jacobian ``J_gen_E__I`` (compiled)."""
    batch = kin.ee_position.shape[:-1]

    def rows(x: np.ndarray, tail: tuple[int, ...]) -> np.ndarray:
        return kernels.rows(x, batch, tail)

    out = kernels.dls_rates(rows(kin.ee_position, (3,)), rows(kin.ee_direction, (3,)),
                            rows(kin.J_gen_E__I, (6, 7)), rows(target_position, (3,)), rows(target_direction, (3,)),
                            float(config.position_gain), float(config.pointing_gain), float(config.damping),
                            float(config.qdot_max))
    return out.reshape(batch + (7,))


def dls_rates_reference(
    kin: Kinematics, target_position: np.ndarray, target_direction: np.ndarray, config: DLSConfig = DLSConfig()
) -> np.ndarray:
    """NumPy reference of :func:`dls_rates`."""
    n_e = kin.ee_direction
    n_t = target_direction / np.linalg.norm(target_direction, axis=-1, keepdims=True)
    e_p = target_position - kin.ee_position
    e_w = cross(n_e, n_t)  # rotation axis × sin(a_et): turns n_e toward n_t
    # Roll about n_e is free: keep only the angular rows orthogonal to n_e.
    P = np.eye(3) - n_e[..., :, None] * n_e[..., None, :]
    J = np.concatenate((kin.J_gen_E__I[..., :3, :], P @ kin.J_gen_E__I[..., 3:, :]), axis=-2)
    x = np.concatenate((config.position_gain * e_p, config.pointing_gain * e_w), axis=-1)
    JJt = J @ np.swapaxes(J, -1, -2) + (config.damping**2) * np.eye(6)
    qd = np.einsum("...ji,...j->...i", J, np.linalg.solve(JJt, x[..., None])[..., 0])
    peak = np.max(np.abs(qd), axis=-1, keepdims=True)
    return qd * np.minimum(1.0, config.qdot_max / np.maximum(peak, 1e-12))
