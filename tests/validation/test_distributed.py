"""``ffsm validate --ray``: shards on a real local Ray (2 CPUs, started once for this module) give the
in-process records bit for bit; a killed worker's shard is run again, never dropped; ray stays out
of every other command."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from validation.campaign import CampaignOptions, run_campaign
from validation.dispersion import Dispersion
from validation.harness import LoopConfig
from validation.noise import NoiseConfig, draw_joint_error_rows, draw_joint_errors

ray = pytest.importorskip("ray", reason="the optional extra ffsm[ray] (make install installs it)")

from validation.campaign import shard_bounds  # noqa: E402
from validation.distributed import ShardLost, run_campaign_ray  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray of 2 CPUs for the module (run_campaign_ray uses a Ray already running in the process)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.parametrize("noise", [NoiseConfig(uniform_deg=5.0),
                                   NoiseConfig(uniform_deg=2.0, bias_deg=0.5, outlier_prob=0.1, dropout_prob=0.2),
                                   NoiseConfig(uniform_deg=2.0, bias_deg=-1.0, bias_joint=7, outlier_prob=0.1),
                                   NoiseConfig(gaussian_deg=1.0, dropout_prob=0.1), NoiseConfig()])
def test_a_shard_draws_its_rows_of_the_campaign_stream(noise):
    n, steps = 11, 4
    full_rng = np.random.default_rng(5)
    full = [draw_joint_errors(noise, full_rng, n) for _ in range(steps)]
    for first, count in [(0, 11), (0, 3), (3, 5), (8, 3), (10, 1), (4, 0)]:
        rng = np.random.default_rng(5)
        for t in range(steps):
            err, valid = draw_joint_error_rows(noise, rng, n, first, count)
            np.testing.assert_array_equal(err, full[t][0][first:first + count])
            np.testing.assert_array_equal(valid, full[t][1][first:first + count])
    with pytest.raises(ValueError, match="expected 0 <= first <= first"):
        draw_joint_error_rows(noise, np.random.default_rng(0), 4, 3, 2)


def test_shards_cover_the_runs_once_and_evenly():
    assert shard_bounds(10, 4) == [(0, 3), (3, 4), (7, 3)]
    assert shard_bounds(3, 1000) == [(0, 3)]
    for total, size in [(1, 1), (7, 2), (1000, 333), (12345, 1000)]:
        b = shard_bounds(total, size)
        assert [f for f, _ in b] == list(np.cumsum([0] + [r for _, r in b[:-1]]))
        assert sum(r for _, r in b) == total and max(r for _, r in b) <= size and min(r for _, r in b) >= 1
    with pytest.raises(ValueError, match="expected total >= 1 and shard_runs >= 1"):
        shard_bounds(0, 5)


DISPERSED = CampaignOptions(scenarios=("montecarlo",), runs=10, seed=3,
                            dispersion=Dispersion(start_deg=5.0, target_m=0.0005, target_deg=0.02, mass_pct=10.0))


@pytest.fixture(scope="module")
def dispersed_in_process():
    return run_campaign(DISPERSED)


@pytest.mark.slow
def test_ray_records_equal_the_in_process_records(local_ray, dispersed_in_process):
    """A dispersed Monte Carlo (per-run starts, targets, base) and a noisy random campaign with outliers
    and dropouts, in uneven shards: every per-run record is the in-process one, in run order; ``dls-plan``'s
    too, each run drawing its path proposals from its own stream whichever shard plans it."""
    noisy = CampaignOptions(scenarios=("random",), runs=5, seed=1, controllers=("policy", "gjm-dls", "dls-plan"),
                            noise=NoiseConfig(uniform_deg=2.0, outlier_prob=0.05, dropout_prob=0.1),
                            min_success_rate=0.0, loop=LoopConfig(max_steps=300))
    for opts, expected, shard_runs in [(DISPERSED, dispersed_in_process, 4), (noisy, run_campaign(noisy), 2)]:
        summaries, traces = run_campaign_ray(opts, shard_runs=shard_runs, progress=False)
        exp_summaries, exp_traces = expected
        assert [(s["scenario"], s["controller"]) for s in summaries] == \
            [(s["scenario"], s["controller"]) for s in exp_summaries]
        for got, exp, got_tr, exp_tr in zip(summaries, exp_summaries, traces, exp_traces, strict=True):
            assert got["records"] == exp["records"]
            for k in ("runs", "successes", "collisions", "stuck", "timeouts", "mean_time_to_converge_s", "passed"):
                assert got[k] == exp[k], k
            d = got["distributed"]
            assert d["shards"] == len(shard_bounds(got["runs"], shard_runs)) and sum(d["shard_runs"]) == got["runs"]
            assert len(got_tr) == len(exp_tr)
            for a, b in zip(got_tr, exp_tr, strict=True):
                for key in a:
                    np.testing.assert_array_equal(a[key], b[key])
    assert dispersed_in_process[0][0]["dispersion"]["start_deg"] == 5.0


def _shard_workers() -> list[int]:
    """PIDs of this test's Ray workers that are running a shard (their process title is ray::run_shard)."""
    me, pids = os.getpid(), []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        if not cmd.startswith(b"ray::run_shard"):
            continue
        pid = int(entry)
        while pid > 1:  # a descendant of this process: a worker of the Ray this test started
            try:
                pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                break
            if pid == me:
                pids.append(int(entry))
                break
    return pids


