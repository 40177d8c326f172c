"""Plants the harness can drive, batched: the NumPy plant and the FMU plant (through fmpy).

Both hold ``n`` runs and advance the active ones by one step under joint-rate commands.
The harness reads the true state back (:class:`plant.dynamics.PlantState`) and computes
every judged quantity from it with the plant's kinematics, so both plants are judged by
the same code.
"""

from __future__ import annotations

import shutil
import weakref
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from plant.dynamics import PlantState, step
from plant.kinematics import ArmKinematicsB, ArmPoseB, arm_pose_B
from plant.params import (
    CONTROL_DT,
    DEFAULT_PARAMS,
    N_JOINTS,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
    RobotParams,
)

PLANTS = ("numpy", "fmu")


class BatchPlant(Protocol):
    """``n`` runs of a plant, advanced together by the harness."""

    name: str
    state: PlantState
    """Full batch ``(n, ...)``."""

    def reset(self, joint_angles: np.ndarray, base_position: np.ndarray) -> None:
        """Start ``n`` runs at joint angles ``(n, 7)`` rad, the base CoM at ``base_position`` (3,) m, at rest."""
        ...

    def step(self, idx: np.ndarray, rates: np.ndarray) -> tuple[PlantState, ArmPoseB | None]:
        """Advance runs ``idx`` by one step; their new states and, if known, their B-frame pose."""
        ...

    def close(self) -> None:
        """Release what the runs hold (simulator instances); called once when the loop ends."""
        ...


class NumpyPlant:
    """The plant integrator :func:`plant.dynamics.step`, all active runs in one call."""

    name = "numpy"

    def __init__(self, dt: float = CONTROL_DT, params: RobotParams = DEFAULT_PARAMS) -> None:
        self.dt = dt
        self.params = params

    def reset(self, joint_angles: np.ndarray, base_position: np.ndarray) -> None:
        self.state = PlantState.at_rest(joint_angles, base_position)
        self._arm: ArmKinematicsB | None = None
        self._arm_idx: np.ndarray | None = None

    def step(self, idx: np.ndarray, rates: np.ndarray) -> tuple[PlantState, ArmKinematicsB]:
        s = self.state
        sub = s.take(idx)
        arm0 = self._arm if self._arm_idx is not None and np.array_equal(self._arm_idx, idx) else None
        new, arm = step(sub, rates, self.dt, self.params, arm0)
        s.base_position[idx] = new.base_position
        s.base_quaternion_wxyz[idx] = new.base_quaternion_wxyz
        s.joint_angles[idx] = new.joint_angles
        self._arm, self._arm_idx = arm, idx.copy()
        return new, arm

    def close(self) -> None:
        """Nothing to release (the state stays readable)."""


