"""The URDF export parses, carries Table 1's masses and inertias, and has the plant's kinematics."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from plant.kinematics import arm_kinematics_B
from plant.params import DEFAULT_PARAMS
from plant.urdf import JOINT_NAMES, urdf_string, write_urdf


def _floats(text: str) -> np.ndarray:
    return np.array([float(x) for x in text.split()])


def _rpy(rpy: np.ndarray) -> np.ndarray:
    r, p, y = rpy
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class UrdfModel:
    """A minimal URDF reader and forward kinematics, independent of the plant's code."""

    def __init__(self, text: str) -> None:
        self.root = ET.fromstring(text)
        self.links = {el.get("name"): el for el in self.root.findall("link")}
        self.joints = {el.get("name"): el for el in self.root.findall("joint")}
        self.child_of = {j.find("parent").get("link"): j for j in self.joints.values()}

    def chain(self) -> list[ET.Element]:
        out, link = [], "base"
        while link in self.child_of:
            j = self.child_of[link]
            out.append(j)
            link = j.find("child").get("link")
        return out

    def fk(self, q: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Pose ``(R, p)`` in the base frame of every link frame for joint angles ``q`` (7,)."""
        poses = {"base": (np.eye(3), np.zeros(3))}
        qmap = dict(zip(JOINT_NAMES, q, strict=True))
        for j in self.chain():
            R, p = poses[j.find("parent").get("link")]
            o = j.find("origin")
            Ro = _rpy(_floats(o.get("rpy")))
            p = p + R @ _floats(o.get("xyz"))
            R = R @ Ro
            if j.get("type") == "revolute":
                R = R @ _axis_angle(_floats(j.find("axis").get("xyz")), qmap[j.get("name")])
            poses[j.find("child").get("link")] = (R, p)
        return poses


@pytest.fixture(scope="module")
def model() -> UrdfModel:
    return UrdfModel(urdf_string())


def test_structure_masses_inertias(model: UrdfModel) -> None:
    p = DEFAULT_PARAMS
    assert model.root.tag == "robot"
    assert [j.get("name") for j in model.chain()] == ["joint1", *JOINT_NAMES, "tip"]
    assert [j.get("type") for j in model.chain()] == ["fixed"] + ["revolute"] * 7 + ["fixed"]
    masses = [float(model.links[f"link{k}"].find("inertial/mass").get("value")) for k in range(1, 9)]
    assert masses == list(p.link_masses)
    assert float(model.links["base"].find("inertial/mass").get("value")) == p.base_mass
    for k in range(8):
        inertia = model.links[f"link{k + 1}"].find("inertial/inertia")
        assert float(inertia.get("ixx")) == p.link_inertia_transverse[k]
        assert float(inertia.get("izz")) == p.link_inertia_transverse[k]
        assert float(inertia.get("iyy")) == p.link_inertia_axial[k]
        com = _floats(model.links[f"link{k + 1}"].find("inertial/origin").get("xyz"))
        np.testing.assert_allclose(com, [0.0, p.link_lengths[k] / 2, 0.0])
    axes = [_floats(model.joints[n].find("axis").get("xyz")) for n in JOINT_NAMES]
    np.testing.assert_array_equal(np.array(axes), p.axes_ref)
    for n in JOINT_NAMES:
        lim = model.joints[n].find("limit")
        assert float(lim.get("lower")) == -np.pi and float(lim.get("upper")) == np.pi


def test_kinematics_equal_the_plant(model: UrdfModel) -> None:
    rng = np.random.default_rng(3)
    p = DEFAULT_PARAMS
    for q in rng.uniform(-np.pi, np.pi, size=(20, 7)):
        poses = model.fk(q)
        arm = arm_kinematics_B(q)
        joints = np.array([poses[f"link{k}"][1] for k in range(1, 9)] + [poses["end_effector"][1]])
        np.testing.assert_allclose(joints, arm.joint_positions, atol=1e-12)
        for k in range(8):
            np.testing.assert_allclose(poses[f"link{k + 1}"][0], arm.link_rotations[k], atol=1e-12)
        R_e = poses["end_effector"][0]
        np.testing.assert_allclose(R_e[:, 1], arm.ee_direction, atol=1e-12)
        # System CoM from the URDF's inertials equals the plant's.
        m_tot, mc = p.base_mass, np.zeros(3)
        for k in range(1, 9):
            R, pos = poses[f"link{k}"]
            el = model.links[f"link{k}"].find("inertial")
            m = float(el.find("mass").get("value"))
            mc += m * (pos + R @ _floats(el.find("origin").get("xyz")))
            m_tot += m
        np.testing.assert_allclose(mc / m_tot, arm.com, atol=1e-12)


def test_cli_writes_the_file(tmp_path) -> None:
    out = tmp_path / "robot.urdf"
    res = subprocess.run([sys.executable, "-m", "ffsm", "urdf", "--out", str(out)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert ET.parse(out).getroot().get("name") == "ffsm_space_manipulator"
    assert out.read_text() == urdf_string()
    assert write_urdf(tmp_path / "x" / "r.urdf").is_file()
