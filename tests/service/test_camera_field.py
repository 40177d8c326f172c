"""The sessions API's hand-camera field: a step's ``target_in_ee`` reaches the session's estimator; and the
offset the service learns from the base's attitude with ``FFSM_ATTITUDE_OFFSET``."""

from __future__ import annotations

import numpy as np
import pytest

from plant.dynamics import PlantState, step
from plant.kinematics import arm_pose_B, quat_to_rotation, rotate_vector
from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION

STATE = {"joint_angles": [0.635, -0.474, -0.423, -0.19, 0.727, -0.072, 0.0], "base_position": [0.0, 0.0, 1.0],
         "base_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


def _view(st: PlantState) -> np.ndarray:
    """The target point in the end-effector frame of state ``st`` (one run), ``(3,)`` m."""
    arm = arm_pose_B(st.joint_angles[None])
    R = quat_to_rotation(st.base_quaternion_wxyz[None])
    R_I_E = (R @ arm.link_rotations[:, 7])[0]
    p_E = (st.base_position[None] + rotate_vector(R, arm.ee_position))[0]
    return R_I_E.T @ (np.array(PAPER_TARGET_POSITION) - p_E)


def _direction(st: PlantState) -> np.ndarray:
    arm = arm_pose_B(st.joint_angles[None])
    R_I_E = (quat_to_rotation(st.base_quaternion_wxyz[None]) @ arm.link_rotations[:, 7])[0]
    return R_I_E.T @ np.array(PAPER_TARGET_DIRECTION, float)


def _estimated(body: dict) -> PlantState:
    e = body["estimate"]
    return PlantState(np.array(e["base_position"]), np.array(e["base_quaternion_wxyz"]), np.array(e["joint_angles"]))


def test_a_camera_view_corrects_a_biased_encoder(client) -> None:
    """A short closed loop through the API, every encoder reading +3°: with the camera's view of the
    true state (``target_in_ee``), the session's estimate sees the target as the camera does (within
    1 cm); without it the estimate's view is ≥ 5 cm off and its offset stays zero."""
    bias = np.deg2rad(3.0)
    truth: dict[str, PlantState] = {}
    sessions: dict[str, str] = {}
    last: dict[str, dict] = {}
    for name in ("camera", "plain"):
        truth[name] = PlantState(np.array(STATE["base_position"]), np.array(STATE["base_quaternion_wxyz"]),
                                 np.array(STATE["joint_angles"]))
        sessions[name] = client.post("/v1/sessions", json={**STATE, "joint_angles": (
            truth[name].joint_angles + bias).tolist()}).json()["id"]
    for _ in range(60):
        for name, sid in sessions.items():
            t = truth[name]
            body = {"joint_angles": (t.joint_angles + bias).tolist(), "base_position": t.base_position.tolist(),
                    "base_quaternion_wxyz": t.base_quaternion_wxyz.tolist()}
            if name == "camera":
                body["target_in_ee"] = {"position": _view(t).tolist(), "direction": _direction(t).tolist(),
                                        "position_std": 0.002}
            r = client.post(f"/v1/sessions/{sid}/step", json=body)
            assert r.status_code == 200, r.text
            last[name] = r.json() | {"truth": t}  # the estimate is of the state the step was for
            truth[name] = step(t, np.array(last[name]["joint_rates"]), 0.03)[0]
    cam, plain = last["camera"], last["plain"]
    assert plain["estimate"]["joint_offset"] == [0.0] * 7
    assert np.abs(cam["estimate"]["joint_offset"]).max() > np.deg2rad(0.5)
    err_cam = np.linalg.norm(_view(_estimated(cam)) - _view(cam["truth"]))
    err_plain = np.linalg.norm(_view(_estimated(plain)) - _view(plain["truth"]))
    assert err_plain > 0.05 and err_cam < 0.01
    assert {"d_min_lower", "speed"} <= cam["safety"].keys()


def test_with_the_attitude_offset_a_session_learns_a_shoulder_bias_without_a_camera(model_path) -> None:
    """``FFSM_ATTITUDE_OFFSET``: the same loop, the shoulder's encoder +1° and no camera; the base's attitude
    in each step's body shows the offset, which the served estimate takes out, and the base's moments of inertia
    learnt with it stay the model's; the default service's offset and moments stay 0."""
    from tests.service.conftest import make_client

    bias = np.zeros(7)
    bias[0] = np.deg2rad(1.0)
    offsets, inertia = {}, {}
    for on in (True, False):
        with make_client(model_path, attitude_offset=on) as client:
            assert client.get("/v1/model").json()["attitude_offset"] is on
            t = PlantState(np.array(STATE["base_position"]), np.array(STATE["base_quaternion_wxyz"]),
                           np.array(STATE["joint_angles"]))
            sid = client.post("/v1/sessions", json={**STATE, "joint_angles": (t.joint_angles + bias).tolist()}).json()["id"]
            for _ in range(300):
                r = client.post(f"/v1/sessions/{sid}/step", json={
                    "joint_angles": (t.joint_angles + bias).tolist(), "base_position": t.base_position.tolist(),
                    "base_quaternion_wxyz": t.base_quaternion_wxyz.tolist()})
                assert r.status_code == 200, r.text
                t = step(t, np.array(r.json()["joint_rates"]), 0.03)[0]
            offsets[on] = np.rad2deg(r.json()["estimate"]["joint_offset"])
            inertia[on] = r.json()["estimate"]["base_inertia_error"]
    assert offsets[False].tolist() == [0.0] * 7 and inertia[False] == [0.0] * 3
    assert abs(offsets[True][0] - 1.0) < 0.05 and np.abs(offsets[True][1:]).max() < 0.1
    assert len(inertia[True]) == 3 and np.abs(inertia[True]).max() < 0.02  # the plant's base is the model's


@pytest.mark.parametrize(("field", "loc"), [
    ({"position": [0.0, 0.0, 1.0], "direction": [0.0, 0.0, 0.0]}, ["body", "target_in_ee", "direction"]),
    ({"position": [0.0, 0.0], "direction": [0.0, 1.0, 0.0]}, ["body", "target_in_ee", "position"]),
    ({"position": [0.0, 0.0, 1.0], "direction": [0.0, 1.0, 0.0], "position_std": 0.0},
     ["body", "target_in_ee", "position_std"]),
    ({"position": [0.0, 0.0, 1.0], "direction": [0.0, 1.0, 0.0], "range": 1.0}, ["body", "target_in_ee", "range"]),
])
def test_a_bad_camera_field_is_422_naming_it(client, field: dict, loc: list) -> None:
    sid = client.post("/v1/sessions", json=STATE).json()["id"]
    r = client.post(f"/v1/sessions/{sid}/step", json={"target_in_ee": field})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == loc