class FmuPlant:
    """``n`` instances of the plant FMU (:mod:`plant.fmu`), run by fmpy in this process."""

    name = "fmu"

    def __init__(self, fmu_path: str | Path, dt: float = CONTROL_DT,
                 target_position: tuple[float, float, float] | np.ndarray = PAPER_TARGET_POSITION,
                 target_direction: tuple[float, float, float] | np.ndarray = PAPER_TARGET_DIRECTION) -> None:
        """``target_position`` / ``target_direction``: the FMU's target parameters, (3,) for every run
        or ``(n, 3)``, one per run."""
        from fmpy import extract, read_model_description

        self.path = Path(fmu_path)
        if not self.path.is_file():
            raise FileNotFoundError(f"FMU {self.path} not found (build it with: ffsm fmu build --out {self.path})")
        self.dt = dt
        self.md = read_model_description(str(self.path))
        self.unzipdir = extract(str(self.path))
        weakref.finalize(self, shutil.rmtree, self.unzipdir, True)  # the extracted copy is ours
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.target_position, self.target_direction = target_position, target_direction
        self.instances: list[Any] = []  # fmpy FMU2Slave
        from plant.fmu import input_names, state_output_names

        self._in = [self.vr[k] for k in input_names()]
        self._out = [self.vr[k] for k in state_output_names()]

    def reset(self, joint_angles: np.ndarray, base_position: np.ndarray) -> None:
        from fmpy.fmi2 import FMU2Slave

        from plant.fmu import parameter_values

        self.close()
        phi = np.array(joint_angles, dtype=float)
        n = phi.shape[0]
        tp = np.broadcast_to(np.asarray(self.target_position, float), (n, 3))
        td = np.broadcast_to(np.asarray(self.target_direction, float), (n, 3))
        for i in range(n):
            fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=self.unzipdir,
                            modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName=f"run{i}")
            fmu.instantiate()
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
            params = parameter_values(phi[i], base_position, tuple(tp[i]), tuple(td[i]))
            fmu.setReal([self.vr[k] for k in params], list(params.values()))
            fmu.exitInitializationMode()
            self.instances.append(fmu)
        self.time = np.zeros(n)
        self.state = PlantState(np.zeros((n, 3)), np.zeros((n, 4)), np.zeros((n, N_JOINTS)))
        for i in range(n):
            self._read(i)

    def _read(self, i: int) -> None:
        y = self.instances[i].getReal(self._out)
        self.state.base_position[i] = y[0:3]
        self.state.base_quaternion_wxyz[i] = y[3:7]
        self.state.joint_angles[i] = y[7:14]

    def step(self, idx: np.ndarray, rates: np.ndarray) -> tuple[PlantState, None]:
        for j, i in enumerate(idx):
            fmu = self.instances[i]
            fmu.setReal(self._in, [float(v) for v in rates[j]])
            fmu.doStep(currentCommunicationPoint=float(self.time[i]), communicationStepSize=self.dt)
            self.time[i] += self.dt
            self._read(i)
        s = self.state
        return s.take(idx), None

    def close(self) -> None:
        for fmu in self.instances:
            fmu.terminate()
            fmu.freeInstance()
        self.instances = []


def arm_of(state: PlantState, arm: ArmPoseB | None, params: RobotParams = DEFAULT_PARAMS) -> ArmPoseB:
    """B-frame pose of ``state`` (reusing ``arm`` when the plant already computed it)."""
    return arm if arm is not None else arm_pose_B(state.joint_angles, params)


class PerRunParamsPlant(NumpyPlant):
    """The NumPy plant with a robot of its own for every run (a dispersed base: :mod:`validation.dispersion`).

    The compiled plant takes one parameter vector per call, so each active run is its own call of
    :func:`plant.dynamics.step` (about 30 µs per run and step, against about 5 µs batched); the
    arithmetic of a run is that of :class:`NumpyPlant` with its parameters."""

    name = "numpy"

    def __init__(self, params: list[RobotParams], dt: float = CONTROL_DT) -> None:
        super().__init__(dt)
        self.run_params = list(params)

    def reset(self, joint_angles: np.ndarray, base_position: np.ndarray) -> None:
        if len(joint_angles) != len(self.run_params):
            raise ValueError(f"joint_angles: expected {len(self.run_params)} runs (one per robot), "
                             f"got {len(joint_angles)}")
        super().reset(joint_angles, base_position)

    def step(self, idx: np.ndarray, rates: np.ndarray) -> tuple[PlantState, None]:  # type: ignore[override]
        s = self.state
        for j, i in enumerate(idx):
            sub = PlantState(s.base_position[i:i + 1], s.base_quaternion_wxyz[i:i + 1], s.joint_angles[i:i + 1])
            new, _ = step(sub, rates[j:j + 1], self.dt, self.run_params[i])
            s.base_position[i], s.base_quaternion_wxyz[i], s.joint_angles[i] = (
                new.base_position[0], new.base_quaternion_wxyz[0], new.joint_angles[0])
        return s.take(idx), None
