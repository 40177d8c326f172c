"""Plant speed: µs per env step (kinematics + integration + collision + reward), one env and
per env at N = 64, 256, 1024; and the attitude integration error against a fine reference.

The anchor, measured in the same run: Pinocchio's forward kinematics + centroidal map + the
end-effector Jacobian of the same robot (its URDF, :mod:`plant.urdf`, on a free-flyer base) per
configuration, when Pinocchio is installed (``pip install pin``, the ``bench`` extra; not a
dependency of ffsm); the single env step is reported as a ratio to it. Also the first-call
compile time of the plant kernels in a fresh process, with and without the disk cache."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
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


def _pinocchio_us(repeats: int = 7, inner: int = 2000) -> dict[str, object]:
    """µs per configuration of Pinocchio's FK + centroidal map + end-effector Jacobian, or why not."""
    try:
        import pinocchio as pin
    except ImportError:
        return {"status": "not installed (pip install pin)"}
    from plant.urdf import urdf_string

    model = pin.buildModelFromXML(urdf_string(), pin.JointModelFreeFlyer())
    data = model.createData()
    frame = model.nframes - 1  # the last frame: the end-effector tip
    rng = np.random.default_rng(0)
    qs = [pin.randomConfiguration(model) for _ in range(inner)]
    del rng

    def once() -> None:
        for q in qs:
            pin.computeCentroidalMap(model, data, q)  # forward kinematics + the centroidal momentum map
            pin.computeJointJacobians(model, data, q)
            pin.getFrameJacobian(model, data, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)

    once()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        once()
        times.append((time.perf_counter() - t) / inner)
    return {"status": f"pinocchio {pin.__version__}", "fk_centroidal_jacobian_us": round(float(np.median(times)) * 1e6, 3),
            "frame": model.frames[frame].name}


def _compile_seconds() -> dict[str, float]:
    """Import + warm-up of the kernels in a fresh process: from an empty cache (compiles) and again
    from the cache it left (loads)."""
    code = "import time; t = time.perf_counter(); from plant import kernels; kernels.warm_up(); print(time.perf_counter() - t)"
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = os.environ | {"NUMBA_CACHE_DIR": tmp}
        for name in ("cold_compile_s", "from_cache_s"):
            res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            out[name] = round(float(res.stdout.strip().splitlines()[-1]), 2)
    return out


def main() -> None:
    out: dict[str, object] = {"load_average_1min": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}
    out["kernel_compile"] = _compile_seconds()
    rng = np.random.default_rng(0)
    env = SpaceManipulatorEnv(EnvConfig(terminate_on_collision=False, max_steps=10**9))
    env.reset(seed=0)
    a1 = np.full(7, 0.01, np.float32)
    single = _median_us(lambda: env.step(a1), 7, 2000)
    out["single_env_us_per_step"] = round(single, 1)
    pin_res = _pinocchio_us()
    out["pinocchio"] = pin_res
    pin_us = pin_res.get("fk_centroidal_jacobian_us")
    if isinstance(pin_us, float):
        out["single_env_step_vs_pinocchio"] = round(single / pin_us, 1)
    for n in (64, 256, 1024):
        b = ManipulatorBatch(n, EnvConfig(terminate_on_collision=False, max_steps=10**9), seed=0)
        b.reset()
        a = rng.uniform(-0.01, 0.01, (n, 7))
        us = _median_us(lambda b=b, a=a: b.step(a), 7, max(5, 4000 // n))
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
