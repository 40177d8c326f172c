"""Atomic writes, and what ``--resume`` does with a run folder left damaged or half-written."""

import json
import shutil
import subprocess
import sys
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.training.test_training import _tiny
from training.atomic import TEMP_SUFFIX, atomic_write, atomic_write_text, remove_temporaries
from training.config import FAST, TrainConfig
from training.export import load_actor
from training.train import CHECKPOINT_FORMAT, CheckpointError, Trainer, train

ROOT = Path(__file__).resolve().parents[2]


def cli_flags(cfg: TrainConfig) -> list[str]:
    """``ffsm train`` options that give ``cfg`` (``--set`` of each field that differs from the fast preset)."""
    flags = []
    for f in fields(TrainConfig):
        if getattr(cfg, f.name) != getattr(FAST, f.name):
            flags += ["--set", f"{f.name}={json.dumps(getattr(cfg, f.name))}"]
    return flags


# -- the atomic writer ---------------------------------------------------------------------

def test_a_write_that_fails_midway_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "best_actor.pt"
    atomic_write_text(path, "old contents")

    def crash(f):
        f.write(b"the first half of the new ")
        f.flush()
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, crash)
    assert path.read_text() == "old contents"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best_actor.pt"]


def test_the_written_file_has_the_mode_a_plain_open_gives(tmp_path):
    atomic_write_text(tmp_path / "atomic.txt", "x")
    (tmp_path / "plain.txt").write_text("x")
    assert (tmp_path / "atomic.txt").stat().st_mode == (tmp_path / "plain.txt").stat().st_mode


def test_a_torch_save_that_fails_midway_leaves_the_old_checkpoint_loadable(tmp_path):
    path = tmp_path / "checkpoint.pt"
    atomic_write(path, lambda f: torch.save({"w": torch.arange(5)}, f))

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("cannot pickle this")

    with pytest.raises(RuntimeError, match="cannot pickle"):
        atomic_write(path, lambda f: torch.save({"w": torch.zeros(10**5), "x": Unpicklable()}, f))
    assert torch.equal(torch.load(path)["w"], torch.arange(5))
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_a_write_replaces_the_file_whole(tmp_path):
    path = tmp_path / "config.json"
    atomic_write_text(path, "a" * 10_000)
    atomic_write_text(path, "b")
    assert path.read_text() == "b"
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]


def test_the_temporaries_of_killed_writes_are_removed_and_nothing_else(tmp_path):
    stale = tmp_path / f".checkpoint.pt.k3x9q{TEMP_SUFFIX}"
    stale.write_bytes(b"PK\x03\x04 half a zip")
    keep = [tmp_path / "checkpoint.pt", tmp_path / "notes.tmp", tmp_path / f"data{TEMP_SUFFIX}.txt"]
    for p in keep:
        p.write_text("x")
    assert remove_temporaries(tmp_path) == [stale]
    assert sorted(tmp_path.iterdir()) == sorted(keep)


# -- resuming a damaged or half-written run folder -----------------------------------------

