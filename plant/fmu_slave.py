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

``doStep`` advances the state and computes every output in one compiled call
(:func:`plant.kernels.step_and_observe`: :func:`plant.dynamics.step` followed by the runtime's
observation, whose blocks hold every output). The inputs live in the kernel's ``(1, 7)`` rate row
and the outputs in one list, both indexed by pythonfmu's getters and setters: publishing is one
``tolist``.
"""

from __future__ import annotations

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real

from plant import kernels
from plant.observation import DEFAULT_OBSERVATION_PARAMS, OBS_DIM, observation_slices
from plant.params import (
    DEFAULT_PARAMS,
    N_JOINTS,
    PAPER_BASE_POSITION,
    PAPER_STARTS,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
)

JOINTS = tuple(range(2, 9))
XYZ = ("x", "y", "z")
_BLOCKS = observation_slices()
OUTPUT_INDEX = np.concatenate([np.arange(OBS_DIM)[_BLOCKS[name]] for name in (
    "base_position", "base_quaternion_wxyz", "joint_angles", "ee_position", "ee_direction", "d_et", "a_et", "d_min")])
"""Where each output (in the order of :func:`plant.fmu.state_output_names` and
:func:`plant.fmu.task_output_names`) sits in the observation vector."""
_NONE = np.zeros((1, 3))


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
        self._rates = np.zeros((1, N_JOINTS))
        """The joint-rate inputs, as the kernel's ``(1, 7)`` row."""
        for k, j in enumerate(JOINTS):
            self.register_variable(Real(f"qdot_{j}", causality=Fmi2Causality.input,
                                        variability=Fmi2Variability.continuous,
                                        description=f"rate of joint {j}, rad/s",
                                        getter=lambda k=k: float(self._rates[0, k]),
                                        setter=lambda v, k=k: self._rates.__setitem__((0, k), v)))
        outputs = ([f"base_position_{a}" for a in XYZ] + [f"base_quaternion_{a}" for a in "wxyz"]
                   + [f"joint_angle_{j}" for j in JOINTS] + [f"ee_position_{a}" for a in XYZ]
                   + [f"ee_direction_{a}" for a in XYZ] + ["d_et", "a_et", "d_min"])
        self._outputs = [0.0] * len(outputs)
        """The outputs' values, in the order of ``outputs``."""
        for k, name in enumerate(outputs):
            self.register_variable(Real(name, getter=lambda k=k: self._outputs[k], **out))
        self._init_state()

    def _init_state(self) -> None:
        phi = np.array([[getattr(self, f"phi0_{j}") for j in JOINTS]], dtype=float)
        self._r0 = np.array([[getattr(self, f"base0_{a}") for a in XYZ]], dtype=float)
        self._q = np.array([[1.0, 0.0, 0.0, 0.0]])
        self._phi = phi
        self._tp = np.array([[getattr(self, f"target_p{a}") for a in XYZ]], dtype=float)
        self._td = np.array([[getattr(self, f"target_d{a}") for a in XYZ]], dtype=float)
        self._pv = kernels.packed_params(DEFAULT_PARAMS)
        self._arm = kernels.arm_kinematics(phi, self._pv)
        R, joints, _, _, _, H, _, Jg = self._arm
        obs = kernels.observe_from_B(self._r0, self._q, phi, self._rates, self._tp, self._td, _NONE, False, _NONE,
                                     False, R, joints, self._arm[3], H, Jg, DEFAULT_OBSERVATION_PARAMS.kernel_params)[0]
        self._publish(obs)

    def _publish(self, obs: np.ndarray) -> None:
        self._outputs = obs[0, OUTPUT_INDEX].tolist()

    def exit_initialization_mode(self) -> None:
        self._init_state()

    def do_step(self, current_time: float, step_size: float) -> bool:
        arm = self._arm
        self._r0, self._q, self._phi, self._arm, obs, *_ = kernels.step_and_observe(
            self._r0, self._q, self._phi, self._rates, float(step_size), arm[5], arm[4], self._pv, self._tp, self._td,
            DEFAULT_OBSERVATION_PARAMS.kernel_params)
        self._publish(obs)
        return True
