"""Robot parameters of the 7-DOF free-floating space manipulator (paper Table 1).

The paper's Figure 1 (the geometry) is not in its text, so the geometry below is a
modelling assumption, stated in the README:

* link 1 (a fixed offset link) is mounted at the centre of the base's +y face;
* in the reference configuration (all joint angles 0) the arm is stretched straight
  along +y of the base frame B;
* joint axes in the reference configuration: j2 = z, j3 = x, j4 = y (upper-arm roll),
  j5 = x (elbow), j6 = y, j7 = x, j8 = y (end-effector roll);
* every link is a cylinder of radius 0.05 m along its own axis, centre of mass at
  mid-length (a_j = b_j = L_j / 2 along the link axis).

All link frames coincide with the base frame in the reference configuration, so a
link's inertia expressed in the reference frame has its axial moment (Table 1's I_z)
on the y axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

N_LINKS = 8
"""Links 1..8; link 1 is fixed to the base."""
N_JOINTS = 7
"""Revolute joints 2..8 (joint 1 is fixed)."""
JOINT_NUMBERS = tuple(range(2, 2 + N_JOINTS))
"""The paper's number of each joint: ``joint_angles[..., i]`` is joint ``JOINT_NUMBERS[i]`` (2: the shoulder)."""

LINK_PAIRS = ((1, 4), (1, 5), (1, 6), (1, 7), (1, 8), (2, 8), (3, 8), (4, 8), (5, 8))
"""Link pairs of Eq. (20) (Table 2) whose distance is checked, 1-based link numbers."""

_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def _vec(name: str) -> tuple[float, float, float]:
    return _AXES[name]


