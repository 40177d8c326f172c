"""The FMI 2.0 co-simulation slave of the plant (pythonfmu). Source of the FMU; not imported by ffsm.

:func:`plant.fmu.build_fmu` copies this file and the plant modules it needs into the FMU
under names that cannot clash with the host's modules (the FMU runs inside the host's
Python interpreter): ``plant.`` becomes a package name that carries a hash of the sources.

Variables (FMI 2 has no arrays: one scalar per element):

| name | causality | unit | meaning |
|---|---|---|---|
| ``qdot_2`` .. ``qdot_8`` | input | rad/s | joint-rate command, held over the step |
| ``phi0_2`` .. ``phi0_8`` | parameter | rad | initial joint angles |
| ``base0_x``, ``base0_y``, ``base0_z`` | parameter | m | initial base CoM (base at rest, identity attitude) |
| ``target_px`` .. ``target_pz`` | parameter | m | target point in I |
| ``target_dx`` .. ``target_dz`` | parameter | 1 | target pointing vector in I |
| ``base_position_x`` .. ``_z`` | output | m | base CoM in I |
| ``base_quaternion_w`` .. ``_z`` | output | 1 | base attitude q_IB (wxyz) |
| ``joint_angle_2`` .. ``joint_angle_8`` | output | rad | joint angles |
| ``ee_position_x`` .. ``_z`` | output | m | end-effector tip in I |
| ``ee_direction_x`` .. ``_z`` | output | 1 | end-effector pointing vector in I |
| ``d_et``, ``a_et``, ``d_min`` | output | m, rad, m | distance and angle to the target, minimum link distance |

``doStep`` advances the state with :func:`plant.dynamics.step` — the NumPy plant itself.
"""

from __future__ import annotations

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real

from plant.collision import min_link_distance
from plant.dynamics import PlantState, kinematics, step
from plant.kinematics import arm_kinematics_B
from plant.params import PAPER_BASE_POSITION, PAPER_STARTS, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from plant.potential import task_errors

JOINTS = tuple(range(2, 9))
XYZ = ("x", "y", "z")


class SpaceManipulator(Fmi2Slave):
    """Free-floating 7-DOF space manipulator under joint-rate commands (zero momentum)."""

    author = "ffsm"
    description = "Free-floating 7-DOF space manipulator, kinematic plant under joint-rate commands"

    def __init__(self, **kwargs) -> None:  # noqa: ANN003 - pythonfmu passes instance_name, resources, ...
        super().__init__(**kwargs)
        start = PAPER_STARTS["table3-test1"]
        par = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed, initial=Fmi2Initial.exact)
        out = dict(causality=Fmi2Causality.output, variability=Fmi2Variability.continuous,
                   initial=Fmi2Initial.exact)
        for j, v in zip(JOINTS, start, strict=True):
            setattr(self, f"phi0_{j}", float(v))
            self.register_variable(Real(f"phi0_{j}", description=f"initial angle of joint {j}, rad", **par))
        for k, a in enumerate(XYZ):
            setattr(self, f"base0_{a}", float(PAPER_BASE_POSITION[k]))
            self.register_variable(Real(f"base0_{a}", description="initial base CoM in I, m", **par))
        for k, a in enumerate(XYZ):
            setattr(self, f"target_p{a}", float(PAPER_TARGET_POSITION[k]))
            self.register_variable(Real(f"target_p{a}", description="target point in I, m", **par))
        for k, a in enumerate(XYZ):
            setattr(self, f"target_d{a}", float(PAPER_TARGET_DIRECTION[k]))
            self.register_variable(Real(f"target_d{a}", description="target pointing vector in I", **par))
        for j in JOINTS:
            setattr(self, f"qdot_{j}", 0.0)
            self.register_variable(Real(f"qdot_{j}", causality=Fmi2Causality.input,
                                        variability=Fmi2Variability.continuous,
                                        description=f"rate of joint {j}, rad/s"))
        outputs = ([f"base_position_{a}" for a in XYZ] + [f"base_quaternion_{a}" for a in "wxyz"]
                   + [f"joint_angle_{j}" for j in JOINTS] + [f"ee_position_{a}" for a in XYZ]
                   + [f"ee_direction_{a}" for a in XYZ] + ["d_et", "a_et", "d_min"])
        for name in outputs:
            setattr(self, name, 0.0)
            self.register_variable(Real(name, **out))
        self._init_state()

    def _init_state(self) -> None:
        phi = np.array([getattr(self, f"phi0_{j}") for j in JOINTS], dtype=float)
        r0 = np.array([getattr(self, f"base0_{a}") for a in XYZ], dtype=float)
        self._state = PlantState(r0, np.array([1.0, 0.0, 0.0, 0.0]), phi)
        self._arm = arm_kinematics_B(phi)
        self._publish()

    def _publish(self) -> None:
        s = self._state
        kin = kinematics(s, arm=self._arm)
        tp = np.array([getattr(self, f"target_p{a}") for a in XYZ], dtype=float)
        td = np.array([getattr(self, f"target_d{a}") for a in XYZ], dtype=float)
        d_et, a_et = task_errors(kin.ee_position, kin.ee_direction, tp, td)
        d_min, _ = min_link_distance(self._arm.joint_positions)
        for k, a in enumerate(XYZ):
            setattr(self, f"base_position_{a}", float(s.base_position[k]))
            setattr(self, f"ee_position_{a}", float(kin.ee_position[k]))
            setattr(self, f"ee_direction_{a}", float(kin.ee_direction[k]))
        for k, a in enumerate("wxyz"):
            setattr(self, f"base_quaternion_{a}", float(s.base_quaternion_wxyz[k]))
        for k, j in enumerate(JOINTS):
            setattr(self, f"joint_angle_{j}", float(s.joint_angles[k]))
        self.d_et, self.a_et, self.d_min = float(d_et), float(a_et), float(d_min)

    def exit_initialization_mode(self) -> None:
        self._init_state()

    def do_step(self, current_time: float, step_size: float) -> bool:
        rates = np.array([getattr(self, f"qdot_{j}") for j in JOINTS], dtype=float)
        self._state, self._arm = step(self._state, rates, step_size, arm_start=self._arm)
        self._publish()
        return True
