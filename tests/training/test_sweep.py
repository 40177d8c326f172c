"""``ffsm sweep``: seeds x a grid as Ray Tune trials on a real local Ray, each an ordinary run folder that
``ffsm export`` and ``ffsm evaluate`` read; a rerun resumes unfinished trials from their checkpoints and
leaves finished ones alone; the summary table over seeds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training.cli import parse_grid
from training.config import preset
from training.sweep import TRIAL_RESULT, format_summary, make_trials, summarize_sweep

TINY = dict(num_envs=4, hidden=32, buffer_size=5000, batch_size=16, learning_starts=200, total_steps=400,
            pretrain_actor_updates=10, pretrain_critic_updates=10, eval_every_steps=10**9, eval_episodes=2,
            eval_max_steps=10, checkpoint_every_steps=10**9, max_episode_steps=50, updates_per_step=0.5)
TINY_FLAGS = [a for k, v in TINY.items() for a in (f"--{k.replace('_', '-')}", str(v))]


def test_grid_values_are_parsed_as_the_train_flags_parse_them():
    grid = parse_grid(["hidden=16,32", "twin_critics=true,false", "teacher=dls,none", "actor_lr=1e-3,3e-4"])
    assert grid == {"hidden": [16, 32], "twin_critics": [True, False], "teacher": ["dls", "none"],
                    "actor_lr": [1e-3, 3e-4]}
    assert parse_grid(None) == {}


@pytest.mark.parametrize(("items", "message"), [
    (["hiden=3"], r"--set hiden=3: training config: unknown fields \['hiden'\]"),
    (["hidden=16,1.5"], "--set hidden=16,1.5: expected a positive integer, got '1.5'"),
    (["teacher=oracle"], r"--set teacher=oracle: expected one of \['dls-barrier', 'dls-limits', 'dls', 'none'\]"),
    (["twin_critics=yes"], "expected true or false, got 'yes'"),
    (["seed=1,2"], "seed is set by --seeds"),
    (["hidden"], "expected FIELD=V1,V2"),
])
def test_bad_grids_are_refused_naming_the_item(items, message):
    with pytest.raises(ValueError, match=message):
        parse_grid(items)


def test_trials_are_every_seed_times_every_grid_point():
    trials = make_trials("fast", {"total_steps": 400}, [1, 2], {"hidden": [16, 32], "teacher": ["dls", "none"]})
    assert len(trials) == 8 and len({t.name for t in trials}) == 8
    t = next(t for t in trials if t.name == "seed2-hidden=32-teacher=none")
    assert t.config == preset("fast", total_steps=400, hidden=32, teacher="none", seed=2)
    with pytest.raises(ValueError, match="expected distinct seeds"):
        make_trials("fast", {}, [1, 1], {})


def test_the_summary_gives_mean_spread_and_range_over_seeds():
    res = [{"trial": f"seed{s}", "overrides": {"seed": s, "hidden": 8}, "held_out_success": v, "held_out_collision": c,
            "wall_s": w} for s, v, c, w in ((1, 0.5, 0.1, 100.0), (2, 0.7, 0.0, 120.0), (3, 0.6, 0.2, 110.0))]
    (row,) = summarize_sweep(res, ["hidden"])
    assert row["seeds"] == [1, 2, 3] and row["config"] == {"hidden": 8}
    assert row["held_out_success"]["mean"] == pytest.approx(0.6)
    assert row["held_out_success"]["std"] == pytest.approx(0.1)  # sample standard deviation
    assert (row["wall_s"]["min"], row["wall_s"]["max"]) == (100.0, 120.0)
    assert "| `hidden=8` | 1, 2, 3 | 60.0 % ± 10.0 [50–70] | 10.0 % ± 10.0 [0–20] | 110 ± 10 [100–120] |" in \
        format_summary([row])


@pytest.mark.slow
def test_a_sweep_runs_resumes_its_unfinished_trial_and_is_read_by_export_and_evaluate(tmp_path, capsys):
    pytest.importorskip("ray", reason="the optional extra ffsm[ray] (make install installs it)")
    from ffsm.cli import main
    from runtime import Policy
    from training.train import train

    out = tmp_path / "sweep"
    argv = ["sweep", "--out", str(out), "--seeds", "1", "2", "--set", "hidden=16", *TINY_FLAGS[:2], *TINY_FLAGS[4:]]
    # seed 2 as a sweep killed mid-trial leaves it: a run folder with a checkpoint (at 200 of its 400 steps)
    partial = out / "seed2-hidden=16"
    train(preset("fast", **{**TINY, "hidden": 16, "total_steps": 200, "seed": 2}), partial, progress=False)
    before = (partial / "episodes.jsonl").read_bytes()
    assert not (partial / TRIAL_RESULT).exists()

    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "2 trials in" in printed and "0 finished, 2 to run" in printed
    r1 = json.loads((out / "seed1-hidden=16" / TRIAL_RESULT).read_text())
    r2 = json.loads((partial / TRIAL_RESULT).read_text())
    assert r1["resumed_from_env_steps"] == 0 and r1["env_steps"] >= 400
    assert r2["resumed_from_env_steps"] == 200 and r2["env_steps"] >= 400
    assert (partial / "episodes.jsonl").read_bytes().startswith(before)  # continued, not started again
    assert r1["config"]["hidden"] == 16 and r2["config"]["seed"] == 2
    summary = (out / "summary.md").read_text()
    assert "| `hidden=16` | 1, 2 |" in summary and "| `hidden=16` | 1, 2 |" in printed
    rows = json.loads((out / "summary.json").read_text())["rows"]
    assert rows[0]["trials"] == ["seed1-hidden=16", "seed2-hidden=16"]

    # an ordinary run folder: ffsm export and ffsm evaluate read it
    onnx = tmp_path / "seed1.onnx"
    assert main(["export", "--run", str(out / "seed1-hidden=16"), "--out", str(onnx)]) == 0
    Policy(onnx)
    assert main(["evaluate", "--model", str(onnx), "--episodes", "1", "--max-steps", "5"]) == 0
    capsys.readouterr()

    # the same command again: nothing to run, nothing rewritten
    stamps = {p: p.stat().st_mtime_ns for p in out.glob(f"*/{TRIAL_RESULT}")}
    assert main(argv) == 0
    assert "2 finished, 0 to run" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in out.glob(f"*/{TRIAL_RESULT}")} == stamps

    # another plan in the same folder is refused in one line
    assert main([*argv[:4], "3", *argv[5:]]) == 2
    err = capsys.readouterr().err
    assert "holds another sweep" in err and err.count("\n") == 1


def test_sweep_help_does_not_import_ray_or_torch():
    import subprocess
    import sys

    code = ("import sys, argparse\nfrom training.cli import register\np = argparse.ArgumentParser()\n"
            "register(p.add_subparsers())\nprint('ray' in sys.modules, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.stdout.split() == ["False", "False"]


def test_a_sweep_on_an_address_where_no_ray_answers_is_one_line(tmp_path, capsys):
    pytest.importorskip("ray", reason="the optional extra ffsm[ray] (make install installs it)")
    from ffsm.cli import main
    from tests._servers import free_port

    port = free_port()
    assert main(["sweep", "--out", str(tmp_path / "s"), "--seeds", "1", "--ray", f"127.0.0.1:{port}", *TINY_FLAGS]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"ffsm sweep: error: --ray: expected a running Ray cluster at '127.0.0.1:{port}'")
    assert "nothing answers there" in err and err.count("\n") == 1
