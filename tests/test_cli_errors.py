"""Every ``ffsm`` subcommand refuses wrong values with one line on stderr and exit status 2.

Each case runs the command in this process through :func:`ffsm.cli.main` (argparse's own exit
included) and checks: status 2, stderr exactly one line ``ffsm <command>: error: ...`` naming the
argument and what was expected, no traceback. A few cases run as real ``python -m ffsm``
processes to show the exit status end to end. Every case fails before any work is done (no
training, no closed loop beyond the first HTTP request).

The tests run as root, where ``chmod 000`` does not stop a read or a write; an unreadable input
is therefore a folder given where a file is expected or a file with corrupt content, and an
output that cannot be written is a path under a regular file (or a folder given for a file).
"""

from __future__ import annotations

import functools
import http.server
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from ffsm.cli import main
from tests._servers import free_port

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Paths:
    """The inputs the cases refer to as ``{name}``."""

    tmp: Path
    file: Path  # a regular file
    under_file: Path  # a path below a regular file: cannot be created
    empty_dir: Path  # an existing empty folder
    corrupt_onnx: Path
    corrupt_json: Path
    corrupt_run: Path  # a run folder whose best_actor.pt is garbage
    bad_config_run: Path  # a run folder whose config.json is garbage
    missing: Path
    unreachable: str  # a loopback URL where nothing listens
    model: Path  # a valid ONNX policy


@pytest.fixture(scope="module")
def paths(tmp_path_factory: pytest.TempPathFactory) -> Paths:
    from tests.runtime.models import mlp_model, save

    tmp = tmp_path_factory.mktemp("cli_errors")
    (tmp / "file.txt").write_text("not a folder\n")
    (tmp / "empty").mkdir()
    (tmp / "corrupt.onnx").write_bytes(b"\x08\x07garbage" * 50)
    (tmp / "corrupt.json").write_text("{not json")
    (tmp / "corrupt_run").mkdir()
    (tmp / "corrupt_run" / "best_actor.pt").write_bytes(b"truncated checkpoint")
    (tmp / "bad_config_run").mkdir()
    (tmp / "bad_config_run" / "config.json").write_text("[1, 2")
    return Paths(tmp=tmp, file=tmp / "file.txt", under_file=tmp / "file.txt" / "sub" / "out", empty_dir=tmp / "empty",
                 corrupt_onnx=tmp / "corrupt.onnx", corrupt_json=tmp / "corrupt.json",
                 corrupt_run=tmp / "corrupt_run", bad_config_run=tmp / "bad_config_run",
                 missing=tmp / "missing.onnx", unreachable=f"http://127.0.0.1:{free_port()}",
                 model=save(mlp_model(seed=0), tmp / "policy.onnx"))


def _format(argv: list[str], paths: Paths, **extra: str) -> list[str]:
    names = {k: str(v) for k, v in vars(paths).items()} | extra
    return [a.format(**names) for a in argv]


