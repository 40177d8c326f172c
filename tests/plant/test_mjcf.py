"""The MJCF export (and the URDF loaded the documented way) is, in MuJoCo, the plant's free-floating robot.

MuJoCo's own mass matrix M (13 × 13, free joint first) with zero momentum, ``M_bb v_b + M_bm φ̇ = 0``,
gives the base twist per joint rate; with MuJoCo's end-effector Jacobian it gives the generalized
Jacobian. Both must equal the plant's (Eq. 12) at random configurations and base attitudes.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.kinematics import arm_kinematics_B, quat_to_rotation, rotate_twist_map
from plant.mjcf import mjcf_string, write_mjcf
from plant.params import DEFAULT_PARAMS, JOINT_RATE_LIMIT, N_JOINTS
from plant.urdf import JOINT_NAMES, write_urdf

mujoco = pytest.importorskip("mujoco", reason="the MuJoCo tests need the mujoco extra (pip install 'ffsm[mujoco]')")

TOL = 1e-12


def _mass_matrix(m: object, d: object) -> np.ndarray:
    """MuJoCo's dense joint-space inertia matrix (the signature of ``mj_fullM`` changed in MuJoCo 4)."""
    M = np.zeros((m.nv, m.nv))
    if hasattr(d, "qM"):
        mujoco.mj_fullM(m, M, d.qM)
    else:
        mujoco.mj_fullM(m, d, M)
    return M


def _mujoco_jacobians(m: object, d: object, ee_jacobian: object) -> tuple[np.ndarray, np.ndarray]:
    """``(H, J_gen)`` from MuJoCo at ``d``'s state: the base twist per joint rate ``[v_0 in I; ω_0 in B]``
    (MuJoCo's free-joint velocity) and the end-effector twist per joint rate ``[v_e; ω_e]`` in I."""
    mujoco.mj_forward(m, d)
    M = _mass_matrix(m, d)
    H = -np.linalg.solve(M[:6, :6], M[:6, 6:])  # M_bb v_b + M_bm φ̇ = 0
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    ee_jacobian(jp, jr)
    J = np.vstack((jp, jr))
    return H, J[:, 6:] + J[:, :6] @ H


def _check_against_plant(m: object, ee_jacobian_of: object, seed: int) -> None:
    d = mujoco.MjData(m)
    assert (m.nq, m.nv) == (7 + N_JOINTS, 6 + N_JOINTS)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        phi = rng.uniform(-np.pi, np.pi, N_JOINTS)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        d.qpos[:3] = rng.uniform(-2, 2, 3)
        d.qpos[3:7] = q
        d.qpos[7:] = phi
        H, J_gen = _mujoco_jacobians(m, d, ee_jacobian_of(d))
        kin = arm_kinematics_B(phi)
        R_I_B = quat_to_rotation(q)
        np.testing.assert_allclose(R_I_B.T @ H[:3], kin.H_base__B[:3], rtol=0, atol=TOL)  # v_0 (I → B)
        np.testing.assert_allclose(H[3:], kin.H_base__B[3:], rtol=0, atol=TOL)  # ω_0 (MuJoCo: in B)
        np.testing.assert_allclose(J_gen, rotate_twist_map(R_I_B, kin.J_gen_E__B), rtol=0, atol=TOL)


def test_mjcf_zero_momentum_twist_and_generalized_jacobian_equal_the_plants() -> None:
    m = mujoco.MjModel.from_xml_string(mjcf_string())
    site = m.site("end_effector").id
    _check_against_plant(m, lambda d: lambda jp, jr: mujoco.mj_jacSite(m, d, jp, jr, site), seed=0)


def test_urdf_loaded_the_documented_way_equals_the_plant(tmp_path: Path) -> None:
    spec = mujoco.MjSpec.from_file(str(write_urdf(tmp_path / "robot.urdf")))
    spec.compiler.fusestatic = False
    spec.body("base").add_freejoint()
    m = spec.compile()
    assert m.body("base").mass[0] == DEFAULT_PARAMS.base_mass
    ee = m.body("end_effector").id
    _check_against_plant(m, lambda d: lambda jp, jr: mujoco.mj_jacBody(m, d, jp, jr, ee), seed=1)


def test_mjcf_model_contents() -> None:
    m = mujoco.MjModel.from_xml_string(mjcf_string())
    np.testing.assert_array_equal(m.opt.gravity, 0.0)
    assert m.nu == N_JOINTS and m.nmocap == 1
    assert [m.actuator(i).name for i in range(m.nu)] == list(JOINT_NAMES)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-JOINT_RATE_LIMIT, JOINT_RATE_LIMIT]] * N_JOINTS)
    for k in range(1, 9):
        g = m.geom(f"link{k}")
        assert g.type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE and g.size[0] == DEFAULT_PARAMS.link_radius
        b = m.body(f"link{k}")
        assert b.mass[0] == DEFAULT_PARAMS.link_masses[k - 1]
        it, ia = DEFAULT_PARAMS.link_inertia_transverse[k - 1], DEFAULT_PARAMS.link_inertia_axial[k - 1]
        # MuJoCo stores principal moments in its own order; the set is Table 1's.
        np.testing.assert_allclose(sorted(b.inertia), sorted((it, ia, it)))
    total = sum(m.body(i).mass[0] for i in range(m.nbody))
    assert total == pytest.approx(DEFAULT_PARAMS.total_mass)


def test_mjcf_velocity_actuators_drive_the_joints_and_conserve_momentum() -> None:
    """Simulated in MuJoCo with the actuators commanding rates, the joints follow and the system CoM
    stays put (zero gravity, no external force) up to MuJoCo's integration error (3e-7 m after 1 s)."""
    m = mujoco.MjModel.from_xml_string(mjcf_string())
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    com0 = d.subtree_com[m.body("base").id].copy()
    d.ctrl[:] = 0.1
    for _ in range(1000):
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(d.qvel[6:], 0.1, atol=1e-3)
    np.testing.assert_allclose(d.subtree_com[m.body("base").id], com0, atol=1e-5)


def test_ffsm_mjcf_command_writes_a_loadable_file(tmp_path: Path) -> None:
    out = tmp_path / "robot.xml"
    r = subprocess.run([sys.executable, "-m", "ffsm", "mjcf", "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.read_text() == mjcf_string()
    assert mujoco.MjModel.from_xml_path(str(out)).nv == 6 + N_JOINTS
    assert write_mjcf(tmp_path / "a" / "b.xml").is_file()


def test_ffsm_mjcf_refuses_a_bad_rate_limit(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "ffsm", "mjcf", "--qdot-max", "0", "--out", str(tmp_path / "r.xml")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--qdot-max" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    with pytest.raises(ValueError, match="qdot_max"):
        mjcf_string(qdot_max=-1.0)
