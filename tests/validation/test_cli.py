"""``ffsm validate`` / ``ffsm demo``: exit status, JSON report fields, PNG plots."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from validation.report import RECORD_FIELDS, REPORT_FORMAT, SCENARIO_FIELDS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def ffsm(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ffsm", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd)


def _check_pngs(folder: Path) -> list[Path]:
    import matplotlib.image as mpimg

    pngs = sorted(folder.glob("*.png"))
    assert pngs
    for p in pngs:
        assert p.read_bytes()[:8] == PNG_MAGIC
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return pngs


def test_paper_run_report_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "report.json"
    plots = tmp_path / "plots"
    res = ffsm("validate", "--scenario", "paper", "--runs", "1", "--controller", "gjm-dls", "--stack", "runtime",
               "--json", str(out), "--plots", str(plots))
    assert res.returncode == 0, res.stderr
    assert "paper" in res.stdout and "gjm-dls" in res.stdout and "table3-test1" in res.stdout
    doc = json.loads(out.read_text())
    assert doc["format"] == REPORT_FORMAT and doc["passed"] is True
    (sc,) = doc["scenarios"]
    assert set(SCENARIO_FIELDS) <= set(sc)
    assert sc["scenario"] == "paper" and sc["stack"] == "runtime" and sc["runs"] == 1 and sc["successes"] == 1 and sc["success_rate"] == 1.0
    (rec,) = sc["records"]
    assert set(RECORD_FIELDS) <= set(rec)
    assert rec["success"] and rec["min_link_distance_m"] > 0.1 and rec["time_to_converge_s"] > 0
    names = {p.name for p in _check_pngs(plots)}
    for suffix in ("distance_angle", "min_link_distance", "table3-test1_base", "table3-test1_joints"):
        assert f"paper_gjm-dls_{suffix}.png" in names


def test_bad_controller_fails_with_nonzero_exit(tmp_path: Path) -> None:
    out = tmp_path / "bad.json"
    res = ffsm("validate", "--scenario", "paper", "--controller", "zero", "--json", str(out))
    assert res.returncode == 1
    assert "FAILED: paper/zero" in res.stderr
    doc = json.loads(out.read_text())
    sc = doc["scenarios"][0]
    assert doc["passed"] is False and sc["passed"] is False and sc["successes"] == 0
    assert {r["outcome"] for r in sc["records"]} == {"stuck"}


def test_montecarlo_dispersion_plot_and_noise_options(tmp_path: Path) -> None:
    out = tmp_path / "mc.json"
    res = ffsm("validate", "--scenario", "montecarlo", "--runs", "6", "--controller", "gjm-dls", "--json", str(out),
               "--plots", str(tmp_path / "p"), "--noise-deg", "5", "--dropout", "0.1", "--seed", "2")
    assert res.returncode == 0, res.stderr
    sc = json.loads(out.read_text())["scenarios"][0]
    assert sc["noise"]["uniform_deg"] == 5 and sc["noise"]["dropout_prob"] == 0.1 and sc["runs"] == 6
    assert sc["success_rate"] == 1.0
    assert (tmp_path / "p" / "montecarlo_gjm-dls_dispersion.png").read_bytes()[:8] == PNG_MAGIC


def test_bad_arguments_are_refused() -> None:
    res = ffsm("validate", "--scenario", "paper", "--runs", "9", "--controller", "gjm-dls")
    assert res.returncode == 2 and "paper scenario has 4 starts" in res.stderr
    res = ffsm("validate", "--scenario", "montecarlo", "--runs", "2", "--controller", "gjm-dls", "--dropout", "2")
    assert res.returncode == 2 and "argument --dropout: expected a probability in [0, 1]" in res.stderr
    res = ffsm("validate", "--scenario", "paper", "--stack", "standalone")
    assert res.returncode == 2 and "the standalone stack was removed" in res.stderr
    res = ffsm("validate", "--scenario", "paper", "--controller", "gjm-dls", "--bias-joint", "2")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "--bias-joint: puts the bias of --bias-deg on one joint; give --bias-deg D (D != 0) with it" in res.stderr
    res = ffsm("validate", "--scenario", "paper", "--controller", "gjm-dls", "--bias-deg", "1", "--bias-joint", "9")
    assert res.returncode == 2 and "argument --bias-joint: invalid choice: 9" in res.stderr


def test_a_bias_on_one_joint_is_recorded(tmp_path: Path) -> None:
    out = tmp_path / "bias.json"
    res = ffsm("validate", "--scenario", "paper", "--controller", "gjm-dls", "--max-steps", "20", "--bias-deg", "1",
               "--bias-joint", "5", "--json", str(out))
    assert res.returncode == 1, res.stderr  # 20 steps reach nothing
    sc = json.loads(out.read_text())["scenarios"][0]
    assert sc["noise"]["bias_deg"] == 1 and sc["noise"]["bias_joint"] == 5
    assert sc["noise_text"] == "bias +1° on joint 5"


def test_the_attitude_offset_reaches_the_runtime_and_the_report(tmp_path: Path) -> None:
    out = tmp_path / "attitude.json"
    res = ffsm("validate", "--scenario", "paper", "--controller", "dls-limits", "--max-steps", "20", "--bias-deg", "1",
               "--bias-joint", "2", "--attitude-offset", "--attitude-inertia-std", "0.1", "--attitude-noise-arcsec", "5",
               "--attitude-outage", "0.2:0.1", "--attitude-outage", "0.4:1", "--attitude-offset-limit", "3",
               "--json", str(out))
    assert res.returncode == 1, res.stderr  # 20 steps reach nothing
    sc = json.loads(out.read_text())["scenarios"][0]
    assert sc["runtime"]["attitude_offset"] is True and sc["runtime"]["attitude_inertia_prior_std"] == 0.1
    assert sc["runtime"]["attitude_offset_limit"] == pytest.approx(math.radians(3.0))
    assert sc["records"][0]["attitude_refused"] is False and sc["attitude_refused_runs"] == 0
    assert "the attitude's offset refused" not in res.stdout
    res = ffsm("validate", "--scenario", "paper", "--runs", "1", "--controller", "dls-limits", "--max-steps", "120",
               "--bias-deg", "1", "--attitude-offset", "--attitude-offset-limit", "0.1")
    assert res.returncode == 1, res.stderr  # 120 steps reach nothing; the 1° bias passes the 0.1° limit
    assert "paper / dls-limits: the attitude's offset refused in 1 of 1 runs" in res.stdout
    assert sc["noise"]["attitude_std_arcsec"] == 5.0 and sc["noise"]["bias_deg"] == 1.0  # on top of the bias
    assert sc["noise"]["attitude_outages"] == [[0.2, 0.1], [0.4, 1.0]]
    assert sc["noise_text"].endswith("attitude σ=5″, no attitude 0.2–0.3 s, no attitude 0.4–1.4 s")
    assert len(sc["records"][0]["final_joint_offset_deg"]) == 7  # what the runtime learnt, in each record
    res = ffsm("validate", "--scenario", "paper", "--url", "http://127.0.0.1:1", "--attitude-offset")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "--attitude-offset, --attitude-inertia-std, --attitude-offset-limit: set the in-process runtime; over --url " \
           "the service's own settings apply" in res.stderr
    res = ffsm("validate", "--scenario", "paper", "--attitude-noise-arcsec", "-1")
    assert res.returncode == 2 and "--attitude-noise-arcsec" in res.stderr and "Traceback" not in res.stderr
    for bad in ("0:5", "5", "2:-1", "a:b", "1:2:3", "nan:1"):
        res = ffsm("validate", "--scenario", "paper", "--attitude-outage", bad)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
        assert f"argument --attitude-outage: expected START:DURATION in seconds, both > 0 (e.g. 20:30), got {bad!r}" \
            in res.stderr
    for bad, says in ((["--attitude-offset-limit", "2"], "--attitude-offset-limit: limits the offset learnt from the "
                                                         "attitude; add --attitude-offset"),
                      (["--attitude-offset", "--attitude-offset-limit", "0"], "--attitude-offset-limit: expected a "
                                                                            "finite number > 0, got '0'"),
                      (["--attitude-inertia-std", "0.1"], "--attitude-inertia-std: the base's moments are learnt with the offset"),
                      (["--attitude-offset", "--attitude-inertia-std", "1.5"],
                       "--attitude-inertia-std: expected a relative error in [0, 1)")):
        res = ffsm("validate", "--scenario", "paper", *bad)
        assert res.returncode == 2 and says in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_paper_scenario_with_the_shipped_policy(shipped_policy: Path, tmp_path: Path) -> None:
    out = tmp_path / "policy.json"
    res = ffsm("validate", "--scenario", "paper", "--controller", "policy", "--model", str(shipped_policy),
               "--json", str(out))
    sc = json.loads(out.read_text())["scenarios"][0]
    assert res.returncode == 0, res.stdout + res.stderr
    assert sc["success_rate"] == 1.0 and sc["min_link_distance_m"] > 0.1


@pytest.mark.slow
def test_demo_from_another_folder_runs_the_shipped_policy(tmp_path: Path) -> None:
    from runtime.model_file import packaged_model

    res = ffsm("demo", "--runs", "3", "--out", "demo", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    first = res.stdout.splitlines()[0]
    assert first.startswith(f"ffsm demo: model {packaged_model()} (sha256 ") and "packaged" in first, first
    assert "plots are in" in res.stdout and "gjm-dls" not in res.stdout
    doc = json.loads((tmp_path / "demo" / "validation.json").read_text())
    assert [(s["scenario"], s["controller"]) for s in doc["scenarios"]] == [("paper", "policy"),
                                                                            ("montecarlo", "policy")]
    _check_pngs(tmp_path / "demo" / "plots")


def test_demo_with_a_missing_model_stops_naming_it(tmp_path: Path) -> None:
    res = ffsm("demo", "--model", str(tmp_path / "absent.onnx"), "--out", str(tmp_path / "demo"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert f"model file '{tmp_path / 'absent.onnx'}' (from --model): not found" in res.stderr
    assert not (tmp_path / "demo").exists()


def test_markdown_comparison_table(tmp_path: Path) -> None:
    md = tmp_path / "table.md"
    res = ffsm("validate", "--scenario", "paper", "--runs", "1", "--controller", "zero", "--controller", "gjm-dls",
               "--markdown", str(md))
    assert res.returncode == 1  # zero fails the criterion
    lines = md.read_text().splitlines()
    assert lines[0].startswith("| scenario | controller | runs | success rate")
    assert len(lines) == 4 and "`zero`" in lines[2] and "`gjm-dls`" in lines[3] and "100.0 %" in lines[3]


def test_validate_random_starts_from_a_start_set_and_refuses_it_elsewhere(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    res = ffsm("validate", "--scenario", "random", "--starts", "far", "--runs", "2", "--max-steps", "5",
               "--controller", "dls-limits", "--min-success-rate", "0", "--json", str(out))
    assert res.returncode == 0, res.stderr
    report = json.loads(out.read_text())
    assert "'far' set" in json.dumps(report)
    res = ffsm("validate", "--scenario", "paper", "--starts", "far", "--controller", "gjm-dls")
    assert res.returncode == 2 and "--starts: applies to --scenario random and random-targets only" in res.stderr
    res = ffsm("validate", "--scenario", "random", "--starts", "hard")
    assert res.returncode == 2 and "invalid choice: 'hard'" in res.stderr


def test_random_targets_scenario_reports_success_by_depth(tmp_path: Path) -> None:
    from plant.domain import DEFAULT_DOMAIN, DEPTH_LABELS

    out, md = tmp_path / "rt.json", tmp_path / "rt.md"
    res = ffsm("validate", "--scenario", "random-targets", "--controller", "gjm-dls", "--runs", "3", "--max-steps",
               "40", "--json", str(out), "--markdown", str(md))
    assert res.returncode == 1 and "FAILED: random-targets/gjm-dls" in res.stderr  # 40 steps: none converges
    assert "success by the target's depth" in res.stdout and "depth 70–85 %" in res.stdout
    (sc,) = json.loads(out.read_text())["scenarios"]
    assert sc["runs"] == 3 and sc["min_success_rate"] == 0.97
    assert [b["depth"] for b in sc["by_depth"]] == list(DEPTH_LABELS) and sum(b["episodes"] for b in sc["by_depth"]) == 3
    positions = [r["target_position"] for r in sc["records"]]
    directions = [r["target_direction"] for r in sc["records"]]
    assert DEFAULT_DOMAIN.contains(positions, directions).all() and len({tuple(p) for p in positions}) == 3
    assert "| random-targets | gjm-dls | 3 |" in md.read_text()


def test_a_single_target_policy_refuses_the_random_targets_in_one_line(toy_policy: Path) -> None:
    res = ffsm("validate", "--scenario", "random-targets", "--runs", "2", "--model", str(toy_policy))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "ffsm validate: error: --scenario random-targets: the policy refuses its targets" in res.stderr
    assert "from the one target position [0.5, 1.6, 1.0]" in res.stderr


def test_the_target_domain_plot_is_a_png(tmp_path: Path) -> None:
    from validation.plots import plot_target_domain

    plot_target_domain(tmp_path / "domain.png", samples=200)
    assert _check_pngs(tmp_path) == [tmp_path / "domain.png"]


def test_a_goal_conditioned_policy_takes_every_random_target(tmp_path: Path) -> None:
    from tests.runtime.test_reach_domain import save_reach_model

    model = save_reach_model(tmp_path)
    out = tmp_path / "rt.json"
    res = ffsm("validate", "--scenario", "random-targets", "--controller", "policy", "--model", str(model), "--runs",
               "3", "--max-steps", "5", "--json", str(out))
    assert res.returncode == 1 and "refuses" not in res.stderr  # accepted; 5 steps reach nothing
    (sc,) = json.loads(out.read_text())["scenarios"]
    assert sc["controller"] == "policy" and sc["runs"] == 3 and all(r["steps"] == 5 for r in sc["records"])


def test_a_dispersed_monte_carlo_draws_targets_inside_a_reach_domain() -> None:
    import numpy as np

    from plant.domain import DEFAULT_DOMAIN
    from validation.dispersion import Dispersion, _targets

    p, d = _targets(Dispersion(target_domain=DEFAULT_DOMAIN.to_json()), np.random.default_rng(0), 20, np.zeros(3),
                    np.array([0.0, 1.0, 0.0]))
    assert DEFAULT_DOMAIN.contains(p, d).all() and len({tuple(x) for x in p.round(9)}) == 20
