"""MJCF export of the robot for MuJoCo (``ffsm mjcf --out robot.xml``), from :class:`plant.params.RobotParams`.

The same robot, parameters and frames as :mod:`plant.urdf` (one source: ``RobotParams``, Table 1),
written so that ``mujoco.MjModel.from_xml_path("robot.xml")`` gives the free-floating system:

* ``base``: the 1 m cube of 3000 kg with a ``<freejoint/>`` (qpos ``[r_0; q_IB wxyz]``, qvel
  ``[v_0 in I; ω_0 in B]``), its frame at the base CoM, at the paper's start (0, 0, 1) m;
* ``link1`` fixed at the centre of the base's +y face, ``link2`` .. ``link8`` each behind a hinge
  ``joint2`` .. ``joint8`` (axes of the reference configuration, limits ±π) at the far end of the
  previous link; link k extends along +y of its frame for L_k, CoM at L_k / 2, Table 1's inertia
  (axial moment about y), drawn as a capsule of radius 0.05 m;
* zero gravity, ``fusestatic`` off (every body of the plant stays a body), inertias from the
  ``<inertial>`` elements only (``inertiafromgeom="false"``);
* contacts only between the link pairs of Eq. (20) (``<contact><pair/>``): two capsules of radius
  0.05 m touch exactly when their axes are 0.1 m apart, the plant's self-collision;
* ``velocity`` actuators ``joint2`` .. ``joint8``: control = joint rate in rad/s, within
  ±``qdot_max``;
* site ``end_effector`` at the tip of link 8 (its +y axis is the pointing vector) and the mocap
  body ``target`` (paper Section 4.1: point (0.5, 1.6, 1) m, direction +y) with a sphere and an
  arrow along its +y axis; both are visual only.

MJCF joint angle k equals the plant's joint angle k (same sign and zero), in the plant's order.
"""

from __future__ import annotations

from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, indent, tostring

import numpy as np

from plant.params import (
    CONTROL_DT,
    DEFAULT_PARAMS,
    JOINT_RATE_LIMIT,
    LINK_PAIRS,
    N_JOINTS,
    N_LINKS,
    PAPER_BASE_POSITION,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
    RobotParams,
)
from plant.urdf import JOINT_NAMES, ROBOT_NAME, write_text, xml_float, xml_floats

ACTUATOR_GAIN = 2000.0
"""Velocity-servo gain ``kv`` of the actuators, N m s/rad: the joint torque is ``kv (u - φ̇)``."""
TIMESTEP = CONTROL_DT / 30
"""Simulation step, s: 30 steps per control step of 0.03 s."""


def quat_y_to(direction: np.ndarray) -> np.ndarray:
    """Unit quaternion ``wxyz`` that turns +y onto the unit vector ``direction``."""
    y = np.array([0.0, 1.0, 0.0])
    d = direction / np.linalg.norm(direction)
    c = float(y @ d)
    if c < -1.0 + 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])  # half turn about z
    axis = np.cross(y, d)
    q = np.array([1.0 + c, *axis])
    return q / np.linalg.norm(q)