def _run_and_kill(opts: CampaignOptions, max_retries: int) -> tuple[dict, int]:
    """Run ``opts`` on Ray in a thread, SIGKILL the first worker seen running a shard; (outcome, killed pid)."""
    outcome: dict = {}

    def target() -> None:
        try:
            outcome["result"] = run_campaign_ray(opts, shard_runs=5, progress=False, max_retries=max_retries)
        except Exception as exc:  # handed to the test thread
            outcome["error"] = exc

    thread = threading.Thread(target=target)
    thread.start()
    killed = 0
    deadline = time.monotonic() + 120
    while not killed and thread.is_alive() and time.monotonic() < deadline:
        workers = _shard_workers()
        if workers:
            killed = workers[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.02)
    thread.join(timeout=300)
    assert not thread.is_alive()
    return outcome, killed


@pytest.mark.slow
def test_a_killed_workers_shard_is_run_again(local_ray, dispersed_in_process):
    outcome, killed = _run_and_kill(DISPERSED, max_retries=3)
    assert killed, "no worker was seen running a shard"
    assert not Path(f"/proc/{killed}").exists() or b"run_shard" not in Path(f"/proc/{killed}/cmdline").read_bytes()
    assert "error" not in outcome, outcome.get("error")
    (summary,), _ = outcome["result"]
    assert summary["records"] == dispersed_in_process[0][0]["records"]
    assert summary["distributed"]["shards"] == 2


@pytest.mark.slow
def test_a_shard_past_its_retries_fails_the_campaign_by_name(local_ray):
    outcome, killed = _run_and_kill(DISPERSED, max_retries=0)
    assert killed
    err = outcome.get("error")
    assert isinstance(err, ShardLost), outcome
    assert "of montecarlo/policy lost: its worker died in each of 1 attempts" in str(err)
    assert "the campaign has no result for these runs" in str(err)


@pytest.mark.slow
def test_cli_validate_ray_writes_the_same_report(local_ray, tmp_path, dispersed_in_process):
    from ffsm.cli import main

    out = tmp_path / "mc.json"
    code = main(["validate", "--scenario", "montecarlo", "--runs", "10", "--seed", "3", "--ray", "--shard-runs", "5",
                 "--dispersion", "start=5", "--dispersion", "target=0.0005,0.02", "--dispersion", "mass=10",
                 "--json", str(out)])
    assert code == 0
    (sc,) = json.loads(out.read_text())["scenarios"]
    assert sc["records"] == json.loads(json.dumps(dispersed_in_process[0][0]["records"]))
    assert sc["distributed"]["shards"] == 2 and sc["distributed"]["address"] == "local"
    assert sc["dispersion"]["mass_pct"] == 10.0


@pytest.mark.parametrize(("argv", "message"), [
    (["--scenario", "paper", "--dispersion", "start=5"], "--dispersion: applies to --scenario montecarlo"),
    (["--scenario", "montecarlo", "--dispersion", "mass=60"], "mass_pct: expected less than 50 %"),
    (["--scenario", "montecarlo", "--dispersion", "speed=3"], "expected start=DEG, target=M,DEG, target=domain"),
    (["--scenario", "montecarlo", "--controller", "gjm-dls", "--dispersion", "target=domain"],
     "target=domain: draws inside the policy's target domain"),
    (["--scenario", "montecarlo", "--ray", "--plant", "fmu"], "--ray: runs campaigns on the NumPy plant"),
    (["--scenario", "montecarlo", "--ray", "--camera"], "--ray: the hand camera's errors are drawn for the runs"),
])
def test_cli_refuses_bad_dispersions_and_ray_options_in_one_line(capsys, argv, message):
    from ffsm.cli import main

    assert main(["validate", "--runs", "2", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("ffsm validate: error: ")


def test_no_other_command_imports_ray():
    code = ("import sys\nfrom ffsm.cli import build_parser\nbuild_parser()\n"
            "import runtime, service.app, validation.campaign, validation.dispersion, training.sweep\n"
            "print(sorted(m for m in sys.modules if m == 'ray' or m.startswith('ray.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_an_address_where_no_ray_answers_is_one_line(tmp_path):
    from tests._servers import free_port

    res = subprocess.run([sys.executable, "-m", "ffsm", "validate", "--scenario", "montecarlo", "--runs", "2",
                          "--controller", "gjm-dls", "--ray", f"127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.startswith("ffsm validate: error: --ray: expected a running Ray cluster at '127.0.0.1:")
    assert "nothing answers there" in res.stderr and res.stderr.count("\n") == 1