def run_in_process(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``ffsm.cli.main(argv)``: its exit status (argparse exits through ``SystemExit``) and stderr."""
    try:
        status = main(argv)
    except SystemExit as exc:
        status = exc.code if isinstance(exc.code, int) else 1
    return status, capsys.readouterr().err


def check_refused(status: int, err: str, argv: list[str], names: tuple[str, ...]) -> None:
    """Status 2; stderr one line ``ffsm [<command> [<action>]]: error: ...`` containing ``names``."""
    assert status == 2, err
    assert "Traceback" not in err, err
    assert err.endswith("\n") and err.count("\n") == 1, f"not one line:\n{err}"
    prog, sep, _ = err.partition(": error: ")
    assert sep and prog == " ".join(["ffsm", *argv[:len(prog.split()) - 1]]), err
    for name in names:
        assert name in err, f"{name!r} not in {err!r}"


# (argv, what stderr must contain: the argument's name and what was expected)
CASES: list[tuple[list[str], tuple[str, ...]]] = [
    # the command itself
    ([], ("COMMAND", "required")),
    (["bogus"], ("COMMAND", "invalid choice: 'bogus'")),
    (["fmu"], ("ACTION", "required")),
    (["evaluate", "--episodes", "1", "--bogus"], ("--bogus", "unrecognized arguments")),
    # demo
    (["demo", "--runs", "0"], ("--runs", "expected a positive integer, got '0'")),
    (["demo", "--runs", "-3"], ("--runs", "expected a positive integer, got '-3'")),
    (["demo", "--runs", "nan"], ("--runs", "expected a positive integer")),
    (["demo", "--out", "{file}"], ("--out", "expected an output folder", "is a file")),
    (["demo", "--out", "{under_file}"], ("--out", "expected an output folder", "cannot be created")),
    (["demo", "--model", "{corrupt_onnx}", "--out", "{empty_dir}"], ("--model", "not a loadable ONNX model")),
    # validate: counts, numbers, choices
    (["validate", "--runs", "0"], ("--runs", "expected a positive integer")),
    (["validate", "--runs", "-1"], ("--runs", "expected a positive integer")),
    (["validate", "--controller", "gjm-dls", "--runs", "9"], ("--runs", "the paper scenario has 4 starts, expected 1..4, got 9")),
    (["validate", "--seed", "-1"], ("--seed", "expected an integer >= 0")),
    (["validate", "--max-steps", "0"], ("--max-steps", "expected a positive integer")),
    (["validate", "--noise-deg", "nan"], ("--noise-deg", "expected a finite number >= 0, got 'nan'")),
    (["validate", "--noise-deg", "-5"], ("--noise-deg", "expected a finite number >= 0")),
    (["validate", "--gaussian-deg", "inf"], ("--gaussian-deg", "expected a finite number >= 0, got 'inf'")),
    (["validate", "--bias-deg=-inf"], ("--bias-deg", "expected a finite number")),
    (["validate", "--dropout", "2"], ("--dropout", "expected a probability in [0, 1], got '2'")),
    (["validate", "--dropout", "nan"], ("--dropout", "expected a probability in [0, 1]")),
    (["validate", "--outlier-prob", "-0.1"], ("--outlier-prob", "expected a probability in [0, 1]")),
    (["validate", "--outlier-deg", "nan"], ("--outlier-deg", "expected a finite number >= 0")),
    (["validate", "--min-success-rate", "1.5"], ("--min-success-rate", "expected a probability in [0, 1]")),
    (["validate", "--scenario", "bogus"], ("--scenario", "invalid choice: 'bogus'")),
    (["validate", "--controller", "bogus"], ("--controller", "invalid choice: 'bogus'")),
    (["validate", "--plant", "bogus"], ("--plant", "invalid choice: 'bogus'")),
    (["validate", "--apf-prediction", "bogus"], ("--apf-prediction", "invalid choice: 'bogus'")),
    (["validate", "--plan-seeds", "-1"], ("--plan-seeds", "expected an integer >= 0")),
    (["validate", "--plan-via-seeds", "-3"], ("--plan-via-seeds", "expected an integer >= 0")),
    (["validate", "--plan-via-spread", "0"], ("--plan-via-spread", "expected a finite number > 0")),
    (["validate", "--plan-objective", "stillest"], ("--plan-objective", "invalid choice: 'stillest'")),
    (["validate", "--plan-max-base-turn", "0"], ("--plan-max-base-turn", "expected an angle in (0, 180] degrees")),
    (["validate", "--stack", "standalone"], ("--stack", "the standalone stack was removed")),
    (["validate", "--plan-proposals", "0"], ("--plan-proposals", "expected a positive integer")),
    (["validate", "--plan-rng-seed", "-2"], ("--plan-rng-seed", "expected an integer >= 0")),
    (["validate", "--controller", "dls-plan", "--plan-ranker", "{missing}"], ("--plan-ranker", "not found")),
    (["validate", "--controller", "dls-plan", "--plan-ranker", "{corrupt_onnx}"],
     ("--plan-ranker", "not a loadable ONNX model")),
    # validate: files, folders, the model
    (["validate", "--plant", "fmu", "--fmu", "{missing}"], ("--fmu", "expected an existing file", "does not exist")),
    (["validate", "--plant", "fmu", "--fmu", "{empty_dir}"], ("--fmu", "expected a file")),
    (["validate", "--plant", "fmu", "--fmu", "{corrupt_json}"], ("--fmu", "expected an FMU", "not a zip archive")),
    (["validate", "--fmu", "{corrupt_json}"], ("--fmu", "--plant fmu only")),
    (["validate", "--json", "{under_file}"], ("--json", "expected an output file", "is a file, not a folder")),
    (["validate", "--json", "{empty_dir}"], ("--json", "expected an output file", "is a folder")),
    (["validate", "--markdown", "{under_file}"], ("--markdown", "expected an output file")),
    (["validate", "--plots", "{file}"], ("--plots", "expected an output folder", "is a file")),
    (["validate", "--model", "{corrupt_onnx}"], ("--model", "not a loadable ONNX model")),
    (["validate", "--model", "{empty_dir}"], ("--model", "not a file")),
    # validate: the service
    (["validate", "--url", "ftp://127.0.0.1/"], ("--url", "expected an http:// or https:// URL")),
    (["validate", "--url", "127.0.0.1:8000"], ("--url", "expected an http:// or https:// URL")),
    (["validate", "--url", "http://127.0.0.1:99999"], ("--url", "its port is not in 1..65535")),
    (["validate", "--url", "{unreachable}"], ("--url", "expected a running ffsm service", "nothing answers")),
    (["validate", "--url", "{not_a_service}"], ("--url", "expected a ready ffsm service", "HTTP 404")),
    (["validate", "--runs", "1", "--url", "{token_service}"], ("--url", "HTTP 401")),
    (["validate", "--controller", "dls-plan", "--plan-via-seeds", "4", "--url", "{unreachable}"],
     ("--plan-*", "over --url the service's own planner flies", "FFSM_PLAN_")),
    (["validate", "--http-sessions", "8"], ("--http-sessions", "applies to campaigns over --url only")),
    (["validate", "--http-concurrency", "2"], ("--http-concurrency", "applies to campaigns over --url only")),
    (["validate", "--http-sessions", "0", "--url", "{unreachable}"], ("--http-sessions", "expected a positive integer")),
    # train (every flag is a TrainConfig field)
    (["train"], ("--out", "required")),
    (["train", "--out", "{file}"], ("--out", "expected an output folder", "is a file")),
    (["train", "--out", "{under_file}"], ("--out", "expected an output folder", "cannot be created")),
    (["train", "--out", "{empty_dir}", "--resume"], ("empty/checkpoint.pt", "missing, nothing to resume")),
    (["train", "--out", "{empty_dir}", "--preset", "bogus"], ("--preset", "invalid choice: 'bogus'")),
    (["train", "--out", "{empty_dir}", "--teacher", "oracle"], ("--teacher", "invalid choice: 'oracle'")),
    (["train", "--out", "{empty_dir}", "--hidden", "0"], ("--hidden", "expected a positive integer")),
    (["train", "--out", "{empty_dir}", "--num-envs", "-4"], ("--num-envs", "expected a positive integer")),
    (["train", "--out", "{empty_dir}", "--total-steps", "1.5"], ("--total-steps", "expected a positive integer")),
    (["train", "--out", "{empty_dir}", "--seed", "-1"], ("--seed", "expected an integer >= 0")),
    (["train", "--out", "{empty_dir}", "--actor-lr", "nan"], ("--actor-lr", "expected a finite number >= 0, got 'nan'")),
    (["train", "--out", "{empty_dir}", "--actor-lr=-1e-3"], ("--actor-lr", "expected a finite number >= 0")),
    (["train", "--out", "{empty_dir}", "--wall-time", "inf"], ("--wall-time", "expected a finite number > 0")),
    (["train", "--out", "{empty_dir}", "--gamma", "1.5"], ("--gamma", "expected a probability in [0, 1]")),
    (["train", "--out", "{empty_dir}", "--exploration-noise", "-0.1"],
     ("--exploration-noise", "expected a finite number >= 0")),
    (["train", "--out", "{empty_dir}", "--shaping-gamma", "nan"], ("--shaping-gamma", "expected a finite number")),
    (["train", "--out", "{empty_dir}", "--set", "hidden=abc"], ("--set", "expected FIELD=JSON")),
    (["train", "--out", "{empty_dir}", "--set", "hiden=3"], ("--set", "unknown fields ['hiden']")),
    # validate --ray / --dispersion, sweep (refused before Ray starts)
    (["validate", "--ray", "--shard-runs", "0"], ("--shard-runs", "expected a positive integer")),
    (["validate", "--scenario", "montecarlo", "--dispersion", "start=x"], ("--dispersion", "expected start=DEG")),
    (["validate", "--dispersion", "mass=5"], ("--dispersion", "applies to --scenario montecarlo")),
    (["sweep", "--seeds", "1"], ("--out", "required")),
    (["sweep", "--out", "{file}", "--seeds", "1"], ("--out", "expected an output folder", "is a file")),
    (["sweep", "--out", "{empty_dir}", "--seeds", "-1"], ("--seeds", "expected an integer >= 0")),
    (["sweep", "--out", "{empty_dir}", "--seeds", "1", "1"], ("--seeds", "expected distinct seeds")),
    (["sweep", "--out", "{empty_dir}", "--seeds", "1", "--set", "hidden=0"], ("--set", "expected a positive integer")),
    (["sweep", "--out", "{empty_dir}", "--seeds", "1", "--seed", "3"], ("--seed", "the seeds of a sweep are --seeds")),
    # dagger
    (["dagger", "--out", "{empty_dir}"], ("--init", "required")),
    (["dagger", "--init", "{missing}", "--out", "{empty_dir}"], ("--init", "expected an existing folder")),
    (["dagger", "--init", "{empty_dir}", "--out", "{empty_dir}"], ("--init", "expected a run folder with best_actor.pt")),
    (["dagger", "--init", "{corrupt_run}", "--out", "{empty_dir}"], ("--init", "not a readable actor checkpoint")),
    (["dagger", "--init", "{corrupt_run}", "--out", "{file}"], ("--out", "expected an output folder", "is a file")),
    (["dagger", "--init", "{corrupt_run}", "--out", "{empty_dir}", "--label-every", "0"],
     ("--label-every", "expected a positive integer")),
    (["dagger", "--init", "{corrupt_run}", "--out", "{empty_dir}", "--paper-share", "2"],
     ("--paper-share", "expected a probability in [0, 1]")),
    (["dagger", "--init", "{corrupt_run}", "--out", "{empty_dir}", "--barrier-fade", "-1"],
     ("--barrier-fade", "expected a finite number >= 0")),
    # choose
    (["choose"], ("--out", "required")),
    (["choose", "--out", "{file}"], ("--out", "expected an output folder", "is a file")),
    (["choose", "--out", "{empty_dir}", "--label-every", "0"], ("--label-every", "expected a positive integer")),
    (["choose", "--out", "{empty_dir}", "--paper-share", "-0.5"], ("--paper-share", "expected a probability in [0, 1]")),
    (["choose", "--out", "{empty_dir}", "--tau", "nan"], ("--tau", "expected a finite number > 0")),
    (["choose", "--out", "{empty_dir}", "--iterations", "-1"], ("--iterations", "expected an integer >= 0")),
    (["choose", "--out", "{empty_dir}", "--horizon", "0"], ("--horizon", "expected a positive integer")),
    # ranker-data, fit-ranker
    (["ranker-data", "--seed", "1", "--chunks", "1"], ("--out", "required")),
    (["ranker-data", "--out", "{file}", "--seed", "1", "--chunks", "1"], ("--out", "expected an output folder")),
    (["ranker-data", "--out", "{empty_dir}", "--seed", "1", "--chunks", "0"], ("--chunks", "expected a positive integer")),
    (["ranker-data", "--out", "{empty_dir}", "--seed", "-1", "--chunks", "1"], ("--seed", "expected an integer >= 0")),
    (["ranker-data", "--out", "{empty_dir}", "--seed", "1", "--chunks", "1", "--starts", "bogus"],
     ("--starts", "invalid choice: 'bogus'")),
    (["fit-ranker", "--out", "{tmp}/r.onnx"], ("--data", "required")),
    (["fit-ranker", "--data", "{missing}", "--out", "{tmp}/r.onnx"], ("--data", "expected an existing file")),
    (["fit-ranker", "--data", "{corrupt_json}", "--out", "{tmp}/r.onnx"], ("--data", "not an .npz file")),
    (["fit-ranker", "--data", "{corrupt_json}", "--out", "{empty_dir}"], ("--out", "is a folder")),
    (["fit-ranker", "--data", "{corrupt_json}", "--out", "{tmp}/r.onnx", "--epochs", "0"],
     ("--epochs", "expected a positive integer")),
    # export
    (["export"], ("--run", "required")),
    (["export", "--run", "{missing}"], ("--run", "expected an existing folder", "does not exist")),
    (["export", "--run", "{empty_dir}"], ("--run", "expected a run folder with best_actor.pt")),
    (["export", "--run", "{corrupt_run}", "--out", "{tmp}/x.onnx"], ("--run", "not a readable actor checkpoint")),
    (["export", "--run", "{corrupt_run}", "--out", "{under_file}"], ("--out", "expected an output file")),
    (["export", "--run", "{corrupt_run}", "--out", "{empty_dir}"], ("--out", "is a folder")),
    (["export", "--run", "{corrupt_run}", "--evaluation", "{missing}"], ("--evaluation", "expected an existing file")),
    (["export", "--run", "{corrupt_run}", "--evaluation", "{corrupt_json}", "--out", "{tmp}/x.onnx"],
     ("--evaluation", "expected a JSON file")),
    # evaluate
    (["evaluate", "--episodes", "0"], ("--episodes", "expected a positive integer, got '0'")),
    (["evaluate", "--episodes", "-5"], ("--episodes", "expected a positive integer")),
    (["evaluate", "--episodes", "nan"], ("--episodes", "expected a positive integer")),
    (["evaluate", "--seed", "-2"], ("--seed", "expected an integer >= 0")),
    (["evaluate", "--plan-seeds", "2.5"], ("--plan-seeds", "expected an integer >= 0")),
    (["evaluate", "--plan-via-spread", "-1"], ("--plan-via-spread", "expected a finite number > 0")),
    (["evaluate", "--plan-max-base-turn", "200"], ("--plan-max-base-turn", "expected an angle in (0, 180] degrees")),
    (["evaluate", "--max-steps", "0"], ("--max-steps", "expected a positive integer")),
    (["evaluate", "--json", "{under_file}"], ("--json", "expected an output file")),
    (["evaluate", "--json", "{empty_dir}"], ("--json", "is a folder")),
    (["models", "{missing}"], ("MODEL", "missing.onnx", "not found")),
    (["models", "{corrupt_onnx}"], ("MODEL", "not a loadable ONNX model")),
    (["models", "{empty_dir}"], ("MODEL", "not a file")),
    (["models", "--bogus"], ("--bogus", "unrecognized arguments")),
    (["evaluate", "--episodes", "1", "--model", "{missing}"], ("--model", "not found")),
    (["evaluate", "--episodes", "1", "--model", "{corrupt_onnx}"], ("--model", "not a loadable ONNX model")),
    (["evaluate", "--episodes", "1", "--model", "{empty_dir}"], ("--model", "not a file")),
    # plots
    (["plots", "{empty_dir}"], ("--out", "required")),
    (["plots", "{missing}", "--out", "{tmp}/plots"], ("runs", "expected an existing folder")),
    (["plots", "{file}", "--out", "{tmp}/plots"], ("runs", "expected an existing folder", "is not a folder")),
    (["plots", "{empty_dir}", "--out", "{tmp}/plots"], ("runs", "expected run folders", "no config.json")),
    (["plots", "{bad_config_run}", "--out", "{tmp}/plots"], ("runs", "is not the config.json of a run")),
    (["plots", "{empty_dir}", "--out", "{under_file}"], ("--out", "expected an output folder")),
    # serve
    (["serve", "--port", "99999"], ("--port", "expected a TCP port in 1..65535, got '99999'")),
    (["serve", "--port", "0"], ("--port", "expected a TCP port in 1..65535")),
    (["serve", "--port", "-1"], ("--port", "expected a TCP port in 1..65535")),
    (["serve", "--port", "http"], ("--port", "expected a TCP port in 1..65535")),
    (["serve", "--log-level", "loud", "--model", "{model}"], ("--log-level", "pattern", "'loud'")),
    (["serve", "--forwarded-allow-ips", "10.0.0.5,proxy.local", "--model", "{model}"],
     ("--forwarded-allow-ips", "addresses or networks", "not one: proxy.local")),
    (["serve", "--model", "{missing}", "--port", "{free}"], ("--model", "missing.onnx", "not found")),
    (["serve", "--model", "{corrupt_onnx}", "--port", "{free}"], ("--model", "corrupt.onnx", "not a loadable")),
    (["serve", "--model", "{empty_dir}", "--port", "{free}"], ("--model", "not a file")),
    (["serve", "--model", "{model}", "--port", "{busy}"], ("--port", "cannot listen", "127.0.0.1:")),
    (["serve", "--model", "{model}", "--host", "no-such-host.invalid", "--allow-insecure-bind", "--port", "{free}"],
     ("--host", "cannot resolve")),
    # urdf
    (["urdf", "--qdot-max", "0"], ("--qdot-max", "expected a finite number > 0")),
    (["urdf", "--qdot-max", "-0.1"], ("--qdot-max", "expected a finite number > 0")),
    (["urdf", "--qdot-max", "nan"], ("--qdot-max", "expected a finite number > 0, got 'nan'")),
    (["urdf", "--qdot-max", "inf"], ("--qdot-max", "expected a finite number > 0")),
    (["urdf", "--out", "{under_file}"], ("--out", "expected an output file", "is a file, not a folder")),
    # mjcf, view
    (["mjcf", "--qdot-max", "0"], ("--qdot-max", "expected a finite number > 0")),
    (["mjcf", "--out", "{under_file}"], ("--out", "expected an output file", "is a file, not a folder")),
    (["view", "{corrupt_json}"], ("--run", "required")),
    (["view", "{missing}", "--run", "fig13"], ("report", "expected an existing file")),
    (["view", "{corrupt_json}", "--run", "fig13"], ("corrupt.json", "is not JSON", "expected a report")),
    (["view", "{corrupt_json}", "--run", "fig13", "--stride", "0"], ("--stride", "expected a positive integer")),
    (["view", "{corrupt_json}", "--run", "fig13", "--out", "{under_file}"], ("--out", "expected an output file")),
    (["urdf", "--out", "{empty_dir}"], ("--out", "expected an output file", "is a folder")),
    # fmu build
    (["fmu", "bogus"], ("ACTION", "invalid choice: 'bogus'")),
    (["fmu", "build", "--out", "{under_file}"], ("--out", "expected an output folder")),
    (["fmu", "build", "--out", "{file}/x.fmu"], ("--out", "expected an output file")),
]


@pytest.fixture(scope="module")
def not_a_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A plain static-file HTTP server on loopback: some other server where the user thought ffsm was."""
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args: object) -> None:  # not on the stderr under test
            pass

    handler = functools.partial(Quiet, directory=str(tmp_path_factory.mktemp("static")))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    thread.join(10)