def mjcf_string(params: RobotParams = DEFAULT_PARAMS, qdot_max: float = JOINT_RATE_LIMIT,
                target_position: tuple[float, float, float] = PAPER_TARGET_POSITION,
                target_direction: tuple[float, float, float] = PAPER_TARGET_DIRECTION) -> str:
    """The MJCF document of the robot (see the module docstring)."""
    if tuple(params.link_direction_ref) != (0.0, 1.0, 0.0):
        raise ValueError(f"mjcf export assumes links along +y in the reference configuration, got "
                         f"{params.link_direction_ref}")
    if not qdot_max > 0:
        raise ValueError(f"qdot_max: expected a joint-rate limit > 0 rad/s, got {qdot_max}")
    root = Element("mujoco", model=ROBOT_NAME)
    SubElement(root, "compiler", angle="radian", fusestatic="false", inertiafromgeom="false", autolimits="true")
    option = SubElement(root, "option", gravity="0 0 0", timestep=xml_float(TIMESTEP), integrator="implicitfast")
    SubElement(option, "flag", energy="enable")
    visual = SubElement(root, "visual")
    SubElement(visual, "global", offwidth="1280", offheight="960")
    SubElement(visual, "headlight", ambient="0.4 0.4 0.4", diffuse="0.6 0.6 0.6")
    default = SubElement(root, "default")
    SubElement(default, "geom", contype="0", conaffinity="0", rgba="0.75 0.78 0.85 1")
    SubElement(default, "site", group="1")

    world = SubElement(root, "worldbody")
    SubElement(world, "light", pos="0 0 6", dir="0 0 -1", directional="true")
    base = SubElement(world, "body", name="base", pos=xml_floats(PAPER_BASE_POSITION), quat="1 0 0 0")
    SubElement(base, "freejoint", name="base")
    SubElement(base, "inertial", pos="0 0 0", mass=xml_float(params.base_mass), diaginertia=xml_floats(params.base_inertia_diag))
    h = params.base_size / 2
    SubElement(base, "geom", name="base", type="box", size=xml_floats((h, h, h)), rgba="0.85 0.7 0.3 1")

    lower, upper = params.joint_limits
    parent, pos = base, np.asarray(params.mount_point_B, dtype=float)
    for k in range(N_LINKS):
        L = float(params.lengths[k])
        body = SubElement(parent, "body", name=f"link{k + 1}", pos=xml_floats(pos))
        if k > 0:
            j = k - 1
            SubElement(body, "joint", name=JOINT_NAMES[j], type="hinge", axis=xml_floats(params.axes_ref[j]),
                       range=f"{xml_float(lower[j])} {xml_float(upper[j])}")
        it, ia = params.link_inertia_transverse[k], params.link_inertia_axial[k]
        SubElement(body, "inertial", pos=xml_floats((0.0, L / 2, 0.0)), mass=xml_float(params.masses[k]),
                   diaginertia=xml_floats((it, ia, it)))
        SubElement(body, "geom", name=f"link{k + 1}", type="capsule", size=xml_float(params.link_radius),
                   fromto=xml_floats((0.0, 0.0, 0.0, 0.0, L, 0.0)))
        parent, pos = body, np.array([0.0, L, 0.0])
    SubElement(parent, "site", name="end_effector", pos=xml_floats(pos), size="0.02", rgba="0.9 0.2 0.2 1")

    target = SubElement(world, "body", name="target", mocap="true", pos=xml_floats(target_position),
                        quat=xml_floats(quat_y_to(np.asarray(target_direction, dtype=float))))
    SubElement(target, "geom", name="target", type="sphere", size="0.05", rgba="0.2 0.8 0.3 0.6", group="2")
    SubElement(target, "geom", name="target_direction", type="capsule", size="0.01",
               fromto="0 0 0 0 0.3 0", rgba="0.2 0.8 0.3 0.6", group="2")
    SubElement(target, "site", name="target", size="0.01")

    contact = SubElement(root, "contact")
    for a, b in LINK_PAIRS:
        SubElement(contact, "pair", geom1=f"link{a}", geom2=f"link{b}")
    actuator = SubElement(root, "actuator")
    for j in range(N_JOINTS):
        SubElement(actuator, "velocity", name=JOINT_NAMES[j], joint=JOINT_NAMES[j], kv=xml_float(ACTUATOR_GAIN),
                   ctrlrange=f"{xml_float(-qdot_max)} {xml_float(qdot_max)}")
    indent(root)
    header = ("<!-- ffsm: free-floating 7-DOF space manipulator (paper Table 1 and the geometry assumptions of "
              "plant/params.py) for MuJoCo: mujoco.MjModel.from_xml_path('robot.xml'). -->\n")
    return header + tostring(root, encoding="unicode") + "\n"


def write_mjcf(path: str | Path, params: RobotParams = DEFAULT_PARAMS, qdot_max: float = JOINT_RATE_LIMIT) -> Path:
    """Write the MJCF to ``path``; returns the path."""
    return write_text(path, mjcf_string(params, qdot_max))
