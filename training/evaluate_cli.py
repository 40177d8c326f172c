"""``ffsm evaluate``: an ONNX policy, run by onnxruntime on the env, without safety filter."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from plant.batch import EnvConfig
from training.evaluate import held_out_starts, paper_configurations, run_episodes


def onnx_policy(model: str | Path):  # noqa: ANN201 - a PolicyFn
    import onnxruntime as ort

    if not Path(model).is_file():
        raise FileNotFoundError(f"{model}: no such model file")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name

    def policy(obs: np.ndarray) -> np.ndarray:
        return sess.run(None, {name: np.ascontiguousarray(obs, dtype=np.float32)})[0]

    return policy


def evaluate_model(model: str, episodes: int, seed: int, json_path: str | None, max_steps: int = 8000) -> int:
    policy = onnx_policy(model)
    env_cfg = EnvConfig()
    starts = held_out_starts(episodes, seed, env_cfg)
    res = run_episodes(policy, starts, env_cfg, max_steps, progress=True)
    paper = paper_configurations(policy, env_cfg)
    rows = [("random starts", f"{res.episodes}", f"{res.success_rate:.1%}", f"{res.collision_rate:.1%}",
             f"{res.median_time_to_success_s or float('nan'):.1f}")]
    for k, r in paper.items():
        rows.append((k, "1", "yes" if r["success"] else "no", "yes" if r["self_collision"] else "no", f"{r['time_s']:.1f}"))
    head = ("scenario", "episodes", "success", "self-collision", "time to converge (median) s")
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    line = lambda r: "  ".join(str(x).ljust(w) for x, w in zip(r, widths, strict=True))  # noqa: E731
    print(line(head))
    print(line(tuple("-" * w for w in widths)))
    for r in rows:
        print(line(r))
    if json_path:
        out = {"model": model, "seed": seed, "max_steps": max_steps, **res.summary(), "wall_s": res.wall_s,
               "paper_configurations": paper, "records": res.records}
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=1))
        print(f"wrote {json_path}")
    return 0