@pytest.fixture(scope="module")
def token_service(paths: Paths) -> Iterator[str]:
    """The real ffsm service (uvicorn) with an API token: ready, but every session request is 401."""
    pytest.importorskip("uvicorn", reason="the serve extra is not installed")
    from service.app import create_app
    from service.settings import ServiceSettings
    from tests.service.conftest import TOKEN, LiveServer

    with LiveServer(create_app(ServiceSettings(model_path=paths.model, api_token=TOKEN))) as srv:
        yield srv.url


@pytest.fixture()
def busy_port() -> Iterator[int]:
    """A loopback port with a listening socket on it."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield int(s.getsockname()[1])


@pytest.mark.parametrize(("argv", "names"), CASES, ids=[" ".join(a) or "(none)" for a, _ in CASES])
def test_wrong_values_are_one_line_and_status_2(argv: list[str], names: tuple[str, ...], paths: Paths,
                                                request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    for key in [k for k in os.environ if k.startswith("FFSM_")]:
        monkeypatch.delenv(key)
    monkeypatch.chdir(paths.tmp)  # default outputs (robot.urdf, runs/demo) go to a scratch folder
    extra = {"free": str(free_port())}
    joined = " ".join(argv)
    for fixture in ("not_a_service", "token_service"):
        if "{" + fixture + "}" in joined:
            extra[fixture] = request.getfixturevalue(fixture)
    if "{busy}" in joined:
        extra["busy"] = str(request.getfixturevalue("busy_port"))
    status, err = run_in_process(_format(argv, paths, **extra), capsys)
    check_refused(status, err, argv, names)


def test_a_bad_setting_from_the_environment_is_one_line(paths: Paths, monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("FFSM_PORT", "99999")
    status, err = run_in_process(["serve", "--model", str(paths.model)], capsys)
    check_refused(status, err, ["serve"], ("FFSM_PORT", "less than or equal to 65535", "99999"))


@pytest.mark.parametrize(("env", "names"), [
    ({"FFSM_ATTITUDE_INERTIA_STD": "0.1"}, ("FFSM_ATTITUDE_INERTIA_STD", "how the offset is learnt from the attitude",
                                            "ffsm_attitude_offset=1", "'0.1'")),
    ({"FFSM_ATTITUDE_OFFSET": "1", "FFSM_ATTITUDE_INERTIA_STD": "1"}, ("FFSM_ATTITUDE_INERTIA_STD", "less than 1")),
    ({"FFSM_ATTITUDE_OFFSET_LIMIT_DEG": "3"}, ("FFSM_ATTITUDE_OFFSET_LIMIT_DEG", "ffsm_attitude_offset=1", "'3'")),
    ({"FFSM_ATTITUDE_OFFSET": "1", "FFSM_ATTITUDE_OFFSET_LIMIT_DEG": "inf"}, ("FFSM_ATTITUDE_OFFSET_LIMIT_DEG",
                                                                            "finite number")),
    ({"FFSM_ATTITUDE_OFFSET": "1", "FFSM_ATTITUDE_OFFSET_LIMIT_DEG": "0"}, ("FFSM_ATTITUDE_OFFSET_LIMIT_DEG",
                                                                          "greater than 0")),
])
def test_the_attitude_settings_need_the_attitude_offset_and_sound_values(
        env: dict[str, str], names: tuple[str, ...], paths: Paths, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    status, err = run_in_process(["serve", "--model", str(paths.model)], capsys)
    check_refused(status, err, ["serve"], names)


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="needs Linux sysfs")
def test_an_output_refused_by_the_system_while_writing(capsys: pytest.CaptureFixture[str]) -> None:
    """sysfs refuses to create a file even for root; whether the check or the write finds it, one line."""
    status, err = run_in_process(["urdf", "--out", "/sys/ffsm-test.urdf"], capsys)
    check_refused(status, err, ["urdf"], ("--out", "/sys/ffsm-test.urdf"))


@pytest.mark.parametrize("bug", [KeyError("potential"), RuntimeError("broken invariant"),
                                 OSError(5, "not about a file the user named")])
def test_a_bug_is_not_dressed_as_a_user_error(bug: Exception, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """Only the user's faults become one line: anything else still raises (and so prints its traceback)."""
    import plant.urdf

    def broken(*args: object, **kwargs: object) -> None:
        raise bug

    monkeypatch.setattr(plant.urdf, "write_urdf", broken)
    with pytest.raises(type(bug), match=str(bug.args[-1])):
        main(["urdf", "--out", str(tmp_path / "robot.urdf")])


