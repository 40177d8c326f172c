"""The distribution's contents (pyproject.toml) and the model every command reports using.

The slow end-to-end check (build the wheel, install it in a fresh venv, run the commands from an empty folder)
is tests/test_install.py.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from ffsm.cli import main
from runtime.model_file import packaged_model

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]
NOT_SHIPPED = {"tests", "bench"}
"""Top-level folders with an ``__init__.py`` that are not part of the distribution."""
SKIP = {"build", "dist", "runs", "out", "node_modules"}


def _package_folders() -> dict[str, Path]:
    """Every folder with an ``__init__.py`` under the repository root (outside NOT_SHIPPED, hidden and build
    folders), by the package name it installs as (``package-dir`` mapped)."""
    by_folder = {Path(folder): name for name, folder in SETUPTOOLS.get("package-dir", {}).items()}
    found = {}
    for init in sorted(ROOT.rglob("__init__.py")):
        rel = init.parent.relative_to(ROOT)
        top = rel.parts[0]
        if top in NOT_SHIPPED or top in SKIP or top.startswith(".") or top.endswith(".egg-info"):
            continue
        mapped = next((name + "".join(f".{p}" for p in rel.parts[len(folder.parts):])
                       for folder, name in by_folder.items() if rel.parts[:len(folder.parts)] == folder.parts), None)
        found[mapped or ".".join(rel.parts)] = rel
    return found


def test_every_package_folder_is_in_the_explicit_package_list() -> None:
    listed = set(SETUPTOOLS["packages"])
    folders = _package_folders()
    missing = sorted(set(folders) - listed)
    assert not missing, f"folders with an __init__.py missing from [tool.setuptools] packages: " \
                        f"{[str(folders[m]) for m in missing]}"
    assert sorted(listed - set(folders)) == [], "listed packages without a folder"
    assert {"plant", "training", "runtime", "service", "service.routes", "validation", "ffsm",
            "ffsm.models"} <= listed


def test_the_shipped_model_and_its_card_are_package_data_of_ffsm_models() -> None:
    assert SETUPTOOLS["package-dir"]["ffsm.models"] == "models"
    data = SETUPTOOLS["package-data"]["ffsm.models"]
    assert {"policy.onnx", "policy.md", "path_ranker.onnx", "policy_paper_target.onnx"} <= set(data)
    for name in data:
        assert (ROOT / "models" / name).is_file(), name


def test_validate_from_another_folder_names_the_packaged_model_first(tmp_path: Path, monkeypatch,
                                                                      capsys) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("FFSM_MODEL_PATH", raising=False)
    main(["validate", "--scenario", "paper", "--runs", "1", "--max-steps", "3"])  # too short to succeed: exit 1
    first = capsys.readouterr().out.splitlines()[0]
    assert re.fullmatch(rf"ffsm validate: model {re.escape(str(packaged_model()))} \(sha256 [0-9a-f]{{12}}, "
                        r"packaged: package ffsm\.models\)", first), first


def test_evaluate_names_the_model_from_the_environment_first(tmp_path: Path, monkeypatch, capsys) -> None:
    local = tmp_path / "mine.onnx"
    local.write_bytes(packaged_model().read_bytes())
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FFSM_MODEL_PATH", "mine.onnx")
    assert main(["evaluate", "--episodes", "1", "--max-steps", "2"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith(f"ffsm evaluate: model {local.resolve()} (sha256 ") and "explicit: FFSM_MODEL_PATH" in first


@pytest.mark.parametrize("command", [["evaluate", "--episodes", "1"], ["validate", "--scenario", "paper"],
                                     ["demo"]])
def test_a_missing_model_named_by_the_environment_is_one_line_exit_2(command: list[str], tmp_path: Path,
                                                                     monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("FFSM_MODEL_PATH", str(tmp_path / "gone.onnx"))
    assert main(command) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"ffsm {command[0]}: error: model file '{tmp_path / 'gone.onnx'}' (from FFSM_MODEL_PATH): not found"
