"""``ffsm train``'s flags come from TrainConfig's fields; the older spellings keep working."""

import argparse
from dataclasses import fields, replace

import pytest

from training.cli import config_overrides, register
from training.config import FAST, PAPER, TrainConfig, field_docs, preset


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ffsm")
    register(parser.add_subparsers(dest="command"))
    return parser


def _parse(*argv: str):
    return _parser().parse_args(["train", "--out", "run", *argv])


def _config(*argv: str) -> TrainConfig:
    args = _parse(*argv)
    return preset(args.preset, **config_overrides(args))


def test_every_field_has_a_docstring_and_a_flag_with_it_as_help():
    docs = field_docs(TrainConfig)
    names = [f.name for f in fields(TrainConfig)]
    assert sorted(docs) == sorted(names)
    assert all(docs[n].strip() for n in names)
    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    by_dest = {a.dest: a for a in sub.choices["train"]._actions}
    for name in names:
        if name == "preset":
            assert by_dest["preset"].choices == sorted(["fast", "paper", "residual", "residual-limits"])
            continue
        assert f"--{name.replace('_', '-')}" in by_dest[name].option_strings
        assert by_dest[name].help.replace("%%", "%") == docs[name]


def test_no_flags_leave_the_preset_as_it_is():
    assert _config() == FAST
    assert _config("--preset", "paper") == PAPER


def test_generated_flags_parse_to_the_field_types():
    cfg = _config("--preset", "paper", "--hidden", "16", "--actor-lr", "0.002", "--teacher", "dls",
                  "--twin-critics", "--no-critic-layer-norm", "--shaping-gamma", "0.99", "--reward", "potential")
    assert cfg == replace(PAPER, hidden=16, actor_lr=0.002, teacher="dls", twin_critics=True,
                          critic_layer_norm=False, shaping_gamma=0.99, reward="potential")
    assert _config("--shaping-gamma", "none").shaping_gamma is None


def test_the_older_flags_keep_working():
    cfg = _config("--preset", "paper", "--seed", "3", "--wall-time", "12.5", "--total-steps", "300",
                  "--set", "learning_starts=100", "--set", "hidden=16")
    assert cfg == replace(PAPER, seed=3, wall_time_s=12.5, total_steps=300, learning_starts=100, hidden=16)
    assert _config("--wall-time-s", "7").wall_time_s == 7.0
    args = _parse("--resume", "--no-progress")
    assert args.resume and args.no_progress and args.out == "run"


@pytest.mark.parametrize(("argv", "message"), [
    (["--preset", "bogus"], "invalid choice: 'bogus'"),
    (["--teacher", "oracle"], "invalid choice: 'oracle'"),
    (["--hidden", "1.5"], "argument --hidden: expected a positive integer, got '1.5'"),
])
def test_bad_flags_are_refused_by_the_parser(capsys, argv, message):
    with pytest.raises(SystemExit, match="2"):
        _parse(*argv)
    assert message in capsys.readouterr().err


def test_set_refuses_unknown_fields_and_bad_syntax():
    with pytest.raises(ValueError, match=r"unknown fields \['hiden'\]"):
        _config("--set", "hiden=3")
    with pytest.raises(ValueError, match="expected FIELD=JSON"):
        _config("--set", "hidden")


def test_config_refuses_a_value_outside_the_choices():
    with pytest.raises(ValueError, match=r"warmup_policy: expected one of \['teacher', 'random'\], got 'oracle'"):
        preset("fast", warmup_policy="oracle")
