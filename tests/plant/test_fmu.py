"""The plant FMU: built with pythonfmu, validated and run by fmpy, equal to the NumPy plant."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pythonfmu", reason="the fmu extra (pythonfmu, fmpy) is not installed")
pytest.importorskip("fmpy", reason="the fmu extra (pythonfmu, fmpy) is not installed")

from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from plant.controllers import dls_rates  # noqa: E402
from plant.dynamics import PlantState, kinematics, step  # noqa: E402
from plant.fmu import build_fmu, input_names, parameter_values, source_tag, state_output_names, task_output_names  # noqa: E402
from plant.params import (  # noqa: E402
    PAPER_BASE_POSITION,
    PAPER_STARTS,
    PAPER_TARGET_DIRECTION,
    PAPER_TARGET_POSITION,
)
from plant.potential import task_errors  # noqa: E402

DT = 0.03


@pytest.fixture(scope="module")
def fmu_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_fmu(tmp_path_factory.mktemp("fmu") / "SpaceManipulator.fmu")


def test_fmpy_validation_passes(fmu_path: Path) -> None:
    assert validate_fmu(str(fmu_path)) == []
    md = read_model_description(str(fmu_path))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    by_name = {v.name: v for v in md.modelVariables}
    for name in input_names():
        assert by_name[name].causality == "input"
    for name in state_output_names() + task_output_names():
        assert by_name[name].causality == "output" and by_name[name].initial == "exact"
    for name in parameter_values(np.zeros(7), np.zeros(3), (0, 0, 0), (0, 1, 0)):
        assert by_name[name].causality == "parameter"


def _recorded_rates(q0: np.ndarray, steps: int) -> tuple[np.ndarray, list[PlantState]]:
    """A closed-loop DLS rate sequence on the NumPy plant (with a sinusoid on top) and its states."""
    s = PlantState(np.array(PAPER_BASE_POSITION, float), np.array([1.0, 0, 0, 0]), q0.copy())
    rates, states = [], [s]
    for k in range(steps):
        r = dls_rates(kinematics(s), np.array(PAPER_TARGET_POSITION), np.array(PAPER_TARGET_DIRECTION))
        r = np.clip(r + 0.05 * np.sin(0.1 * k + np.arange(7)), -0.15, 0.15)
        s, _ = step(s, r, DT)
        rates.append(r)
        states.append(s)
    return np.array(rates), states


def _instance(fmu_path: Path) -> tuple[FMU2Slave, dict[str, int]]:
    md = read_model_description(str(fmu_path))
    unzipped = fmu_path.parent / "unzipped"
    if not unzipped.exists():
        extract(str(fmu_path), unzipdir=str(unzipped))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(unzipped),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="test")
    fmu.instantiate()
    return fmu, {v.name: v.valueReference for v in md.modelVariables}


def test_fmu_reproduces_the_numpy_plant(fmu_path: Path) -> None:
    q0 = np.array(PAPER_STARTS["table3-test2"])
    rates, states = _recorded_rates(q0, 400)
    fmu, vr = _instance(fmu_path)
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    params = parameter_values(q0, np.array(PAPER_BASE_POSITION), PAPER_TARGET_POSITION, PAPER_TARGET_DIRECTION)
    fmu.setReal([vr[k] for k in params], list(params.values()))
    fmu.exitInitializationMode()
    out_vr = [vr[k] for k in state_output_names() + task_output_names()]
    in_vr = [vr[k] for k in input_names()]
    worst = 0.0
    try:
        for k in range(len(rates) + 1):
            y = np.array(fmu.getReal(out_vr))
            s = states[k]
            kin = kinematics(s)
            d_et, a_et = task_errors(kin.ee_position, kin.ee_direction, np.array(PAPER_TARGET_POSITION),
                                     np.array(PAPER_TARGET_DIRECTION))
            want = np.concatenate((s.base_position, s.base_quaternion_wxyz, s.joint_angles, kin.ee_position,
                                   kin.ee_direction, [d_et, a_et]))
            worst = max(worst, float(np.max(np.abs(y[:-1] - want))))
            if k < len(rates):
                fmu.setReal(in_vr, [float(v) for v in rates[k]])
                fmu.doStep(currentCommunicationPoint=k * DT, communicationStepSize=DT)
    finally:
        fmu.terminate()
        fmu.freeInstance()
    assert worst <= 1e-9
    # The state moved (the comparison is not trivial): joints and base attitude changed.
    assert np.max(np.abs(states[-1].joint_angles - q0)) > 0.5
    assert abs(states[-1].base_quaternion_wxyz[0]) < 1 - 1e-6


def test_fmu_modules_do_not_clash_with_the_host(fmu_path: Path) -> None:
    import plant.dynamics

    fmu, _ = _instance(fmu_path)
    fmu.freeInstance()
    tag = source_tag()
    inside = [m for m in sys.modules if tag in m]
    assert inside, "the FMU's modules were loaded under their hashed names"
    assert all(m.startswith(("_ffsm_fmu_plant_", "_ffsm_fmu_slave_")) for m in inside)
    assert sys.modules["plant.dynamics"] is plant.dynamics
    assert Path(plant.dynamics.__file__).resolve().parent == Path(__file__).resolve().parents[2] / "plant"
    fmu_dyn = sys.modules[f"_ffsm_fmu_plant_{tag}.dynamics"]
    assert fmu_dyn is not plant.dynamics and "resources" in fmu_dyn.__file__
    fmu_kernels = sys.modules[f"_ffsm_fmu_plant_{tag}.kernels"]  # the compiled kernels travel inside the FMU
    assert "resources" in fmu_kernels.__file__ and fmu_dyn.kernels is fmu_kernels


@pytest.mark.slow
def test_validate_on_the_fmu_equals_the_numpy_plant(fmu_path: Path) -> None:
    from validation.campaign import CampaignOptions, run_campaign

    shipped = Path(__file__).resolve().parents[2] / "models" / "policy.onnx"
    controller = "policy" if shipped.is_file() else "gjm-dls"
    results = {}
    for plant_name in ("numpy", "fmu"):
        opts = CampaignOptions(scenarios=("paper",), controllers=(controller,), model=shipped, plant=plant_name,
                               fmu=fmu_path)
        (summary,), _ = run_campaign(opts)
        results[plant_name] = summary
    a, b = results["numpy"], results["fmu"]
    assert a["runs"] == b["runs"] == 4 and a["successes"] == b["successes"] and a["passed"] == b["passed"]
    for ra, rb in zip(a["records"], b["records"], strict=True):
        for key, va in ra.items():
            if isinstance(va, float):
                assert va == pytest.approx(rb[key], abs=1e-9), key
            else:
                assert va == rb[key], key


def test_the_fmu_takes_a_target_of_the_reach_domain_per_run(fmu_path: Path) -> None:
    """Any target of the reach domain goes into the FMU's target parameters, one per run (random-targets)."""
    from plant.batch import sample_pairs
    from plant.domain import DEFAULT_DOMAIN
    from plant.kinematics import arm_pose_B
    from validation.campaign import CampaignOptions, run_campaign
    from validation.harness import LoopConfig
    from validation.plants import FmuPlant

    starts, targets = sample_pairs(3, 5, DEFAULT_DOMAIN)
    plant = FmuPlant(fmu_path, DT, targets.position, targets.direction)
    plant.reset(starts, np.asarray(PAPER_BASE_POSITION))
    try:
        d_et_vr = plant.vr["d_et"]
        arm = arm_pose_B(starts)
        expected, _ = task_errors(arm.ee_position + PAPER_BASE_POSITION, arm.ee_direction, targets.position,
                                  targets.direction)
        for i in range(3):
            assert plant.instances[i].getReal([d_et_vr])[0] == pytest.approx(expected[i], abs=1e-9)
        assert len(set(np.round(expected, 6))) == 3
    finally:
        plant.close()
    results = {}
    for plant_name in ("numpy", "fmu"):
        opts = CampaignOptions(scenarios=("random-targets",), controllers=("gjm-dls",), plant=plant_name,
                               fmu=fmu_path, runs=2, loop=LoopConfig(max_steps=60))
        (summary,), _ = run_campaign(opts)
        results[plant_name] = summary
    for ra, rb in zip(results["numpy"]["records"], results["fmu"]["records"], strict=True):
        assert ra["target_position"] == rb["target_position"]
        assert ra["final_d_et_m"] == pytest.approx(rb["final_d_et_m"], abs=1e-9)
