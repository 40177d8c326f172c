"""ffsm installed as a user installs it: the wheel in a fresh virtual environment, the commands from an empty folder.

Builds the wheel (``pip wheel --no-deps``) from a copy of the sources, installs it with the ``serve`` and
``validate`` extras into a new venv (no system site packages, not editable; pip resolves the dependencies from
the index as CI does), then, with ``PYTHONPATH`` cleared and an empty temporary working folder, runs ``ffsm demo``,
``ffsm evaluate --episodes 2``, ``ffsm urdf --out`` and ``ffsm serve`` until ``/readyz`` is 200. Torch is refused
by a constraint: none of these commands may need it (an unpinned torch would download a multi-GB build).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tomllib
import urllib.request
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from tests._servers import free_port, wait_ready

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_SHA256 = hashlib.sha256((ROOT / "models" / "policy.onnx").read_bytes()).hexdigest()
EXTRAS = "serve,validate"
_DIRECT = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def _copy_sources(dest: Path) -> Path:
    """pyproject.toml, README.md and every folder the distribution ships (its package list, package-dir mapped),
    without caches or build leftovers, so that the build never writes into the repository."""
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {setuptools.get("package-dir", {}).get(p, p.replace(".", "/")).split("/")[0]
               for p in setuptools["packages"]}
    dest.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, dest / name)
    for folder in sorted(folders):
        shutil.copytree(ROOT / folder, dest / folder, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dest


def _user_env(venv: Path) -> dict[str, str]:
    """The environment of a user of the venv: its bin first on PATH, no PYTHONPATH, no FFSM_* settings."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("FFSM_") and k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", PYTHONNOUSERSITE="1",
               PYTHONUNBUFFERED="1", TQDM_DISABLE="1")
    return env


def _run(args: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{' '.join(args)} exited {res.returncode}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


def test_the_installed_wheel_runs_every_command_from_an_empty_folder(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels),
          str(_copy_sources(tmp_path / "src"))], tmp_path, {**os.environ, "PYTHONPATH": ""}, 300)
    (wheel,) = wheels.glob("ffsm-*.whl")

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path, _user_env(venv), 120)
    py = venv / "bin" / "python"
    env = _user_env(venv)
    no_torch = tmp_path / "no-torch.txt"
    no_torch.write_text("torch<0\n")  # any requirement on torch becomes unsatisfiable: a clear failure, no download
    _run([str(py), "-m", "pip", "install", "-q", "-c", str(no_torch), f"{wheel}[{EXTRAS}]"], tmp_path, env, 600)

    work = tmp_path / "work"
    work.mkdir()
    where = json.loads(_run([str(py), "-c", "import json, sys, ffsm, runtime; "
                             "print(json.dumps([ffsm.__file__, runtime.__file__, sys.path]))"], work, env, 60).stdout)
    site = Path(where[0]).parents[1]
    assert site.name == "site-packages" and site.is_relative_to(venv) and Path(where[1]).is_relative_to(site), where
    assert not any(p and Path(p).resolve().is_relative_to(ROOT) for p in where[2]), where[2]  # not on the path
    assert subprocess.run([str(py), "-c", "import torch"], env=env, cwd=work, capture_output=True).returncode != 0
    packaged = site / "ffsm" / "models" / "policy.onnx"
    assert (site / "ffsm" / "models" / "policy.md").is_file()
    ranker = _run([str(py), "-c", "from runtime.path_ranker import PathRanker, shipped_ranker; "
                   "print(PathRanker(shipped_ranker()).path)"], work, env, 60).stdout.strip()
    assert ranker == str(site / "ffsm" / "models" / "path_ranker.onnx"), ranker
    paper = _run([str(py), "-c", "from runtime import Policy, resolve_model; "  # the second policy by its name
                  "p = resolve_model('paper-target').path; print(p, Policy(p).target_domain.kind)"],
                 work, env, 60).stdout.split()
    assert paper == [str(site / "ffsm" / "models" / "policy_paper_target.onnx"), "single"], paper
    model_line = f"model {packaged} (sha256 {SHIPPED_SHA256[:12]}, packaged: package ffsm.models)"
    listed = json.loads(_run([str(venv / "bin" / "ffsm"), "models", "--json"], work, env, 60).stdout)
    assert [(m["name"], m["model_file"]["path"]) for m in listed["models"]] == [
        ("any-target", str(packaged)), ("paper-target", str(site / "ffsm" / "models" / "policy_paper_target.onnx"))]
    assert (listed["default"]["rule"], listed["default"]["sha256"]) == ("packaged", SHIPPED_SHA256)
    assert listed["card"] == str(site / "ffsm" / "models" / "policy.md"), listed["card"]

    demo = _run([str(venv / "bin" / "ffsm"), "demo"], work, env, 300)
    assert demo.stdout.splitlines()[0] == f"ffsm demo: {model_line}", demo.stdout[:500]
    assert "gjm-dls" not in demo.stdout + demo.stderr
    report = json.loads((work / "runs" / "demo" / "validation.json").read_text())
    assert [(s["scenario"], s["controller"], s["passed"]) for s in report["scenarios"]] == [
        ("paper", "policy", True), ("montecarlo", "policy", True)]

    ev = _run([str(venv / "bin" / "ffsm"), "evaluate", "--episodes", "2", "--json", "eval.json"], work, env, 300)
    assert ev.stdout.splitlines()[0] == f"ffsm evaluate: {model_line}", ev.stdout[:500]
    rec = json.loads((work / "eval.json").read_text())
    assert (rec["model"], rec["model_sha256"], rec["episodes"]) == (str(packaged), SHIPPED_SHA256, 2)

    _run([str(venv / "bin" / "ffsm"), "urdf", "--out", "robot.urdf"], work, env, 60)
    robot = ET.parse(work / "robot.urdf").getroot()
    assert robot.tag == "robot" and len(robot.findall("joint")) >= 7

    port = free_port()
    server = subprocess.Popen([str(venv / "bin" / "ffsm"), "serve", "--port", str(port)], cwd=work, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_ready(f"http://127.0.0.1:{port}/readyz", timeout=60, process=server) == 200
        with _DIRECT.open(f"http://127.0.0.1:{port}/readyz", timeout=5) as r:
            assert json.loads(r.read())["model_id"] == SHIPPED_SHA256
    finally:
        server.terminate()
        out, _ = server.communicate(timeout=30)
    assert out.splitlines()[0] == f"ffsm serve: {model_line}", out[:500]
    assert sorted(p.name for p in work.iterdir()) == ["eval.json", "robot.urdf", "runs"]
