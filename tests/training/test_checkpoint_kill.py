"""A real ``ffsm train`` process SIGKILLed again and again while it checkpoints: ``--resume`` refuses
(one line) while there is no checkpoint yet, and otherwise always finds a consistent checkpoint +
replay pair, and the run pieced together from the killed sessions ends bit for bit where an
uninterrupted run ends; ``best_actor.pt`` loads after every kill.

Kills land three ways (seeded): the process kills itself with SIGKILL just before the n-th (n
random) call of one step of the checkpoint protocol (the rename of a written replay temporary,
of a checkpoint temporary or of a best-actor temporary; the deletion of the replaced replay; any
fsync); the test kills it as soon as it sees the n-th temporary file of a write appear (aimed at
the write window); or the test kills it at a random time after the run started.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from plant.observation import OBS_DIM
from plant.params import N_JOINTS
from tests.training.test_checkpoint import cli_flags
from tests.training.test_training import _tiny
from training.atomic import TEMP_SUFFIX
from training.export import load_actor
from training.replay import ReplayBuffer

ROOT = Path(__file__).resolve().parents[2]
CFG = _tiny(total_steps=2000, eval_every_steps=400, checkpoint_every_steps=100)
TIMEOUT = 120.0

# Runs ffsm and SIGKILLs it just before its argv[3]-th call of os.<argv[1]> (fsync: any; replace: onto a
# file of the run folder argv[4] whose name starts with argv[2]; unlink: of such a file).
SELF_KILL = """
import os, signal, sys
name, prefix, nth, run = sys.argv[1], sys.argv[2], int(sys.argv[3]), os.path.realpath(sys.argv[4])
orig = getattr(os, name)
calls = 0
def concerns(path):
    path = os.path.realpath(os.fspath(path))
    return os.path.dirname(path) == run and os.path.basename(path).startswith(prefix)
def wrapped(*args, **kwargs):
    global calls
    if name == "fsync" or concerns(args[-1]):
        calls += 1
        if calls == nth:
            os.kill(os.getpid(), signal.SIGKILL)
    return orig(*args, **kwargs)
