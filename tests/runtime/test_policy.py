"""The ONNX policy: contract checks at load time, inference single / batched / threaded."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from plant import model_format as mf
from plant.batch import EnvConfig
from plant.controllers import DLSConfig
from plant.observation import DEFAULT_OBSERVATION_PARAMS, ObservationParams
from runtime import Policy, PolicyLike, PolicyLoadError, TargetDomain, TargetOutsideDomain
from runtime.policy import AnyTarget, BoxTarget, SingleTarget
from tests.runtime.models import ACTION_LIMIT, DT, constant_model, default_metadata, mlp_model, save

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "policy.onnx"


def test_loads_and_exposes_metadata(policy: Policy, policy_path: Path) -> None:
    import hashlib

    assert policy.model_id == hashlib.sha256(policy_path.read_bytes()).hexdigest()
    assert policy.action_limit == ACTION_LIMIT and policy.dt == DT
    assert policy.version == "test-0.1"
    assert isinstance(policy.target_domain, SingleTarget) and policy.target_domain.kind == "single"
    assert policy.observation_params == DEFAULT_OBSERVATION_PARAMS
    assert isinstance(policy, PolicyLike)
    desc = policy.describe()
    json.dumps(desc)
    assert desc["observation_layout"] == json.loads(mf.layout_json())
    assert desc["training_config"] == {"algorithm": "test", "hidden": [16]}
    assert ObservationParams.from_json(desc["observation_params"]) == DEFAULT_OBSERVATION_PARAMS


def test_infer_matches_onnxruntime_single_and_batched(policy: Policy, policy_path: Path) -> None:
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((64, mf.OBS_DIM))
    ref = ort.InferenceSession(str(policy_path)).run(None, {"observation": obs.astype(np.float32)})[0]
    out = policy.infer(obs)
    assert out.shape == (64, 7) and out.dtype == np.float64
    np.testing.assert_allclose(out, ref, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(policy.infer(obs[3]), ref[3], rtol=1e-6, atol=1e-7)
    assert np.all(np.abs(out) <= ACTION_LIMIT + 1e-7)


def test_a_single_observation_through_the_io_binding_equals_a_plain_run(policy: Policy, policy_path: Path) -> None:
    """One observation goes through the thread's IO binding: bit for bit what onnxruntime's ``run`` gives,
    however its input is laid out (float64, float32, a non-contiguous row), and each call its own array."""
    rng = np.random.default_rng(5)
    obs = rng.standard_normal((20, 2 * mf.OBS_DIM))[:, ::2]  # non-contiguous rows
    sess = ort.InferenceSession(str(policy_path))
    outs = []
    for row in obs:
        want = sess.run(None, {"observation": np.ascontiguousarray(row[None], dtype=np.float32)})[0][0]
        for given in (row, row.astype(np.float32), row[None]):
            got = policy.infer(given)
            np.testing.assert_array_equal(got.reshape(7), want.astype(np.float64))
        outs.append(got)
    assert len({id(o) for o in outs}) == len(outs) and not np.array_equal(outs[0], outs[1])


def test_infer_is_thread_safe(policy: Policy) -> None:
    rng = np.random.default_rng(2)
    obs = rng.standard_normal((200, mf.OBS_DIM))
    expected = policy.infer(obs)
    with ThreadPoolExecutor(max_workers=8) as pool:
        rows = list(pool.map(lambda i: policy.infer(obs[i]), range(200)))
    np.testing.assert_array_equal(np.stack(rows), expected)


def test_infer_rejects_wrong_observation_shape(policy: Policy) -> None:
    with pytest.raises(ValueError, match=rf"observation: expected shape \({mf.OBS_DIM},\)"):
        policy.infer(np.zeros((2, mf.OBS_DIM - 1)))


# -- bad model files --------------------------------------------------------------------------

def _bad(tmp_path: Path, name: str, data: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.onnx"
    with pytest.raises(PolicyLoadError, match=r"nope\.onnx.*not found"):
        Policy(path)


def test_empty_file(tmp_path: Path) -> None:
    with pytest.raises(PolicyLoadError, match=r"empty\.onnx.*is empty"):
        Policy(_bad(tmp_path, "empty.onnx", b""))


def test_truncated_file(tmp_path: Path) -> None:
    data = mlp_model().SerializeToString()
    with pytest.raises(PolicyLoadError, match=r"cut\.onnx.*not a loadable ONNX model"):
        Policy(_bad(tmp_path, "cut.onnx", data[: len(data) // 2]))


def test_garbage_file(tmp_path: Path) -> None:
    with pytest.raises(PolicyLoadError, match=r"junk\.onnx.*not a loadable ONNX model"):
        Policy(_bad(tmp_path, "junk.onnx", b"this is not a model\x00\x01" * 50))


def test_directory_instead_of_file(tmp_path: Path) -> None:
    with pytest.raises(PolicyLoadError, match="cannot be read"):
        Policy(tmp_path)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"obs_dim": mf.OBS_DIM - 1},
     rf"'observation' must have shape \(batch, {mf.OBS_DIM}\), got \['batch', {mf.OBS_DIM - 1}\]"),
    ({"act_dim": 6}, r"'joint_rates' must have shape \(batch, 7\)"),
    ({"input_name": "obs"}, r"exactly one input named 'observation', got \['obs'\]"),
    ({"batch": 4}, r"batch axis must be dynamic or 1, got 4"),
])
def test_wrong_io(tmp_path: Path, kwargs: dict, message: str) -> None:
    path = save(mlp_model(**kwargs), tmp_path / "io.onnx")
    with pytest.raises(PolicyLoadError, match=message) as info:
        Policy(path)
    assert "io.onnx" in str(info.value)


@pytest.mark.parametrize(("override", "message"), [
    ({mf.KEY_FORMAT_VERSION: "1", mf.KEY_OBSERVATION_PARAMS: None},
     r"ffsm.format_version is '1', this runtime reads format '2'"),
    ({mf.KEY_OBSERVATION_PARAMS: None}, r"metadata_props lack \['ffsm.observation_params'\]"),
    ({mf.KEY_ACTION_LIMIT: None}, r"metadata_props lack \['ffsm.action_limit'\]"),
    ({mf.KEY_DT: None, mf.KEY_TARGET_DOMAIN: None}, r"lack \['ffsm.dt', 'ffsm.target_domain'\]"),
    ({mf.KEY_ACTION_LIMIT: "fast"}, r"ffsm.action_limit must be a number, got 'fast'"),
    ({mf.KEY_ACTION_LIMIT: "-0.1"}, r"ffsm.action_limit must be a positive finite number"),
    ({mf.KEY_DT: "nan"}, r"ffsm.dt must be a positive finite number"),
    ({mf.KEY_OBSERVATION_LAYOUT: "[["}, r"ffsm.observation_layout is not JSON"),
    ({mf.KEY_OBSERVATION_LAYOUT: json.dumps([["base_position", 3, "m"]])}, r"observation layout differs"),
    ({mf.KEY_OBSERVATION_LAYOUT: mf.layout_json().replace('"d_min", 1, "m"', '"d_min", 1, "mm"')},
     r"block 16: model \['d_min', 1, 'mm'\], runtime \['d_min', 1, 'm'\]"),
    ({mf.KEY_TARGET_DOMAIN: json.dumps({"kind": "sphere"})}, r"ffsm.target_domain: .*kind must be one of"),
    ({mf.KEY_TARGET_DOMAIN: json.dumps({"kind": "single", "position": [1, 2]})}, r"'position' must be 3 finite"),
    ({mf.KEY_TRAINING_CONFIG: "{oops"}, r"ffsm.training_config is not JSON"),
])
def test_wrong_metadata(tmp_path: Path, override: dict, message: str) -> None:
    path = save(mlp_model(metadata=default_metadata(**override)), tmp_path / "meta.onnx")
    with pytest.raises(PolicyLoadError, match=message) as info:
        Policy(path)
    assert "meta.onnx" in str(info.value)


@pytest.mark.parametrize(("rates", "message"), [
    ([0.3, 0, 0, 0, 0, 0, 0], r"exceeds the declared action limit 0.15 rad/s"),
    ([float("nan")] + [0.0] * 6, r"self-test output is not finite"),
    ([float("inf")] + [0.0] * 6, r"self-test output is not finite"),
])
def test_self_test_refuses_outputs_outside_the_contract(tmp_path: Path, rates: list, message: str) -> None:
    with pytest.raises(PolicyLoadError, match=message) as info:
        Policy(save(constant_model(rates), tmp_path / "const.onnx"))
    assert "const.onnx" in str(info.value)


def test_load_error_is_a_value_error(tmp_path: Path) -> None:
    assert issubclass(PolicyLoadError, ValueError)  # the ffsm CLI reports ValueErrors cleanly


# -- target domains --------------------------------------------------------------------------

def test_single_target_domain() -> None:
    dom = TargetDomain.from_json(mf.single_target_domain((0.5, 1.6, 1.0), (0.0, 1.0, 0.0)))
    assert dom.contains([0.5, 1.6, 1.0], [0, 2.0, 0]).tolist() == [True]
    inside = dom.contains(np.array([[0.5, 1.6, 1.0], [0.5, 1.7, 1.0], [0.5, 1.6, 1.0]]),
                          np.array([[0, 1, 0], [0, 1, 0], [1, 0, 0]]))
    assert inside.tolist() == [True, False, False]
    with pytest.raises(TargetOutsideDomain, match=r"target_position is 0.1 m from the one target"):
        dom.check([0.5, 1.7, 1.0], [0, 1, 0])
    with pytest.raises(TargetOutsideDomain, match=r"target_direction is 1.571 rad from"):
        dom.check([0.5, 1.6, 1.0], [1, 0, 0])


def test_box_target_domain() -> None:
    dom = TargetDomain.from_json({"kind": "box", "position_low": [0, 1, 0.5], "position_high": [1, 2, 1.5],
                                  "direction": [0, 1, 0], "max_angle": 0.5})
    assert dom.contains([[0.5, 1.6, 1.0], [0.5, 2.5, 1.0], [0.5, 1.6, 1.0]],
                        [[0, 1, 0], [0, 1, 0], [0, 0, 1]]).tolist() == [True, False, False]
    with pytest.raises(TargetOutsideDomain, match=r"0.5 m outside the trained target box"):
        dom.check([0.5, 2.5, 1.0], [0, 1, 0])
    np.testing.assert_allclose(dom.default_target[0], [0.5, 1.6, 1.0])
    with pytest.raises(ValueError, match="max_angle"):
        TargetDomain.from_json({"kind": "box", "position_low": [0, 0, 0], "position_high": [1, 1, 1],
                                "direction": [0, 1, 0], "max_angle": 4})


def test_target_errors_carry_the_field_and_the_run() -> None:
    dom = TargetDomain.from_json(mf.single_target_domain((0.5, 1.6, 1.0), (0.0, 1.0, 0.0)))
    p = np.array([[0.5, 1.6, 1.0], [0.5, 1.6, 1.0], [0.9, 1.6, 1.0], [0.9, 1.6, 1.0]])
    d = np.array([[0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]])
    inside, violations = dom.violations(p, d)
    assert inside.tolist() == [True, False, False, False]
    assert [(v.row, v.fields) for v in violations] == [
        (1, ("target_direction",)), (2, ("target_position",)), (3, ("target_position", "target_direction"))]
    with pytest.raises(TargetOutsideDomain, match=r"^target outside the model's target domain: run 1: target_direction "
                                                  r".* \| run 2: target_position .* \| run 3: target_position") as info:
        dom.check(p, d)
    assert info.value.field == "target_direction" and len(info.value.violations) == 3
    with pytest.raises(TargetOutsideDomain, match=r"domain: target_direction is 1.571 rad") as info:
        dom.check(p[1], d[1])  # one run: no run prefix
    assert info.value.field == "target_direction"


def test_target_domain_kinds_round_trip_and_refuse_unknown_keys() -> None:
    single = mf.single_target_domain((0.5, 1.6, 1.0), (0.0, 2.0, 0.0))
    box = {"kind": "box", "position_low": [0.0, 1.0, 0.5], "position_high": [1.0, 2.0, 1.5], "direction": [0, 1, 0],
           "max_angle": 0.5}
    for spec, cls in ((single, SingleTarget), (box, BoxTarget), ({"kind": "any"}, AnyTarget)):
        dom = TargetDomain.from_json(json.dumps(spec))
        assert type(dom) is cls and dom.to_json() == spec
        assert TargetDomain.from_json(dom.to_json()) == dom
    anywhere = AnyTarget()
    assert anywhere.contains([[9.0, 9, 9], [-9, 0, 0]], [[1.0, 0, 0], [0, 0, -1]]).tolist() == [True, True]
    with pytest.raises(ValueError, match=r"unknown keys \['position_tolerence'\] for kind 'single'"):
        TargetDomain.from_json(single | {"position_tolerence": 0.1})
    with pytest.raises(ValueError, match=r"'angle_tolerance' must be a non-negative number, got -1"):
        TargetDomain.from_json(single | {"angle_tolerance": -1})
    with pytest.raises(ValueError, match=r"'direction' must be non-zero"):
        TargetDomain.from_json(box | {"direction": [0, 0, 0]})
    with pytest.raises(ValueError, match=r"position_low must not exceed position_high"):
        TargetDomain.from_json(box | {"position_low": [2, 0, 0]})
    with pytest.raises(ValueError, match=r"expected a JSON object, got list"):
        TargetDomain.from_json("[1, 2]")


# -- observation parameters ------------------------------------------------------------------

def test_observation_params_are_read_from_the_metadata(tmp_path: Path) -> None:
    slow = ObservationParams(DLSConfig(qdot_max=0.05), K_d=5.0, K_a=50.0)
    path = save(mlp_model(metadata=default_metadata(slow)), tmp_path / "slow.onnx")
    assert Policy(path).observation_params == slow


@pytest.mark.parametrize(("params", "message"), [
    ({"dls": DEFAULT_OBSERVATION_PARAMS.to_json()["dls"], "K_d": 10.0},
     r"ffsm.observation_params: .*missing field\(s\) \['K_a'\]"),
    (DEFAULT_OBSERVATION_PARAMS.to_json() | {"K_x": 1.0}, r"ffsm.observation_params: .*unknown field\(s\) \['K_x'\]"),
    (DEFAULT_OBSERVATION_PARAMS.to_json() | {"dls": {"qdot_max": 0.15}}, r"missing field\(s\) \['dls\.damping'"),
    (DEFAULT_OBSERVATION_PARAMS.to_json() | {"dls": DEFAULT_OBSERVATION_PARAMS.to_json()["dls"] | {"qdot_max": -1}},
     r"ffsm.observation_params: .*invalid dls.qdot_max"),
    (DEFAULT_OBSERVATION_PARAMS.to_json() | {"K_a": "100"}, r"field 'K_a' must be a number"),
    ("{oops", r"ffsm.observation_params: .*Expecting"),
])
def test_observation_params_that_the_runtime_cannot_reproduce_are_refused(tmp_path: Path, params: object,
                                                                            message: str) -> None:
    value = params if isinstance(params, str) else json.dumps(params)
    path = save(mlp_model(metadata=default_metadata(**{mf.KEY_OBSERVATION_PARAMS: value})), tmp_path / "obs.onnx")
    with pytest.raises(PolicyLoadError, match=message) as info:
        Policy(path)
    assert "obs.onnx" in str(info.value)


def test_shipped_model_loads() -> None:
    policy = Policy(SHIPPED)
    assert policy.infer(np.zeros(mf.OBS_DIM)).shape == (7,)
    # trained at the default env's rate limit (0.15 rad/s) and gains, with the ``dls-limits`` feature
    assert policy.observation_params == EnvConfig(dls_feature="dls-limits").observation_params
