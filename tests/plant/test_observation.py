"""The observation builder and its inverse, the parameters a policy file records, the metadata writer."""

import json

import numpy as np
import onnx
import pytest

from plant import model_format as mf
from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import DLSConfig
from plant.dynamics import PlantState, kinematics
from plant.observation import (
    DEFAULT_OBSERVATION_PARAMS,
    OBS_DIM,
    ObservationParams,
    build_observation,
    observation_slices,
    unpack_observation,
)

SL = observation_slices()


def _states(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return PlantState(rng.normal(size=(n, 3)), q / np.linalg.norm(q, axis=-1, keepdims=True), rng.uniform(-2, 2, (n, 7)))


def test_unpack_inverts_build():
    st = _states(6)
    rng = np.random.default_rng(1)
    last, tp, td = rng.normal(size=(6, 7)) * 0.1, rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    obs, der = build_observation(st, kinematics(st), last, tp, td)
    parts = unpack_observation(obs)
    np.testing.assert_allclose(parts.state.joint_angles, st.joint_angles, atol=0)
    np.testing.assert_allclose(parts.state.base_position, st.base_position, atol=0)
    np.testing.assert_allclose(parts.state.base_quaternion_wxyz, st.base_quaternion_wxyz, atol=1e-15)
    np.testing.assert_allclose(parts.last_action, last, atol=0)
    np.testing.assert_allclose(parts.target_position, tp, atol=0)
    np.testing.assert_allclose(parts.target_direction, td / np.linalg.norm(td, axis=-1, keepdims=True), atol=1e-15)
    np.testing.assert_array_equal(parts.blocks["dls_rates"], der["dls_rates"])
    assert sum(b.shape[-1] for b in parts.blocks.values()) == OBS_DIM
    with pytest.raises(ValueError, match=r"observation: expected shape \(\.\.\., 59\)"):
        unpack_observation(np.zeros((2, 52)))


def test_measured_base_velocities_replace_the_model_ones_and_nothing_else():
    st = _states(3)
    kin = kinematics(st)
    last = np.full((3, 7), 0.1)
    model, _ = build_observation(st, kin, last, [0.5, 1.6, 1.0], [0, 1, 0])
    v, w = np.array([1.0, 2.0, 3.0]), np.array([[4.0, 5.0, 6.0]] * 3)
    measured, _ = build_observation(st, kin, last, [0.5, 1.6, 1.0], [0, 1, 0], base_linear_velocity=v,
                                    base_angular_velocity=w)
    np.testing.assert_array_equal(measured[:, SL["base_linear_velocity"]], np.broadcast_to(v, (3, 3)))
    np.testing.assert_array_equal(measured[:, SL["base_angular_velocity"]], w)
    keep = np.ones(OBS_DIM, bool)
    keep[SL["base_linear_velocity"]] = keep[SL["base_angular_velocity"]] = False
    np.testing.assert_array_equal(measured[:, keep], model[:, keep])
    with pytest.raises(ValueError, match="base_angular_velocity: expected finite"):
        build_observation(st, kin, last, [0.5, 1.6, 1.0], [0, 1, 0], base_angular_velocity=[np.nan, 0, 0])


def test_observation_params_change_the_features_they_define():
    st = _states(4, seed=3)
    kin = kinematics(st)
    far = np.array([3.0, -3.0, 3.0])
    slow = ObservationParams(DLSConfig(qdot_max=0.05), K_d=1.0, K_a=10.0)
    base, _ = build_observation(st, kin, np.zeros((4, 7)), far, [0, 1, 0])
    obs, der = build_observation(st, kin, np.zeros((4, 7)), far, [0, 1, 0], slow)
    assert np.abs(base[:, SL["dls_rates"]]).max() == pytest.approx(0.15)
    assert np.abs(obs[:, SL["dls_rates"]]).max() == pytest.approx(0.05)
    d, a = der["d_et"], der["a_et"]
    np.testing.assert_allclose(obs[:, SL["potential"]][:, 0], -1.0 * d + 10.0 / ((d + 1) * (a + 1)))


def test_observation_params_json_round_trip_and_errors():
    p = ObservationParams(DLSConfig(position_gain=2.0, qdot_max=0.05), K_d=3.0, K_a=30.0)
    assert ObservationParams.from_json(json.loads(json.dumps(p.to_json()))) == p
    assert ObservationParams.from_json(DEFAULT_OBSERVATION_PARAMS.to_json()) == DEFAULT_OBSERVATION_PARAMS
    good = p.to_json()
    with pytest.raises(ValueError, match=r"missing field\(s\) \['K_a'\]"):
        ObservationParams.from_json({k: v for k, v in good.items() if k != "K_a"})
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['dls.integral_gain'\]"):
        ObservationParams.from_json({**good, "dls": {**good["dls"], "integral_gain": 1.0}})
    with pytest.raises(ValueError, match=r"missing field\(s\) \['dls.damping'\]"):
        ObservationParams.from_json({**good, "dls": {k: v for k, v in good["dls"].items() if k != "damping"}})
    with pytest.raises(ValueError, match="field 'K_d' must be a number"):
        ObservationParams.from_json({**good, "K_d": "ten"})
    with pytest.raises(ValueError, match="invalid dls.qdot_max"):
        ObservationParams.from_json({**good, "dls": {**good["dls"], "qdot_max": -1.0}})


def test_the_limits_feature_round_trips_and_older_files_parse_unchanged():
    from plant.barrier import CollisionBarrier
    from plant.controllers import LimitsConfig

    dls = DLSConfig(qdot_max=0.1)
    p = ObservationParams(dls, K_d=3.0, K_a=30.0, limits=LimitsConfig(dls=dls, barrier=CollisionBarrier(gamma=2.0),
                                                                      limit_zone=0.5))
    js = json.loads(json.dumps(p.to_json()))
    assert ObservationParams.from_json(js) == p
    assert "limits" not in DEFAULT_OBSERVATION_PARAMS.to_json()  # what files without the feature record
    assert p.kernel_params[6] == 1.0 and DEFAULT_OBSERVATION_PARAMS.kernel_params[6] == 0.0
    with pytest.raises(ValueError, match=r"missing field\(s\) \['limits.barrier.gamma'\]"):
        ObservationParams.from_json({**js, "limits": {**js["limits"], "barrier": {
            k: v for k, v in js["limits"]["barrier"].items() if k != "gamma"}}})
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['limits.horizon'\]"):
        ObservationParams.from_json({**js, "limits": {**js["limits"], "horizon": 3}})
    with pytest.raises(ValueError, match=r"'limits.joint_lower' must be a list of 7 numbers"):
        ObservationParams.from_json({**js, "limits": {**js["limits"], "joint_lower": [0.0]}})
    with pytest.raises(ValueError, match="limits.dls must be the feature's dls"):
        ObservationParams(DLSConfig(), limits=LimitsConfig(dls=dls))
    with pytest.raises(ValueError, match="dls_feature: expected one of"):
        EnvConfig(dls_feature="pid")
    assert EnvConfig(dls_feature="dls-limits").observation_params.limits == LimitsConfig(dls=DLSConfig())


def test_env_builds_its_observation_with_its_observation_params():
    cfg = EnvConfig(qdot_max=0.05)
    assert cfg.observation_params.dls.qdot_max == 0.05
    b = ManipulatorBatch(4, cfg, seed=0)
    b.reset(target_position=[3.0, -3.0, 3.0])
    assert np.abs(b.obs[:, SL["dls_rates"]]).max() == pytest.approx(0.05)


def test_batch_state_dict_resumes_exactly():
    a = ManipulatorBatch(3, EnvConfig(max_steps=50), seed=7)
    a.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        a.step(rng.uniform(-0.15, 0.15, (3, 7)))
    b = ManipulatorBatch(3, EnvConfig(max_steps=50), seed=99)
    b.load_state_dict(a.state_dict())
    np.testing.assert_array_equal(a.obs, b.obs)
    for _ in range(40):
        act = rng.uniform(-0.15, 0.15, (3, 7))
        ra, rb = a.step(act), b.step(act)
        for x, y in zip(ra[:4], rb[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        done = np.flatnonzero(ra[2] | ra[3])
        a.reset(done)
        b.reset(done)
        np.testing.assert_array_equal(a.obs, b.obs)
    with pytest.raises(ValueError, match=r"joint_angles of shape \(3, 7\) for a batch of 2 envs"):
        ManipulatorBatch(2).load_state_dict(a.state_dict())


def test_set_metadata_is_the_one_writer():
    model = onnx.ModelProto()
    mf.set_metadata(model, {mf.KEY_DT: "0.03", mf.KEY_ACTION_LIMIT: "0.15"})
    mf.set_metadata(model, {mf.KEY_DT: "0.05", mf.KEY_OBSERVATION_PARAMS: json.dumps(DEFAULT_OBSERVATION_PARAMS.to_json())})
    meta = {e.key: e.value for e in model.metadata_props}
    assert meta[mf.KEY_DT] == "0.05" and meta[mf.KEY_ACTION_LIMIT] == "0.15"
    assert len(model.metadata_props) == 3
    assert mf.KEY_OBSERVATION_PARAMS in mf.REQUIRED_KEYS and mf.FORMAT_VERSION == "2"
    with pytest.raises(TypeError, match="metadata 'ffsm.dt': values are strings"):
        mf.set_metadata(model, {mf.KEY_DT: 0.03})  # type: ignore[dict-item]