setattr(os, name, wrapped)
sys.argv = ["ffsm", *sys.argv[5:]]
from ffsm.cli import main
raise SystemExit(main())
"""
SELF_KILLS = (("replace", "checkpoint.pt", 3), ("replace", "replay-", 3), ("unlink", "replay-", 3),
              ("replace", "best_actor.pt", 1), ("fsync", "", 30))
"""(call, file name prefix, largest n) of the self-kills: before a checkpoint is renamed into place
(its replay already is), before a replay is, before the replay the new checkpoint replaced is
deleted, before the best actor is renamed into place, before any fsync."""


def _ffsm_args(out: Path, resume: bool) -> list[str]:
    return ["train", "--out", str(out), "--no-progress", *(["--resume"] if resume else []), *cli_flags(CFG)]


def _start(out: Path, resume: bool, self_kill: tuple[str, str, int] | None = None) -> subprocess.Popen:
    if self_kill is None:
        cmd = [sys.executable, "-m", "ffsm", *_ffsm_args(out, resume)]
    else:
        cmd = [sys.executable, "-c", SELF_KILL, *map(str, self_kill), str(out), *_ffsm_args(out, resume)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _temporaries(out: Path) -> set[str]:
    try:
        return {n for n in os.listdir(out) if n.endswith(TEMP_SUFFIX)}
    except FileNotFoundError:
        return set()


def _wait_for_new_temporary(proc: subprocess.Popen, out: Path, nth: int) -> None:
    """Return as soon as the ``nth`` temporary file ``proc`` creates shows up (the first is that of
    the ``config.json`` a run writes when it starts)."""
    seen = _temporaries(out)
    new = 0
    deadline = time.monotonic() + TIMEOUT
    while proc.poll() is None and time.monotonic() < deadline:
        names = _temporaries(out) - seen
        if names:
            new += len(names)
            seen |= names
            if new >= nth:
                return
        time.sleep(0.0002)
    raise AssertionError(f"the training process ended (rc {proc.poll()}) before its write number {nth}")


def _referenced_replay(out: Path) -> str | None:
    try:
        return torch.load(out / "checkpoint.pt", weights_only=False)["replay"]["file"]
    except FileNotFoundError:
        return None


def _half_done(out: Path) -> set[tuple[str, int, int]]:
    """Traces of unfinished writes: temporaries, replay files no checkpoint names (name, inode, mtime)."""
    if not out.exists():
        return set()
    ref = _referenced_replay(out)
    names = _temporaries(out) | {p.name for p in out.glob("replay-*.npz") if p.name != ref}
    found = set()
    for name in names:
        try:
            st = (out / name).stat()
        except FileNotFoundError:
            continue
        found.add((name, st.st_ino, st.st_mtime_ns))
    return found


def _check_consistent(out: Path) -> int:
    """The checkpoint on disk and the files it names belong together (checked here independently of
    the resume code: the replay's fill level against the checkpoint's step, the metrics' line counts
    against its counters); returns its step."""
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    counters = state["counters"]
    buf = ReplayBuffer(CFG.buffer_size, OBS_DIM, N_JOINTS)
    buf.load(out, state["replay"])
    steps = counters["env_steps"]
    assert (buf.size, buf.pos) == (min(steps, buf.capacity), steps % buf.capacity)
    episodes = (out / "episodes.jsonl").read_bytes()[: state["metrics"]["episodes.jsonl"]].decode().splitlines()
    assert len(episodes) == counters["episodes"]
    assert all(json.loads(line)["env_steps"] <= steps for line in episodes)
    evals = []
    if (out / "eval.jsonl").exists():
        evals = (out / "eval.jsonl").read_bytes()[: state["metrics"]["eval.jsonl"]].decode().splitlines()
    every = CFG.eval_every_steps
    assert [json.loads(line)["env_steps"] for line in evals] == list(range(every, counters["last_eval_step"] + 1, every))
    return steps


def _same(a, b, where="state"):
    """Equal all the way down, wall-clock times (``wall_s``, ``wall_used``) and file lengths aside."""
    if isinstance(a, dict):
        skip = {"wall_s", "wall_used", "metrics"}
        assert set(a) - skip == set(b) - skip, where
        for k in set(a) - skip:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


def _lines(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k != "wall_s"} for line in path.read_text().splitlines()]


@pytest.mark.slow
def test_sigkill_while_checkpointing_then_resume(tmp_path):
    rng = np.random.default_rng(15)
    reference = tmp_path / "uninterrupted"
    ref_proc = _start(reference, resume=False)
    out = tmp_path / "killed"

    # Kill 1: at the first write of a fresh run (before its config.json is renamed into place), before
    # any checkpoint exists.
    proc = _start(out, resume=False, self_kill=("replace", "config.json", 1))
    proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == -signal.SIGKILL
    assert _half_done(out), "no trace of the interrupted write"
    landed_inside = 1
    assert not (out / "checkpoint.pt").exists()
    res = subprocess.run([sys.executable, "-m", "ffsm", *_ffsm_args(out, resume=True)], cwd=ROOT,
                         capture_output=True, text=True, timeout=TIMEOUT)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
    assert res.stderr.strip().splitlines() == [f"ffsm train: error: {out / 'checkpoint.pt'}: missing, nothing to resume"]
    for p in out.iterdir():  # the user starts the run again
        p.unlink()

    plan = [*SELF_KILLS, "aimed", "aimed", "timed"]
    plan = [plan[i] for i in rng.permutation(len(plan))]
    resume = False
    log = []
    for how in plan:
        before = _half_done(out)
        if isinstance(how, tuple):
            call, prefix, most = how
            how = (call, prefix, int(rng.integers(1, most + 1)))
            proc = _start(out, resume, self_kill=how)
        else:
            proc = _start(out, resume)
            if how == "aimed":
                _wait_for_new_temporary(proc, out, int(rng.integers(1, 8)))
            else:  # at a random time after the run has started
                _wait_for_new_temporary(proc, out, 1)
                time.sleep(rng.uniform(0.0, 1.5))
            proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == -signal.SIGKILL, f"{how}: rc {proc.returncode}: {err[-2000:]}"
        inside = bool(_half_done(out) - before)
        if isinstance(how, tuple) and how[0] != "fsync":
            assert inside, f"{how}: no trace of the interrupted write"
        landed_inside += inside
        if (out / "best_actor.pt").exists():
            load_actor(out)  # never truncated
        log.append(f"{how}: {'inside' if inside else 'outside'} a write")
        if (out / "checkpoint.pt").exists():
            log[-1] += f", checkpoint at step {_check_consistent(out)}"
            resume = True
        else:  # killed before its first checkpoint: nothing to resume, the user starts the run again
            assert not resume, f"{how}: the checkpoint vanished"
            for p in out.iterdir():
                p.unlink()

    assert resume, "no kill came after the first checkpoint"
    res = subprocess.run([sys.executable, "-m", "ffsm", *_ffsm_args(out, resume=True)], cwd=ROOT,
                         capture_output=True, text=True, timeout=TIMEOUT)
    assert res.returncode == 0, res.stderr[-2000:]
    _, err = ref_proc.communicate(timeout=TIMEOUT)
    assert ref_proc.returncode == 0, err[-2000:]
    print(f"{len(plan) + 1} kills, {landed_inside} of them inside a write (a temporary or an unnamed replay left "
          "behind):", "; ".join(log))
    assert landed_inside >= 5

    # The pieced-together run is the uninterrupted one.
    for folder in (out, reference):
        assert not _temporaries(folder) and len(list(folder.glob("replay-*.npz"))) == 1, sorted(os.listdir(folder))
    assert _referenced_replay(out) == _referenced_replay(reference)  # named by their contents' hash
    _same(torch.load(out / "checkpoint.pt", weights_only=False), torch.load(reference / "checkpoint.pt",
                                                                            weights_only=False))
    _same(torch.load(out / "best_actor.pt", weights_only=False), torch.load(reference / "best_actor.pt",
                                                                            weights_only=False))
    for name in ("episodes.jsonl", "eval.jsonl"):
        assert _lines(out / name) == _lines(reference / name), name
    assert len(_lines(out / "eval.jsonl")) == CFG.total_steps // CFG.eval_every_steps + 1
