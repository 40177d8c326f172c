"""URDF export of the robot (``ffsm urdf --out robot.urdf``), from :class:`plant.params.RobotParams`.

The same robot for Pinocchio, MuJoCo or ROS users:

* root link ``base``: the 1 m cube of 3000 kg, its frame at the base CoM, axes those of B.
  URDF has no floating joint: load it with a free-flyer / free joint at the root
  (``pinocchio.buildModelFromUrdf(path, pinocchio.JointModelFreeFlyer())``, MuJoCo
  ``<freejoint/>``) for the free-floating system;
* ``joint1`` (fixed) mounts ``link1`` at the centre of the base's +y face;
* ``joint2`` .. ``joint8`` (revolute) each sit at the far end of the previous link, their
  axes those of the reference configuration (j2 = z, j3 = x, j4 = y, j5 = x, j6 = y,
  j7 = x, j8 = y), limits ±π rad, velocity limit ``qdot_max``;
* every link frame sits at its proximal joint with the axes of B in the reference
  configuration; link k extends along +y for L_k, its CoM at L_k / 2, inertia of Table 1
  (axial moment about y), drawn as a cylinder of radius 0.05 m;
* ``end_effector`` (massless, fixed joint ``tip``) at the tip of link 8: its +y axis is the
  pointing vector.

URDF joint angle k equals the plant's joint angle k (same sign and zero).
"""

from __future__ import annotations

import math
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement, indent, tostring

import numpy as np

from plant.params import DEFAULT_PARAMS, JOINT_RATE_LIMIT, N_JOINTS, N_LINKS, RobotParams

ROBOT_NAME = "ffsm_space_manipulator"
JOINT_NAMES = tuple(f"joint{j}" for j in range(2, 2 + N_JOINTS))
"""Revolute joints, in the order of the plant's joint-angle vector."""
LINK_NAMES = ("base", *(f"link{k}" for k in range(1, N_LINKS + 1)), "end_effector")


def xml_float(x: float) -> str:
    """A number as a robot-description attribute: ``repr`` of the float, so it reads back exactly."""
    return repr(float(x))


def xml_floats(v: object) -> str:
    """Numbers (any array-like, flattened) as one space-separated attribute."""
    return " ".join(xml_float(x) for x in np.asarray(v, dtype=float).ravel())


def write_text(path: str | Path, text: str) -> Path:
    """Write a robot description ``text`` to ``path`` (its folder created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _inertial(link: Element, mass: float, com: tuple[float, float, float], ixx: float, iyy: float, izz: float) -> None:
    inertial = SubElement(link, "inertial")
    SubElement(inertial, "origin", xyz=xml_floats(com), rpy="0 0 0")
    SubElement(inertial, "mass", value=xml_float(mass))
    SubElement(inertial, "inertia", ixx=xml_float(ixx), ixy="0", ixz="0", iyy=xml_float(iyy), iyz="0", izz=xml_float(izz))


def _geometry(link: Element, kind: str, origin_xyz: tuple[float, float, float], rpy: tuple[float, float, float],
              **shape: str) -> None:
    for tag in ("visual", "collision"):
        el = SubElement(link, tag)
        SubElement(el, "origin", xyz=xml_floats(origin_xyz), rpy=xml_floats(rpy))
        SubElement(SubElement(el, "geometry"), kind, attrib=dict(shape))


def urdf_string(params: RobotParams = DEFAULT_PARAMS, qdot_max: float = JOINT_RATE_LIMIT, effort: float = 100.0) -> str:
    """The URDF document of the robot (see the module docstring)."""
    robot = Element("robot", name=ROBOT_NAME)
    d = params.link_direction_ref
    if tuple(d) != (0.0, 1.0, 0.0):
        raise ValueError(f"urdf export assumes links along +y in the reference configuration, got {d}")
    base = SubElement(robot, "link", name="base")
    I0 = params.base_inertia_diag
    _inertial(base, params.base_mass, (0.0, 0.0, 0.0), I0[0], I0[1], I0[2])
    s = xml_float(params.base_size)
    _geometry(base, "box", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), size=f"{s} {s} {s}")
    cyl_rpy = (-math.pi / 2, 0.0, 0.0)  # URDF cylinders lie along z; rotate z onto +y
    for k in range(N_LINKS):
        L = float(params.lengths[k])
        link = SubElement(robot, "link", name=f"link{k + 1}")
        it, ia = params.link_inertia_transverse[k], params.link_inertia_axial[k]
        _inertial(link, float(params.masses[k]), (0.0, L / 2, 0.0), it, ia, it)
        _geometry(link, "cylinder", (0.0, L / 2, 0.0), cyl_rpy, radius=xml_float(params.link_radius), length=xml_float(L))
    SubElement(robot, "link", name="end_effector")
    j1 = SubElement(robot, "joint", name="joint1", type="fixed")
    SubElement(j1, "parent", link="base")
    SubElement(j1, "child", link="link1")
    SubElement(j1, "origin", xyz=xml_floats(params.mount_point_B), rpy="0 0 0")
    lower, upper = params.joint_limits
    for j in range(N_JOINTS):
        joint = SubElement(robot, "joint", name=JOINT_NAMES[j], type="revolute")
        SubElement(joint, "parent", link=f"link{j + 1}")
        SubElement(joint, "child", link=f"link{j + 2}")
        SubElement(joint, "origin", xyz=xml_floats((0.0, float(params.lengths[j]), 0.0)), rpy="0 0 0")
        SubElement(joint, "axis", xyz=xml_floats(tuple(params.axes_ref[j])))
        SubElement(joint, "limit", lower=xml_float(lower[j]), upper=xml_float(upper[j]), velocity=xml_float(qdot_max), effort=xml_float(effort))
    tip = SubElement(robot, "joint", name="tip", type="fixed")
    SubElement(tip, "parent", link=f"link{N_LINKS}")
    SubElement(tip, "child", link="end_effector")
    SubElement(tip, "origin", xyz=xml_floats((0.0, float(params.lengths[-1]), 0.0)), rpy="0 0 0")
    indent(robot)
    header = ("<?xml version=\"1.0\"?>\n<!-- ffsm: free-floating 7-DOF space manipulator (paper Table 1 and the "
              "geometry assumptions of plant/params.py). The root 'base' floats: load with a free-flyer joint. -->\n")
    return header + tostring(robot, encoding="unicode") + "\n"


def write_urdf(path: str | Path, params: RobotParams = DEFAULT_PARAMS, qdot_max: float = JOINT_RATE_LIMIT) -> Path:
    """Write the URDF to ``path``; returns the path."""
    return write_text(path, urdf_string(params, qdot_max))
