"""Small ONNX policies built with ``onnx.helper`` that satisfy :mod:`plant.model_format`.

Used by the runtime and service tests (no torch): a 2-layer tanh MLP whose output is
``action_limit * tanh(...)``, with the metadata a trained model carries.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from plant import model_format as mf
from plant.observation import DEFAULT_OBSERVATION_PARAMS, ObservationParams
from plant.params import CONTROL_DT, JOINT_RATE_LIMIT, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION

ACTION_LIMIT = JOINT_RATE_LIMIT
DT = CONTROL_DT


def default_metadata(observation_params: ObservationParams = DEFAULT_OBSERVATION_PARAMS,
                     **overrides: str | None) -> dict[str, str]:
    """The metadata of a trained model (format 2); ``overrides`` replace keys, ``None`` drops one."""
    meta: dict[str, str | None] = {
        mf.KEY_FORMAT_VERSION: mf.FORMAT_VERSION,
        mf.KEY_OBSERVATION_LAYOUT: mf.layout_json(),
        mf.KEY_ACTION_LIMIT: str(ACTION_LIMIT),
        mf.KEY_DT: str(DT),
        mf.KEY_TARGET_DOMAIN: json.dumps(mf.single_target_domain(PAPER_TARGET_POSITION, PAPER_TARGET_DIRECTION)),
        mf.KEY_OBSERVATION_PARAMS: json.dumps(observation_params.to_json()),
        mf.KEY_MODEL_VERSION: "test-0.1",
        mf.KEY_TRAINING_CONFIG: json.dumps({"algorithm": "test", "hidden": [16]}),
    }
    meta.update(overrides)
    return {k: v for k, v in meta.items() if v is not None}


def mlp_model(seed: int = 0, hidden: int = 16, obs_dim: int = mf.OBS_DIM, act_dim: int = mf.ACTION_DIM,
              metadata: dict[str, str] | None = None, scale: float = 0.05, bias: float = 0.0,
              input_name: str = mf.INPUT_NAME, batch: str | int = "batch") -> onnx.ModelProto:
    """``action_limit * tanh(W2 tanh(W1 x + b1) + b2)`` with small random weights."""
    rng = np.random.default_rng(seed)
    w1 = (scale * rng.standard_normal((obs_dim, hidden))).astype(np.float32)
    b1 = np.zeros(hidden, np.float32)
    w2 = rng.standard_normal((hidden, act_dim)).astype(np.float32)
    b2 = np.full(act_dim, bias, np.float32)
    lim = np.array(ACTION_LIMIT, np.float32)
    inits = [numpy_helper.from_array(a, n) for a, n in ((w1, "W1"), (b1, "b1"), (w2, "W2"), (b2, "b2"), (lim, "lim"))]
    nodes = [
        helper.make_node("MatMul", [input_name, "W1"], ["h0"]),
        helper.make_node("Add", ["h0", "b1"], ["h1"]),
        helper.make_node("Tanh", ["h1"], ["h2"]),
        helper.make_node("MatMul", ["h2", "W2"], ["o0"]),
        helper.make_node("Add", ["o0", "b2"], ["o1"]),
        helper.make_node("Tanh", ["o1"], ["o2"]),
        helper.make_node("Mul", ["o2", "lim"], [mf.OUTPUT_NAME]),
    ]
    graph = helper.make_graph(
        nodes, "test_policy",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, [batch, obs_dim])],
        [helper.make_tensor_value_info(mf.OUTPUT_NAME, TensorProto.FLOAT, [batch, act_dim])],
        inits,
    )
    model = _model(graph, metadata)
    onnx.checker.check_model(model)
    return model


def constant_model(rates: list[float], metadata: dict[str, str] | None = None) -> onnx.ModelProto:
    """A policy that always proposes ``rates`` (NaN and inf allowed: to test the filter)."""
    value = np.asarray(rates, np.float32)[None, :]
    nodes = [
        helper.make_node("Slice", [mf.INPUT_NAME, "zero", "one", "one"], ["col"]),  # (N, 1)
        helper.make_node("Mul", ["col", "zero_f"], ["z"]),  # zeros (N, 1)
        helper.make_node("Add", ["z", "value"], [mf.OUTPUT_NAME]),  # broadcast to (N, 7)
    ]
    inits = [numpy_helper.from_array(np.array([0], np.int64), "zero"),
             numpy_helper.from_array(np.array([1], np.int64), "one"),
             numpy_helper.from_array(np.array(0.0, np.float32), "zero_f"),
             numpy_helper.from_array(value, "value")]
    graph = helper.make_graph(
        nodes, "constant_policy",
        [helper.make_tensor_value_info(mf.INPUT_NAME, TensorProto.FLOAT, ["batch", mf.OBS_DIM])],
        [helper.make_tensor_value_info(mf.OUTPUT_NAME, TensorProto.FLOAT, ["batch", mf.ACTION_DIM])],
        inits,
    )
    return _model(graph, metadata)


def _model(graph: onnx.GraphProto, metadata: dict[str, str] | None) -> onnx.ModelProto:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="ffsm-tests")
    model.ir_version = 8
    mf.set_metadata(model, default_metadata() if metadata is None else metadata)
    return model


def save(model: onnx.ModelProto, path: Path) -> Path:
    path.write_bytes(model.SerializeToString())
    return path


def sqrt_model(metadata: dict[str, str] | None = None) -> onnx.ModelProto:
    """``joint_rates = 0.01 · sqrt(base_position_x)`` in every column: finite for x ≥ 0, NaN for x < 0
    (a model that breaks only for some inputs, to test the filter's non-finite stop)."""
    nodes = [
        helper.make_node("Slice", [mf.INPUT_NAME, "zero", "one", "one"], ["x"]),  # (N, 1): base_position x
        helper.make_node("Sqrt", ["x"], ["r"]),
        helper.make_node("Mul", ["r", "gain"], ["g"]),
        helper.make_node("Add", ["g", "zeros7"], [mf.OUTPUT_NAME]),
    ]
    inits = [numpy_helper.from_array(np.array([0], np.int64), "zero"),
             numpy_helper.from_array(np.array([1], np.int64), "one"),
             numpy_helper.from_array(np.array(0.01, np.float32), "gain"),
             numpy_helper.from_array(np.zeros((1, mf.ACTION_DIM), np.float32), "zeros7")]
    graph = helper.make_graph(
        nodes, "sqrt_policy",
        [helper.make_tensor_value_info(mf.INPUT_NAME, TensorProto.FLOAT, ["batch", mf.OBS_DIM])],
        [helper.make_tensor_value_info(mf.OUTPUT_NAME, TensorProto.FLOAT, ["batch", mf.ACTION_DIM])],
        inits,
    )
    return _model(graph, metadata)


def deviation_from_teacher(policy, env_cfg, steps: int = 40, n: int = 64, seed: int = 5) -> tuple[float, np.ndarray]:
    """A shipped residual policy (a :class:`runtime.Policy`) flying ``n`` envs of ``env_cfg`` for
    ``steps`` steps: the largest deviation of its command from the observation's clipped
    ``dls_rates`` (its teacher's command), and the last observations."""
    from plant.batch import ManipulatorBatch
    from plant.observation import observation_slices

    dls = observation_slices()["dls_rates"]
    env = ManipulatorBatch(n, env_cfg, seed=seed)
    obs = env.reset()
    deviation = 0.0
    for _ in range(steps):
        out = policy.infer(obs)
        teacher = np.clip(obs[:, dls], -policy.action_limit, policy.action_limit)
        deviation = max(deviation, float(np.abs(out - teacher).max()))
        obs, *_ = env.step(out)
    return deviation, obs
