"""Latency of one control step of the runtime and of its parts (batch 1), plus batched throughput.

Prints one JSON object: p50 / p99 in µs per part and the 1-min load average before and after. Uses
models/policy.onnx when it exists, else a 2×200 tanh MLP with the same contract (built with onnx.helper).

``python bench/bench_runtime.py [REPEAT] [ROUNDS] [MODEL]``: with ``ROUNDS`` > 1 the whole-step figures
(stateless, session, 1000 runs in one call) are measured that many times in the one process, and their
medians and ranges are printed under ``"rounds"``; ``MODEL``: another ONNX policy than the shipped one (a
choosing policy's figures then include building its candidate block, ``"policy_candidate_block"``).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from plant.observation import OBS_DIM
from plant.params import N_JOINTS

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "policy.onnx"


def _mlp_2x200(path: Path) -> Path:
    from onnx import TensorProto, helper, numpy_helper

    from plant import model_format as mf
    from plant.observation import DEFAULT_OBSERVATION_PARAMS
    from plant.params import CONTROL_DT, JOINT_RATE_LIMIT, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION

    rng = np.random.default_rng(0)
    sizes = [mf.OBS_DIM, 200, 200, mf.ACTION_DIM]
    nodes, inits, x = [], [], mf.INPUT_NAME
    for i in range(3):
        w = (rng.standard_normal((sizes[i], sizes[i + 1])) / np.sqrt(sizes[i])).astype(np.float32)
        inits += [numpy_helper.from_array(w, f"W{i}"), numpy_helper.from_array(np.zeros(sizes[i + 1], np.float32), f"b{i}")]
        nodes += [helper.make_node("Gemm", [x, f"W{i}", f"b{i}"], [f"g{i}"]),
                  helper.make_node("Relu" if i < 2 else "Tanh", [f"g{i}"], [f"a{i}"])]
        x = f"a{i}"
    inits.append(numpy_helper.from_array(np.array(JOINT_RATE_LIMIT, np.float32), "lim"))
    nodes.append(helper.make_node("Mul", [x, "lim"], [mf.OUTPUT_NAME]))
    graph = helper.make_graph(nodes, "mlp", [helper.make_tensor_value_info(mf.INPUT_NAME, TensorProto.FLOAT, ["n", mf.OBS_DIM])],
                              [helper.make_tensor_value_info(mf.OUTPUT_NAME, TensorProto.FLOAT, ["n", 7])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    mf.set_metadata(model, {
        mf.KEY_FORMAT_VERSION: mf.FORMAT_VERSION, mf.KEY_OBSERVATION_LAYOUT: mf.layout_json(),
        mf.KEY_ACTION_LIMIT: str(JOINT_RATE_LIMIT), mf.KEY_DT: str(CONTROL_DT),
        mf.KEY_TARGET_DOMAIN: json.dumps(mf.single_target_domain(PAPER_TARGET_POSITION, PAPER_TARGET_DIRECTION)),
        mf.KEY_OBSERVATION_PARAMS: json.dumps(DEFAULT_OBSERVATION_PARAMS.to_json()),
        mf.KEY_MODEL_VERSION: "bench-2x200"})
    path.write_bytes(model.SerializeToString())
    return path


def _timeit(fn, repeat: int, warmup: int = 20) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    t = np.empty(repeat)
    clock = time.perf_counter_ns
    for i in range(repeat):
        t0 = clock()
        fn()
        t[i] = clock() - t0
    t /= 1e3
    return {"p50_us": round(float(np.percentile(t, 50)), 1), "p99_us": round(float(np.percentile(t, 99)), 1),
            "mean_us": round(float(t.mean()), 1), "min_us": round(float(t.min()), 1), "n": repeat}


def _ort_floor(path: Path, policy: Any, obs: np.ndarray, repeat: int) -> dict[str, Any]:
    """onnxruntime's own floor (a bare session, plain run and IO binding) against ``Policy.infer``."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    from plant.observation import with_candidates

    obs = with_candidates(obs, policy.observation_params).astype(np.float32)  # the graph's own input
    binding = sess.io_binding()
    binding.bind_cpu_input("observation", obs)
    binding.bind_output("joint_rates")
    return {"ort_run_floor": _timeit(lambda: sess.run(["joint_rates"], {"observation": obs}), repeat),
            "ort_iobinding_floor": _timeit(lambda: sess.run_with_iobinding(binding), repeat),
            "policy_infer": _timeit(lambda: policy.infer(obs[:, :OBS_DIM]), repeat),
            "policy_candidate_block": _timeit(lambda: with_candidates(obs[:, :OBS_DIM], policy.observation_params),
                                              repeat)}