def test_every_subcommand_has_cases() -> None:
    from ffsm.cli import build_parser

    commands = set(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]
    covered = {a[0] for a, _ in CASES if a}
    assert commands <= covered, f"no error cases for {sorted(commands - covered)}"
    assert any(a[:2] == ["fmu", "build"] for a, _ in CASES)


# The same refusals end to end: a real process, its exit status and its stderr.
PROCESS_CASES = [
    (["evaluate", "--episodes", "0"], ("ffsm evaluate: error: argument --episodes", "expected a positive integer")),
    (["validate", "--scenario", "paper", "--url", "{unreachable}"],
     ("ffsm validate: error: --url", "expected a running ffsm service")),
    (["serve", "--port", "99999"], ("ffsm serve: error: argument --port", "expected a TCP port in 1..65535")),
    (["export", "--run", "{corrupt_run}", "--out", "{tmp}/x.onnx"], ("ffsm export: error: --run", "not a readable")),
    (["urdf", "--out", "{under_file}"], ("ffsm urdf: error: argument --out", "expected an output file")),
    (["fmu", "build", "--out", "{under_file}"], ("ffsm fmu build: error: argument --out", "expected an output folder")),
]


@pytest.mark.parametrize(("argv", "names"), PROCESS_CASES, ids=[" ".join(a) for a, _ in PROCESS_CASES])
def test_as_a_process(argv: list[str], names: tuple[str, ...], paths: Paths) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FFSM_")}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    out = subprocess.run([sys.executable, "-m", "ffsm", *_format(argv, paths)], capture_output=True, text=True,
                         timeout=120, cwd=paths.tmp, env=env)
    check_refused(out.returncode, out.stderr, argv, names)