def _cfg():
    return _tiny(total_steps=440, eval_every_steps=400, checkpoint_every_steps=10**9)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A run that evaluated (so it has metrics and a best actor) and ended with a checkpoint."""
    out = tmp_path_factory.mktemp("finished") / "run"
    train(_cfg(), out, progress=False)
    return out


@pytest.fixture
def run(finished_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished_run, out)
    return out


def _replay(out: Path) -> Path:
    (path,) = out.glob("replay-*.npz")
    return path


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _same_size_other_contents(path: Path) -> None:
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["reward"] = arrays["reward"] + 1.0
    np.savez(path, **arrays)


def _older_format(path: Path) -> None:
    state = torch.load(path, weights_only=False)
    del state["format"]
    torch.save(state, path)


DAMAGES = {
    "checkpoint missing": (lambda out: (out / "checkpoint.pt").unlink(),
                           r"checkpoint\.pt: missing, nothing to resume"),
    "checkpoint truncated": (lambda out: _truncate(out / "checkpoint.pt"),
                             r"checkpoint\.pt: unreadable, truncated or not a checkpoint \("),
    "checkpoint of an older format": (lambda out: _older_format(out / "checkpoint.pt"),
                                      rf"checkpoint\.pt: checkpoint format none, expected {CHECKPOINT_FORMAT}"),
    "replay missing": (lambda out: _replay(out).unlink(),
                       r"replay-[0-9a-f]{16}\.npz: missing \(the replay buffer named by .*checkpoint\.pt\)"),
    "replay truncated": (lambda out: _truncate(_replay(out), 0.9),
                         r"replay-[0-9a-f]{16}\.npz: \d+ bytes, expected \d+ \(truncated or replaced\) \(the replay"),
    "replay of another moment": (lambda out: _same_size_other_contents(_replay(out)),
                                 r"replay-[0-9a-f]{16}\.npz: contents differ from the recorded sha256"),
    "episodes cut short": (lambda out: _truncate(out / "episodes.jsonl"),
                           r"episodes\.jsonl: \d+ bytes, shorter than the \d+ bytes .*checkpoint\.pt recorded of it"),
    "eval missing": (lambda out: (out / "eval.jsonl").unlink(),
                     r"eval\.jsonl: missing, but the \d+ bytes .*checkpoint\.pt recorded of it"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGES))
def test_resume_refuses_a_damaged_folder_in_one_line_and_changes_nothing(run, damage):
    make, message = DAMAGES[damage]
    make(run)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with pytest.raises(CheckpointError, match=message) as info:
        Trainer(_cfg(), run).load()
    assert "\n" not in str(info.value)
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


def test_the_cli_refuses_a_truncated_checkpoint_in_one_line(run):
    _truncate(run / "checkpoint.pt")
    cmd = [sys.executable, "-m", "ffsm", "train", "--out", str(run), "--resume", "--no-progress", *cli_flags(_cfg())]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith("ffsm train: error: ") and "checkpoint.pt: unreadable, truncated" in line


def test_training_into_a_folder_that_holds_a_run_is_refused_without_resume(run):
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    with pytest.raises(CheckpointError, match=r"already holds a run \(checkpoint.pt, episodes.jsonl, eval.jsonl\); "
                                              r"continue it with --resume"):
        train(_cfg(), run, progress=False)
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # nothing appended or deleted


def test_resume_puts_the_folder_back_as_it_was_at_the_checkpoint(run):
    """What a run killed after its checkpoint leaves behind goes: lines appended since, temporaries of
    half-done writes, a replay file no checkpoint names, a best actor newer than the checkpoint."""
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    pristine = {p.name: p.read_bytes() for p in run.iterdir()}
    with open(run / "episodes.jsonl", "a") as f:
        f.write('{"return": 1.0, "success": fal')
    with open(run / "eval.jsonl", "a") as f:
        f.write('{"env_steps": 800}\n')
    (run / f".checkpoint.pt.a1b2c3{TEMP_SUFFIX}").write_bytes(b"PK\x03\x04")
    (run / "replay-00000000deadbeef.npz").write_bytes(b"newer")
    torch.save({"actor": {}, "eval": {"env_steps": 800}, "config": asdict(_cfg())}, run / "best_actor.pt")
    tr = Trainer(_cfg(), run)
    tr.load()
    assert tr.env_steps == state["counters"]["env_steps"] and tr.episodes == state["counters"]["episodes"]
    assert sorted(p.name for p in run.iterdir()) == sorted(pristine)
    for name in ("episodes.jsonl", "eval.jsonl", state["replay"]["file"], "checkpoint.pt", "config.json"):
        assert (run / name).read_bytes() == pristine[name], name
    actor, _ = load_actor(run)
    for k, v in actor.state_dict().items():
        assert torch.equal(v, state["best_actor"]["actor"][k]), k
    assert torch.load(run / "best_actor.pt", weights_only=False)["eval"] == state["best_actor"]["eval"]


def test_a_checkpoint_names_its_replay_and_the_old_replay_goes(tmp_path):
    tr = Trainer(_cfg(), tmp_path / "run")
    tr.iteration()
    tr.save()
    first = _replay(tmp_path / "run")
    tr.iteration()
    tr.save()
    second = _replay(tmp_path / "run")
    assert first.name != second.name
    state = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert state["replay"]["file"] == second.name and state["replay"]["bytes"] == second.stat().st_size
    # The same state saved again names the same file.
    tr.save()
    assert _replay(tmp_path / "run") == second
