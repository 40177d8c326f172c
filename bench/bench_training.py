"""Training throughput (env steps/s, updates/s) of the paper and fast presets, and of
Stable-Baselines3 DDPG on the same env at the paper's settings when SB3 is installed.

Each measurement runs past the warm-up first, then times a fixed number of seconds of
collection + updates, one torch thread.
"""

from __future__ import annotations

import json
import tempfile
import time

import torch

from training.config import preset
from training.train import Trainer

SECONDS = 20.0


def _ours(name: str, **kw) -> dict:
    with tempfile.TemporaryDirectory() as d:
        cfg = preset(name, learning_starts=2000, pretrain_actor_updates=100, pretrain_critic_updates=100,
                     eval_every_steps=10**12, checkpoint_every_steps=10**12, **kw)
        tr = Trainer(cfg, d)
        while not tr.pretrained:
            tr.iteration()
        s0, u0, t0 = tr.env_steps, tr.learner.num_updates, time.perf_counter()
        while time.perf_counter() - t0 < SECONDS:
            tr.iteration()
        dt = time.perf_counter() - t0
        return {"env_steps_per_s": round((tr.env_steps - s0) / dt, 1),
                "updates_per_s": round((tr.learner.num_updates - u0) / dt, 1),
                "batch_size": cfg.batch_size, "num_envs": cfg.num_envs, "hidden": cfg.hidden}


def _sb3() -> dict:
    try:
        from stable_baselines3 import DDPG
        from stable_baselines3.common.callbacks import BaseCallback
    except ImportError:
        return {"skipped": "stable-baselines3 is not installed (pip install stable-baselines3)"}
    import plant.env  # noqa: F401
    from plant.env import SpaceManipulatorEnv

    class Timer(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.t0: float | None = None
            self.s0 = 0

        def _on_step(self) -> bool:
            if self.t0 is None and self.num_timesteps >= 2000:
                self.t0, self.s0 = time.perf_counter(), self.num_timesteps
            return self.t0 is None or time.perf_counter() - self.t0 < SECONDS

    env = SpaceManipulatorEnv(max_steps=8000)
    model = DDPG("MlpPolicy", env, learning_rate=1e-3, buffer_size=80_000, batch_size=32, learning_starts=2000,
                 train_freq=1, gradient_steps=1, policy_kwargs={"net_arch": [200, 200]}, device="cpu", verbose=0)
    cb = Timer()
    model.learn(total_timesteps=10**7, callback=cb)
    if cb.t0 is None:
        raise RuntimeError("SB3 DDPG stopped before the warm-up ended")
    dt = time.perf_counter() - cb.t0
    steps = model.num_timesteps - cb.s0
    return {"env_steps_per_s": round(steps / dt, 1), "updates_per_s": round(steps / dt, 1),
            "batch_size": 32, "num_envs": 1, "hidden": 200}


def main() -> None:
    torch.set_num_threads(1)
    out = {"paper_preset": _ours("paper"), "fast_preset": _ours("fast")}
    out["sb3_ddpg_paper_settings"] = _sb3()
    sb3 = out["sb3_ddpg_paper_settings"].get("env_steps_per_s")
    if sb3:
        out["paper_preset_vs_sb3_env_steps"] = round(out["paper_preset"]["env_steps_per_s"] / sb3, 2)
        out["fast_preset_vs_sb3_env_steps"] = round(out["fast_preset"]["env_steps_per_s"] / sb3, 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
