"""``runtime.resolve_model``: the one order in which every command and the service pick the ONNX file."""

from __future__ import annotations

import hashlib
import re
import shutil
from pathlib import Path

import pytest

from runtime import ModelFile, PolicyLoadError, resolve_model
from runtime.model_file import ENV_VAR, RULES, SHIPPED_MODELS, packaged_model

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "policy.onnx"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture()
def workdir(tmp_path: Path) -> Path:
    """An empty working folder with its own ``models/policy.onnx`` (a copy of the shipped file plus one byte, so
    that its sha256 differs)."""
    (tmp_path / "models").mkdir()
    local = tmp_path / "models" / "policy.onnx"
    local.write_bytes(SHIPPED.read_bytes() + b"\0")
    return tmp_path


def test_the_flag_comes_first(workdir: Path, tmp_path: Path) -> None:
    flag = tmp_path / "flag.onnx"
    shutil.copyfile(SHIPPED, flag)
    other = tmp_path / "env.onnx"
    shutil.copyfile(SHIPPED, other)
    m = resolve_model(str(flag), environ={ENV_VAR: str(other)}, cwd=workdir)
    assert (m.path, m.rule, m.origin, m.sha256) == (flag.resolve(), "explicit", "--model", _sha(flag))


def test_the_environment_variable_comes_before_the_working_folder(workdir: Path, tmp_path: Path) -> None:
    env = tmp_path / "env.onnx"
    shutil.copyfile(SHIPPED, env)
    m = resolve_model(None, environ={ENV_VAR: str(env)}, cwd=workdir)
    assert (m.path, m.rule, m.origin) == (env.resolve(), "explicit", ENV_VAR)


def test_a_relative_explicit_path_is_relative_to_the_working_folder(workdir: Path) -> None:
    m = resolve_model("models/policy.onnx", environ={}, cwd=workdir)
    assert m.path == (workdir / "models" / "policy.onnx").resolve() and m.rule == "explicit"


def test_the_working_folder_model_comes_before_the_packaged_one(workdir: Path) -> None:
    for empty in (None, ""):  # an empty flag or variable counts as not given
        m = resolve_model(empty, environ={ENV_VAR: ""}, cwd=workdir)
        assert (m.path, m.rule, m.origin) == ((workdir / "models" / "policy.onnx").resolve(), "working folder",
                                             "./models/policy.onnx")
        assert m.sha256 == _sha(workdir / "models" / "policy.onnx") != _sha(SHIPPED)


def test_from_an_empty_folder_the_packaged_model_is_used(tmp_path: Path) -> None:
    m = resolve_model(None, environ={}, cwd=tmp_path)
    assert m.rule == "packaged" and m.origin == "package ffsm.models"
    assert m.path == packaged_model() and m.path.is_absolute()
    assert m.sha256 == _sha(m.path) == _sha(SHIPPED)  # the repository's shipped file, whichever way it is found


@pytest.mark.parametrize(("flag", "env", "origin"), [("absent.onnx", None, "--model"),
                                                      (None, "absent.onnx", ENV_VAR)])
def test_a_missing_explicit_file_is_an_error_naming_it_and_its_origin(workdir: Path, flag, env, origin) -> None:
    # The working folder holds a model: a named file that is missing never falls through to it.
    with pytest.raises(PolicyLoadError, match=rf"model file 'absent\.onnx' \(from {re.escape(origin)}\): not found"):
        resolve_model(flag, environ={} if env is None else {ENV_VAR: env}, cwd=workdir)


def test_a_folder_is_not_a_model_file(workdir: Path) -> None:
    with pytest.raises(PolicyLoadError, match=r"model file 'models' \(from --model\): not a file"):
        resolve_model("models", environ={}, cwd=workdir)


def test_the_origin_of_an_explicit_file_can_be_named(tmp_path: Path) -> None:
    with pytest.raises(PolicyLoadError, match=r"\(from FFSM_MODEL_PATH or --model\): not found"):
        resolve_model(tmp_path / "x.onnx", origin="FFSM_MODEL_PATH or --model", environ={}, cwd=tmp_path)


def test_the_description_names_path_sha256_prefix_and_rule(tmp_path: Path) -> None:
    m = resolve_model(None, environ={}, cwd=tmp_path)
    assert isinstance(m, ModelFile) and m.rule in RULES
    assert m.sha256_prefix == m.sha256[:12] and re.fullmatch(r"[0-9a-f]{12}", m.sha256_prefix)
    assert m.describe() == f"model {m.path} (sha256 {m.sha256_prefix}, packaged: package ffsm.models)"
    assert m.to_json() == {"path": str(m.path), "rule": "packaged", "origin": "package ffsm.models",
                           "sha256": m.sha256}


@pytest.mark.parametrize(("name", "file"), sorted(SHIPPED_MODELS.items()))
@pytest.mark.parametrize("via", ["flag", "env"])
def test_a_shipped_policy_is_named_by_its_short_name(workdir: Path, name: str, file: str, via: str) -> None:
    # The working folder holds a model of its own: the name still picks the package's file.
    flag, environ = (name, {}) if via == "flag" else (None, {ENV_VAR: name})
    m = resolve_model(flag, environ=environ, cwd=workdir)
    where = "--model" if via == "flag" else ENV_VAR
    assert m.rule == "explicit" and m.origin == f"{where} {name}, package ffsm.models"
    assert m.path == packaged_model(file) and m.path.name == file
    assert m.sha256 == _sha(ROOT / "models" / file)


def test_the_two_shipped_policies_are_different_files() -> None:
    paths = {resolve_model(name, environ={}).path for name in SHIPPED_MODELS}
    assert len(paths) == len(SHIPPED_MODELS) == 2
    assert resolve_model("any-target", environ={}).path == packaged_model()  # the default model


def test_a_path_spelt_like_a_name_is_a_file(workdir: Path) -> None:
    with pytest.raises(PolicyLoadError, match=r"model file '\./paper-target' \(from --model\): not found"):
        resolve_model("./paper-target", environ={}, cwd=workdir)
    (workdir / "paper-target").write_bytes(SHIPPED.read_bytes())
    m = resolve_model("./paper-target", environ={}, cwd=workdir)
    assert m.path == workdir / "paper-target" and m.origin == "--model"


def test_every_commands_model_help_names_the_shipped_policies() -> None:
    from ffsm.args import MODEL_HELP

    listed = MODEL_HELP.split("shipped policy: ")[1].split(" (")[0].split(", ")
    assert listed == list(SHIPPED_MODELS)