def _estimator_and_filter(policy: Any, state: Any, q: np.ndarray, rng: np.random.Generator,
                          repeat: int) -> dict[str, Any]:
    """The estimator's update, and the safety filter free and with its barrier active."""
    from plant.kinematics import arm_kinematics_B
    from runtime import SafetyFilter, StateEstimator

    out: dict[str, Any] = {}
    est = StateEstimator(state, policy.dt)
    u = np.full((1, N_JOINTS), 0.01)
    out["estimator_update"] = _timeit(lambda: est.update(u, q + rng.uniform(-0.087, 0.087, N_JOINTS)), repeat)
    filt = SafetyFilter(policy.action_limit, policy.dt)
    arm = arm_kinematics_B(q[None])
    out["safety_filter_free"] = _timeit(lambda: filt(u, q[None], arm), repeat)
    # A configuration close to a self-collision: the projection is active.
    q_close = np.array([[0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]])
    u_close = np.array([[0.0, 0.0, 0.0, 0.15, 0.0, 0.02, 0.0]])
    for _ in range(400):  # fold the elbow until the barrier holds it
        q_close = q_close + policy.dt * filt(u_close, q_close)[0]
    arm_close = arm_kinematics_B(q_close)
    out["safety_filter_active"] = _timeit(lambda: filt(u_close, q_close, arm_close), repeat // 2)
    out["safety_filter_active"]["constraint"] = filt(u_close, q_close, arm_close)[1].row()["active"]
    return out


def _plant_parts(policy: Any, state: Any, q: np.ndarray, repeat: int) -> dict[str, Any]:
    """The plant code one stateless step at batch 1 calls: kinematics and the observation."""
    from plant.dynamics import PlantState, kinematics
    from plant.kinematics import arm_kinematics_B
    from plant.observation import build_observation

    st1 = PlantState(state.base_position[None], state.base_quaternion_wxyz[None], q[None])
    arm1 = arm_kinematics_B(q[None])
    kin1 = kinematics(st1, arm=arm1)
    tp, td = policy.target_domain.default_target
    u = np.full((1, N_JOINTS), 0.01)
    return {"plant_arm_kinematics_with_jacobians": _timeit(lambda: arm_kinematics_B(q[None]), repeat),
            "plant_kinematics_in_I": _timeit(lambda: kinematics(st1, arm=arm1), repeat),
            "plant_build_observation": _timeit(
                lambda: build_observation(st1, kin1, u, tp[None], td[None], policy.observation_params), repeat)}


def _controller_steps(ctl: Any, state: Any, q: np.ndarray, rng: np.random.Generator, repeat: int) -> dict[str, Any]:
    """Whole control steps: stateless, a session at batch 1, and a session of 1000 runs."""
    from plant.dynamics import PlantState

    out: dict[str, Any] = {"controller_act_stateless": _timeit(lambda: ctl.act(state), repeat)}
    session = ctl.session(state)
    out["session_step"] = _timeit(lambda: session.step(joint_angles=q + rng.uniform(-0.087, 0.087, N_JOINTS),
                                                       base_quaternion_wxyz=state.base_quaternion_wxyz), repeat)
    n = 1000
    batch = PlantState(np.tile(state.base_position, (n, 1)), np.tile(state.base_quaternion_wxyz, (n, 1)),
                       np.tile(q, (n, 1)))
    bs = ctl.session(batch)
    qn = np.tile(q, (n, 1))
    r = _timeit(lambda: bs.step(joint_angles=qn + rng.uniform(-0.087, 0.087, (n, N_JOINTS))), 30, warmup=3)
    out["session_step_batch1000"] = r | {"per_run_us": round(r["p50_us"] / n, 2)}
    return out


def _attitude_offset_steps(policy: Any, state: Any, q: np.ndarray, rng: np.random.Generator,
                           repeat: int) -> dict[str, Any]:
    """A session step with the base attitude measured, without and with the offset learnt from it
    (``RuntimeConfig(attitude_offset=True)``), at batch 1 and 1000, in one run: what the learning costs."""
    from plant.dynamics import PlantState
    from runtime import Controller, RuntimeConfig

    out: dict[str, Any] = {}
    n = 1000
    batch = PlantState(np.tile(state.base_position, (n, 1)), np.tile(state.base_quaternion_wxyz, (n, 1)),
                       np.tile(q, (n, 1)))
    qn, quat_n = np.tile(q, (n, 1)), np.tile(state.base_quaternion_wxyz, (n, 1))
    for name, config in (("", RuntimeConfig()), ("_attitude_offset", RuntimeConfig(attitude_offset=True))):
        ctl = Controller(policy, config)
        session = ctl.session(state)
        out[f"session_step_with_attitude{name}"] = _timeit(lambda s=session: s.step(
            joint_angles=q + rng.uniform(-0.087, 0.087, N_JOINTS), base_quaternion_wxyz=state.base_quaternion_wxyz),
            repeat)
        bs = ctl.session(batch)
        r = _timeit(lambda s=bs: s.step(joint_angles=qn + rng.uniform(-0.087, 0.087, (n, N_JOINTS)),
                                        base_quaternion_wxyz=quat_n), 30, warmup=3)
        out[f"session_step_batch1000_with_attitude{name}"] = r | {"per_run_us": round(r["p50_us"] / n, 2)}
    return out


def _rounds(ctl: Any, state: Any, q: np.ndarray, repeat: int, rounds: int, first: dict[str, Any]) -> dict[str, Any]:
    """The whole-step figures over ``rounds`` rounds (the first one is ``first``): median and range of each."""
    rng = np.random.default_rng(1)
    runs = [first] + [_controller_steps(ctl, state, q, rng, repeat) for _ in range(rounds - 1)]
    out: dict[str, Any] = {}
    for name in first:
        for stat in ("p50_us", "p99_us"):
            vals = [r[name][stat] for r in runs]
            out[f"{name}.{stat}"] = {"median": round(float(np.median(vals)), 1), "min": min(vals), "max": max(vals)}
    return out


def main(repeat: int = 2000, rounds: int = 1, model: str | None = None) -> dict:
    import onnxruntime as ort

    from plant.dynamics import PlantState
    from plant.params import PAPER_BASE_POSITION, PAPER_STARTS
    from runtime import Controller, Policy

    tmp = tempfile.TemporaryDirectory()
    path = Path(model) if model else SHIPPED if SHIPPED.exists() else _mlp_2x200(Path(tmp.name) / "mlp.onnx")
    policy = Policy(path)
    q = np.array(PAPER_STARTS["table3-test1"])
    state = PlantState(np.array(PAPER_BASE_POSITION, float), np.array([1.0, 0, 0, 0]), q)
    ctl = Controller(policy)
    obs = ctl.act(state).observation[None].astype(np.float32)
    rng = np.random.default_rng(0)
    out: dict = {"model": "models/policy.onnx" if path == SHIPPED else path.name if model else "2x200 MLP (stand-in)",
                 "onnxruntime": ort.__version__, "numpy": np.__version__,
                 "load_average_1min_before": round(os.getloadavg()[0], 2)}
    out |= _ort_floor(path, policy, obs, repeat)
    out |= _estimator_and_filter(policy, state, q, rng, repeat)
    out |= _plant_parts(policy, state, q, repeat)
    steps = _controller_steps(ctl, state, q, rng, repeat)
    out |= steps
    out |= _attitude_offset_steps(policy, state, q, rng, repeat)
    if rounds > 1:
        out["rounds"] = {"rounds": rounds} | _rounds(ctl, state, q, repeat, rounds, steps)
    out["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    out["aim"] = "whole step <= 100 us p50, <= 300 us p99"
    tmp.cleanup()
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000, int(sys.argv[2]) if len(sys.argv) > 2 else 1,
         sys.argv[3] if len(sys.argv) > 3 else None)
