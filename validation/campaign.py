"""One call that runs scenarios × controllers on a plant and returns the report entries.

This is what ``ffsm validate`` and ``ffsm demo`` call; tests call it too.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from validation.harness import LoopConfig, run_closed_loop
from validation.noise import NoiseConfig
from validation.pipeline import DEFAULT_MODEL, SafetyConfig, make_controller
from validation.plants import PLANTS, FmuPlant, NumpyPlant
from validation.report import summarize
from validation.scenarios import make_scenario


@dataclass(frozen=True)
class CampaignOptions:
    """Everything ``ffsm validate`` can set (defaults: the paper's)."""

    scenarios: tuple[str, ...] = ("paper",)
    """Scenario names, in order."""
    controllers: tuple[str, ...] = ("policy",)
    """``policy`` (the ONNX model), ``gjm-dls``, ``apf-greedy``."""
    model: Path = DEFAULT_MODEL
    """The ONNX policy file."""
    plant: str = "numpy"
    """``numpy`` or ``fmu``."""
    fmu: Path | None = None
    """FMU file for ``plant="fmu"``; ``None``: build one into a temporary folder."""
    url: str | None = None
    """Base URL of a running service: drive its sessions API instead of the in-process controller."""
    stack: str = "auto"
    """In-process stack: ``runtime``, ``standalone`` or ``auto``."""
    runs: int | None = None
    """Runs per scenario (``None``: the scenario's default)."""
    seed: int = 0
    """Seed of the random starts and of the measurement errors."""
    noise: NoiseConfig | None = None
    """Measurement error for every scenario (``None``: each scenario's default)."""
    min_success_rate: float | None = None
    """Criterion for every scenario (``None``: each scenario's default)."""
    loop: LoopConfig = LoopConfig()
    """Step length, step limit, success thresholds."""
    apf_prediction: str = "linear"
    """How ``apf-greedy`` scores its candidates (see :class:`validation.baselines.ApfConfig`)."""


def run_campaign(opts: CampaignOptions) -> tuple[list[dict[str, Any]], list[list[dict[str, np.ndarray]]]]:
    """Run every scenario with every controller; returns the summaries and the traces of each."""
    if opts.plant not in PLANTS:
        raise ValueError(f"plant: expected one of {PLANTS}, got {opts.plant!r}")
    safety = SafetyConfig(dt=opts.loop.dt)
    summaries, traces = [], []
    tmp: tempfile.TemporaryDirectory[str] | None = None
    fmu_path = opts.fmu
    if opts.plant == "fmu" and fmu_path is None:
        from plant.fmu import build_fmu

        tmp = tempfile.TemporaryDirectory(prefix="ffsm_fmu_")
        fmu_path = build_fmu(Path(tmp.name))
    try:
        for name in opts.scenarios:
            sc = make_scenario(name, opts.runs, opts.seed, opts.noise, opts.min_success_rate)
            for ctrl_name in opts.controllers:
                if opts.url is not None:
                    from validation.http_client import HttpController

                    ctrl: Any = HttpController(opts.url, ctrl_name)
                else:
                    ctrl = make_controller(ctrl_name, opts.model, safety, opts.apf_prediction, opts.stack)
                if opts.plant == "fmu":
                    assert fmu_path is not None
                    plant: Any = FmuPlant(fmu_path, opts.loop.dt, opts.loop.target_position, opts.loop.target_direction)
                else:
                    plant = NumpyPlant(opts.loop.dt)
                loop = replace(opts.loop, trace_runs=min(opts.loop.trace_runs, sc.runs))
                res = run_closed_loop(ctrl, plant, sc.starts, sc.noise, opts.seed, loop)
                summaries.append(summarize(sc, res, ctrl_name, getattr(ctrl, "stack", "?"), opts.plant, opts.seed, loop))
                traces.append(res.traces)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return summaries, traces
