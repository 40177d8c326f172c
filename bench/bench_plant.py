"""Plant speed: µs per env step (kinematics + integration + collision + reward), one env and
per env at N = 64, 256, 1024; and the attitude integration error against a fine reference."""

from __future__ import annotations

import json
import time

import numpy as np

from plant.batch import EnvConfig, ManipulatorBatch
from plant.dynamics import PlantState, step
from plant.env import SpaceManipulatorEnv
from plant.params import CONTROL_DT, JOINT_RATE_LIMIT


def _median_us(fn, repeats: int, inner: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t) / inner)
    return float(np.median(times) * 1e6)


def main() -> None:
    out: dict[str, object] = {}
    rng = np.random.default_rng(0)
    env = SpaceManipulatorEnv(EnvConfig(terminate_on_collision=False, max_steps=10**9))
    env.reset(seed=0)
    a1 = np.full(7, 0.01, np.float32)
    out["single_env_us_per_step"] = round(_median_us(lambda: env.step(a1), 7, 200), 1)
    for n in (64, 256, 1024):
        b = ManipulatorBatch(n, EnvConfig(terminate_on_collision=False, max_steps=10**9), seed=0)
        b.reset()
        a = rng.uniform(-0.01, 0.01, (n, 7))
        us = _median_us(lambda b=b, a=a: b.step(a), 5, max(3, 2000 // n))
        out[f"batch_{n}_us_per_env_step"] = round(us / n, 2)
    # Integration error: one control step of RK4 vs 16 substeps, over 24 s of random rates.
    q = rng.uniform(-1.2, 1.2, (16, 7))
    st_c = st_f = PlantState(np.tile([0, 0, 1.0], (16, 1)), np.tile([1.0, 0, 0, 0], (16, 1)), q)
    qd = rng.uniform(-JOINT_RATE_LIMIT, JOINT_RATE_LIMIT, (16, 7))
    for _ in range(800):  # 24 s (the error grows linearly; 240 s is 10x)
        st_c, _ = step(st_c, qd, CONTROL_DT)
        for _ in range(16):
            st_f, _ = step(st_f, qd, CONTROL_DT / 16)
    out["attitude_error_rad_after_24s"] = float(np.abs(st_c.base_quaternion_wxyz - st_f.base_quaternion_wxyz).max() * 2)
    out["base_position_error_m_after_24s"] = float(np.abs(st_c.base_position - st_f.base_position).max())
    print(json.dumps(out))


if __name__ == "__main__":
    main()
