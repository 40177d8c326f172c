"""``ffsm models``: the shipped policies (or given files) with their sha256, targets and recorded evaluation."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import onnx
import pytest

from ffsm.cli import main
from plant import model_format as mf
from runtime import TargetDomain
from runtime.cli import evaluation_headline
from runtime.model_file import SHIPPED_MODELS, packaged_model
from tests.runtime.models import default_metadata, mlp_model, save


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 0
    return capsys.readouterr().out


def _metadata(path: Path) -> dict[str, str]:
    """The file's metadata read with onnx itself, not through the runtime."""
    return {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}


def test_every_shipped_policy_is_listed_with_its_own_file_and_figures(capsys: pytest.CaptureFixture[str]) -> None:
    report = json.loads(_run(["models", "--json"], capsys))
    assert [m["name"] for m in report["models"]] == list(SHIPPED_MODELS)
    for row in report["models"]:
        path = packaged_model(SHIPPED_MODELS[row["name"]])
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        assert row["model_file"]["sha256"] == digest and row["summary"]["sha256"] == digest[:12]
        assert row["summary"]["file"] == path.name
        meta = _metadata(path)
        assert row["metadata"]["target_domain"] == json.loads(meta[mf.KEY_TARGET_DOMAIN])
        assert row["summary"]["git_commit"] == meta[mf.KEY_GIT_COMMIT]
        evaluation = json.loads(meta[mf.KEY_EVALUATION])
        figures = evaluation["controllers"]["policy"] if "controllers" in evaluation else evaluation
        assert row["summary"]["evaluation"].startswith(f"{100 * figures['success_rate']:.1f} % success")
        assert row["summary"]["acts_as"].startswith("dls-limits + correction ≤ ")  # both ship as residuals
    by_name = {m["name"]: m["summary"] for m in report["models"]}
    assert by_name["paper-target"]["targets"] == "one target: (0.5, 1.6, 1) m, pointing (0, 1, 0)"
    assert by_name["any-target"]["targets"].startswith("reach: wrist point within ")
    assert report["card"] is not None and Path(report["card"]).is_file()


def test_the_table_names_each_model_and_the_default(capsys: pytest.CaptureFixture[str],
                                                    monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)  # no ./models/policy.onnx: the default is the shipped model
    monkeypatch.delenv("FFSM_MODEL_PATH", raising=False)
    out = _run(["models"], capsys)
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["model", "file", "sha256"] and set(lines[1]) <= {"-", " "}
    for name, file in SHIPPED_MODELS.items():
        digest = hashlib.sha256(packaged_model(file).read_bytes()).hexdigest()
        assert any(line.split()[:3] == [name, file, digest[:12]] for line in lines[2:]), out
    default = hashlib.sha256(packaged_model().read_bytes()).hexdigest()[:12]
    assert f"without --model, commands here use: model {packaged_model()} (sha256 {default}, packaged" in out


def test_a_given_file_is_described_from_its_own_metadata(capsys: pytest.CaptureFixture[str],
                                                         tmp_path: Path) -> None:
    box = {"kind": "box", "position_low": [0, 1, 0.5], "position_high": [1, 2, 1.5], "direction": [0, 0, 2],
           "max_angle": 0.5}
    path = save(mlp_model(metadata=default_metadata(**{mf.KEY_TARGET_DOMAIN: json.dumps(box)})), tmp_path / "p.onnx")
    report = json.loads(_run(["models", str(path), "--json"], capsys))
    (row,) = report["models"]
    assert row["name"] == str(path) and row["model_file"]["rule"] == "explicit"
    assert row["summary"] == {"file": "p.onnx", "sha256": hashlib.sha256(path.read_bytes()).hexdigest()[:12],
                              "targets": "box (0, 1, 0.5) to (1, 2, 1.5) m, pointing within 28.6° of (0, 0, 1)",
                              "acts_as": "rates ≤ 0.15 rad/s", "evaluation": "none recorded", "git_commit": None}


@pytest.mark.parametrize(("spec", "summary"), [
    ({"kind": "single", "position": [0.5, 1.6, 1.0], "direction": [0, 3, 0]},
     "one target: (0.5, 1.6, 1) m, pointing (0, 1, 0)"),
    ({"kind": "any"}, "any target"),
])
def test_each_domain_kind_says_what_it_holds(spec: dict[str, object], summary: str) -> None:
    assert TargetDomain.from_json(spec).summary() == summary


def test_the_headline_reads_both_shapes_of_an_evaluation() -> None:
    one = {"starts": "near-collision", "seed": 2026, "episodes": 500, "success_rate": 0.888, "collision_rate": 0.002}
    assert evaluation_headline(one) == "88.8 % success, 0.2 % self-collision of 500 (near-collision starts, seed 2026)"
    several = {"seed": 30011, "starts": "random", "targets": "random",
               "controllers": {"dls-limits": {"episodes": 500, "success_rate": 0.9},
                               "policy": {"episodes": 500, "success_rate": 0.762, "collision_rate": 0.0}}}
    assert evaluation_headline(several) == ("76.2 % success, 0.0 % self-collision of 500 (random starts, targets of "
                                            "its domain, seed 30011)")
    for missing in (None, [], {}, {"controllers": {"dls-limits": {"success_rate": 1.0}}}, {"success_rate": "high"}):
        assert evaluation_headline(missing) == "none recorded"


def test_without_onnxruntime_it_says_which_extra_to_install(capsys: pytest.CaptureFixture[str],
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # what an environment without it does on import
    assert main(["models"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ffsm models: error: reading a model needs onnxruntime") and "ffsm[validate]" in err, err


def test_the_path_ranker_is_listed_and_refused_as_a_policy(capsys: pytest.CaptureFixture[str]) -> None:
    from plant.ranker_format import KEY_FIT
    from runtime import Policy, PolicyLoadError
    from runtime.path_ranker import shipped_ranker

    path = shipped_ranker()
    ranker = json.loads(_run(["models", "--json"], capsys))["path_ranker"]
    assert ranker["path"] == str(path) and ranker["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    coverage = json.loads(_metadata(path)[KEY_FIT])["held_out_coverage"]
    assert f"in {100 * coverage['ranker']:.1f} %, or one of as many random proposals in " \
           f"{100 * coverage['random']:.1f} %" in ranker["summary"]
    with pytest.raises(PolicyLoadError, match="a path ranker .* not a policy"):
        Policy(path)
    assert main(["models", str(path)]) == 2
    assert "MODEL: model file" in capsys.readouterr().err


def test_a_default_that_every_command_would_refuse_is_said_so(capsys: pytest.CaptureFixture[str],
                                                              monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("FFSM_MODEL_PATH", str(tmp_path / "gone.onnx"))
    out = _run(["models", "any-target"], capsys)  # a name given is still listed
    assert "any-target" in out
    assert f"without --model, commands here stop: model file '{tmp_path / 'gone.onnx'}' (from FFSM_MODEL_PATH): " \
           "not found" in out
    assert json.loads(_run(["models", "any-target", "--json"], capsys))["default"] == {
        "error": f"model file '{tmp_path / 'gone.onnx'}' (from FFSM_MODEL_PATH): not found"}
