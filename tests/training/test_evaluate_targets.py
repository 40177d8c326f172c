"""``ffsm evaluate --targets random``: held-out (start, target) pairs of the reach domain, the raw
classical controllers beside the model, success split by the target's depth."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plant.batch import EnvConfig
from plant.domain import DEFAULT_DOMAIN, DEPTH_LABELS, target_of_configuration
from training.evaluate import by_depth, held_out_pairs, held_out_starts, run_episodes
from validation.pipeline import make_rate_policy

REPO = Path(__file__).resolve().parents[2]


def _ffsm(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffsm", *args], capture_output=True, text=True, timeout=600,
                          cwd=cwd, env=os.environ | {"PYTHONPATH": str(REPO)})


def test_pairs_are_held_out_starts_with_targets_of_the_domain() -> None:
    starts, targets = held_out_pairs(12, 20_011, DEFAULT_DOMAIN)
    np.testing.assert_array_equal(starts, held_out_starts(12, 20_011))
    assert DEFAULT_DOMAIN.contains(targets.position, targets.direction).all()


def test_dls_barrier_reaches_its_targets_and_records_carry_them() -> None:
    starts, targets = held_out_pairs(6, 20_011, DEFAULT_DOMAIN)
    cfg = EnvConfig()
    res = run_episodes(make_rate_policy("dls-barrier"), starts, cfg, 1500, targets=targets)
    rec = res.records[0]
    assert rec["target_position"] == targets.position[0].tolist() and rec["target_depth"] == targets.depth[0]
    assert res.success_rate > 0 and res.collision_rate == 0.0
    for r in res.records:  # a success ends within the criterion of its own target
        if r["success"]:
            assert r["final_d_et"] < 0.05 and r["final_a_et_deg"] < 1.0
    rows = by_depth(res.records)
    assert [r["depth"] for r in rows] == list(DEPTH_LABELS) and sum(r["episodes"] for r in rows) == 6
    still = run_episodes(lambda o: np.zeros((len(o), 7)), starts, cfg, 3, targets=targets)
    tip, _ = target_of_configuration(starts[:1])  # standing still: d_et stays the start's distance to its target
    assert still.records[0]["final_d_et"] == pytest.approx(float(np.linalg.norm(targets.position[0] - tip[0])))
    with pytest.raises(ValueError, match=r"targets: expected one per start \(5\), got 6"):
        run_episodes(make_rate_policy("gjm-dls"), starts[:5], cfg, 3, targets=targets)


def test_ffsm_evaluate_random_targets_runs_the_classical_controllers_and_a_single_target_model_refuses(
        tmp_path: Path) -> None:
    from tests.runtime.models import mlp_model, save

    single = save(mlp_model(seed=1), tmp_path / "single.onnx")  # target domain ``single``: the paper's target
    out, png = tmp_path / "random.json", tmp_path / "tradeoff.png"
    r = _ffsm("evaluate", "--targets", "random", "--episodes", "4", "--max-steps", "300", "--controller",
              "dls-barrier", "--controller", "gjm-dls", "--starts", "far", "--json", str(out), "--plot", str(png))
    assert r.returncode == 0, r.stderr
    assert "depth 85–95 %" in r.stdout and "dls-barrier" in r.stdout and "gjm-dls" in r.stdout
    assert "the trade-off against the domain's size" in r.stdout and png.read_bytes()[:4] == b"\x89PNG"
    data = json.loads(out.read_text())
    assert data["target_domain"] == DEFAULT_DOMAIN.to_json() and data["seed"] == 20_011 and data["starts"] == "far"
    assert set(data["controllers"]) == {"dls-barrier", "gjm-dls"}
    assert [b["depth"] for b in data["controllers"]["dls-barrier"]["by_depth"]] == list(DEPTH_LABELS)
    assert len(data["controllers"]["gjm-dls"]["records"]) == 4
    sizes = data["domain_sizes"]  # the trade-off: smaller domains, the last one the declared domain itself
    assert [s["max_share"] for s in sizes][-1] == DEFAULT_DOMAIN.max_share
    assert all(a["random_target_share"] < b["random_target_share"] for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    for name, res in data["controllers"].items():
        full = res["by_domain_size"][-1]
        assert full["episodes"] == 4 and full["success_rate"] == res["success_rate"], name
    r = _ffsm("evaluate", "--targets", "random", "--episodes", "2", "--max-steps", "5", "--model", str(single))
    assert r.returncode == 2
    assert "ffsm evaluate: error: --targets random: the model refuses the targets of the reach domain" in r.stderr
    assert "from the one target position" in r.stderr and "Traceback" not in r.stderr
    r = _ffsm("evaluate", "--controller", "gjm-dls", "--controller", "dls-barrier", "--episodes", "2")
    assert r.returncode == 2 and "--controller: give one with --targets paper" in r.stderr
    r = _ffsm("evaluate", "--controller", "gjm-dls", "--episodes", "2", "--plot", str(png))
    assert r.returncode == 2 and "--plot: draws the trade-off against the reach domain's size" in r.stderr


def test_ffsm_evaluate_random_targets_with_a_goal_conditioned_model(tmp_path: Path) -> None:
    from tests.runtime.test_reach_domain import save_reach_model

    model = save_reach_model(tmp_path)
    out = tmp_path / "random.json"
    r = _ffsm("evaluate", "--model", str(model), "--targets", "random", "--episodes", "3", "--max-steps", "20",
              "--controller", "policy", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert list(data["controllers"]) == ["policy"] and data["controllers"]["policy"]["episodes"] == 3