@dataclass(frozen=True)
class RobotParams:
    """Constant model of the robot (Table 1 plus the geometry assumptions above)."""

    base_mass: float = 3000.0
    """Base mass m_0 in kg (Table 1)."""
    base_inertia_diag: tuple[float, float, float] = (835.0, 835.0, 835.0)
    """Base principal moments of inertia about its CoM, kg m^2 (Table 1)."""
    base_size: float = 1.0
    """Edge length of the cubic base, m (Table 1)."""
    link_masses: tuple[float, ...] = (5.0, 5.0, 5.0, 20.0, 20.0, 5.0, 5.0, 5.0)
    """Masses of links 1..8, kg (Table 1)."""
    link_lengths: tuple[float, ...] = (0.3, 0.2, 0.2, 1.0, 1.0, 0.2, 0.2, 0.3)
    """Lengths of links 1..8, m (Table 1)."""
    link_inertia_transverse: tuple[float, ...] = (0.04, 0.02, 0.02, 1.68, 1.68, 0.02, 0.02, 0.04)
    """Table 1's I_x = I_y of links 1..8 (about the CoM, across the link axis), kg m^2."""
    link_inertia_axial: tuple[float, ...] = (
        0.00625, 0.00625, 0.00625, 0.025, 0.025, 0.00625, 0.00625, 0.00625
    )
    """Table 1's I_z of links 1..8 (about the link axis), kg m^2."""
    link_radius: float = 0.05
    """Cylinder radius of every link, m (follows from Table 1: I_z = m r^2 / 2)."""
    mount_point_B: tuple[float, float, float] = (0.0, 0.5, 0.0)
    """Joint 1 (base–link 1) relative to the base CoM in B: centre of the +y face (b_0)."""
    link_direction_ref: tuple[float, float, float] = (0.0, 1.0, 0.0)
    """Direction of every link's axis in the reference configuration, in B."""
    joint_axes_ref: tuple[str, ...] = ("z", "x", "y", "x", "y", "x", "y")
    """Axes of joints 2..8 in the reference configuration, in B."""
    joint_lower: tuple[float, ...] = (-np.pi,) * N_JOINTS
    """Lower joint limits of joints 2..8, rad (no hard stops: self-collision limits)."""
    joint_upper: tuple[float, ...] = (np.pi,) * N_JOINTS
    """Upper joint limits of joints 2..8, rad."""

    # Derived arrays, filled in __post_init__ (not constructor arguments).
    masses: np.ndarray = field(init=False, repr=False, compare=False)
    lengths: np.ndarray = field(init=False, repr=False, compare=False)
    inertias_ref: np.ndarray = field(init=False, repr=False, compare=False)
    base_inertia: np.ndarray = field(init=False, repr=False, compare=False)
    axes_ref: np.ndarray = field(init=False, repr=False, compare=False)
    axis_index: np.ndarray = field(init=False, repr=False, compare=False)
    total_mass: float = field(init=False, repr=False, compare=False)
    rev_masses: np.ndarray = field(init=False, repr=False, compare=False)
    rotation_index: tuple[np.ndarray, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        put = object.__setattr__
        masses = np.asarray(self.link_masses, dtype=float)
        lengths = np.asarray(self.link_lengths, dtype=float)
        if masses.shape != (N_LINKS,) or lengths.shape != (N_LINKS,):
            raise ValueError(f"link_masses and link_lengths must have {N_LINKS} values")
        d = np.asarray(self.link_direction_ref, dtype=float)
        d = d / np.linalg.norm(d)
        inertias = np.empty((N_LINKS, 3, 3))
        for k in range(N_LINKS):
            it, ia = self.link_inertia_transverse[k], self.link_inertia_axial[k]
            inertias[k] = it * np.eye(3) + (ia - it) * np.outer(d, d)
        axes = np.array([_vec(a) for a in self.joint_axes_ref], dtype=float)
        put(self, "masses", masses)
        put(self, "lengths", lengths)
        put(self, "inertias_ref", inertias)
        put(self, "base_inertia", np.diag(np.asarray(self.base_inertia_diag, dtype=float)))
        put(self, "axes_ref", axes)
        put(self, "axis_index", np.array(["xyz".index(a) for a in self.joint_axes_ref]))
        put(self, "total_mass", float(self.base_mass + masses.sum()))
        ai = np.array(["xyz".index(a) for a in self.joint_axes_ref])
        put(self, "rotation_index", (np.arange(N_JOINTS), ai, (ai + 1) % 3, (ai + 2) % 3))
        put(self, "rev_masses", np.cumsum(masses[::-1])[::-1][1:].copy())  # mass moved by joints 2..8

    @property
    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) joint limits of joints 2..8, each shape (7,), rad."""
        return np.asarray(self.joint_lower, float), np.asarray(self.joint_upper, float)


DEFAULT_PARAMS = RobotParams()

CONTROL_DT = 0.03
"""Control step of the plant and of every policy trained on it, s (Section 4.1)."""
JOINT_RATE_LIMIT = 0.15
"""Joint-rate limit of joints 2..8, rad/s (the paper gives none; see the README)."""
SAFE_DISTANCE = 0.1
"""Link-axis distance at which two links touch, m: two cylinder radii (Eq. 21's minimum
safety distance). A self-collision is ``d_min <= SAFE_DISTANCE``."""
BARRIER_MARGIN = 0.02
"""The self-collision barrier aims at ``SAFE_DISTANCE + BARRIER_MARGIN``, m: room for the
estimation error and the curvature of ``d(φ)`` that a linear prediction leaves out."""

PAPER_STARTS: dict[str, tuple[float, ...]] = {
    "table3-test1": (0.635, -0.474, -0.423, -0.190, 0.727, -0.072, 0.0),
    "table3-test2": (0.648, 0.232, 0.546, 0.321, -0.389, -0.382, 0.0),
    "sec4.4": tuple(float(v * np.pi) for v in (0.1, 0.1, 0.2, 0.5, 0.5, 0.3, 0.0)),
    "fig13": tuple(float(np.deg2rad(v)) for v in (-1.6, -12.0, -33.9, 6.4, 17.6, 39.5, 0.0)),
}
"""The paper's start configurations, joints 2..8 in rad (the paper lists joints 2..7; joint 8,
the end-effector roll, starts at 0): Table 3's two test configurations (Section 4.3,
Figs. 9–12), Section 4.4's Monte Carlo start (0.1π, 0.1π, 0.2π, 0.5π, 0.5π, 0.3π) and
Fig. 13's start (the paper prints 'rad' but the values are degrees)."""
PAPER_BASE_POSITION = (0.0, 0.0, 1.0)
"""Base CoM at the start (Table 3), m."""
PAPER_TARGET_POSITION = (0.5, 1.6, 1.0)
"""Target point in I (Section 4.1), m."""
PAPER_TARGET_DIRECTION = (0.0, 1.0, 0.0)
"""Target pointing vector in I (Section 4.1)."""
