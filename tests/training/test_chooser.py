"""The choosing policy: its input block is the candidates' own commands, its output is a convex
combination of them (so it keeps to the rate box, the joint range and the barrier as they do), the
fit learns which candidate the scores prefer, the run resumes, and its ONNX file runs in the
runtime exactly as the torch chooser does."""

import json
import re
import subprocess
import sys
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

from plant import model_format as mf
from plant.barrier import SafeRates
from plant.batch import EnvConfig, ManipulatorBatch
from plant.controllers import candidate_settings, dls_limits_rates
from plant.dynamics import kinematics
from plant.observation import OBS_DIM, ObservationParams, observation_slices, unpack_observation, with_candidates
from plant.params import DEFAULT_PARAMS
from runtime.policy import Policy, PolicyLoadError
from training.chooser import (
    ChooserConfig,
    chooser_from,
    chooser_policy,
    fit,
    load_chooser,
    make_chooser,
    run_chooser,
    score,
    soft_targets,
)
from training.export import export_actor, export_run
from validation.baselines import DlsLookahead

torch.set_num_threads(1)
S = observation_slices()
CONFIG = ChooserConfig()
PARAMS = CONFIG.observation_params()


def _obs(n: int, seed: int = 3, start_set: str = "mixed") -> np.ndarray:
    env = ManipulatorBatch(n, replace(CONFIG.env_config(), start_set=start_set), seed=seed)
    return env.reset()


def _trained(weight: float = 0.5, seed: int = 0):
    """A chooser with random weights (std ``weight``) and its normaliser fitted to some observations."""
    chooser = make_chooser(CONFIG)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in chooser.net.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * weight)
        chooser.normalizer.fit(torch.as_tensor(_obs(64, seed=9), dtype=torch.float32))
    return chooser.eval()


def test_candidate_block_is_each_settings_dls_limits_command_and_the_first_is_the_feature():
    assert PARAMS.candidates == candidate_settings(PARAMS.limits) and PARAMS.candidates[0] == PARAMS.limits
    assert PARAMS.input_dim == OBS_DIM + 7 * 9 and PARAMS.input_layout[-1] == ("candidate_rates", 63, "rad/s")
    obs = _obs(12)
    x = with_candidates(obs, PARAMS)
    np.testing.assert_array_equal(x[:, :OBS_DIM], obs)
    u = x[:, OBS_DIM:].reshape(12, 9, 7)
    np.testing.assert_allclose(u[:, 0], obs[:, S["dls_rates"]], atol=1e-12)
    parts = unpack_observation(obs)
    kin = kinematics(parts.state, DEFAULT_PARAMS)
    for k, c in enumerate(PARAMS.candidates):
        np.testing.assert_allclose(u[:, k], dls_limits_rates(kin, parts.state.joint_angles, parts.target_position,
                                                              parts.target_direction, c), atol=1e-12)
    assert np.ptp(u, axis=1).max() > 1e-3  # the settings do differ
    np.testing.assert_array_equal(with_candidates(obs, replace(PARAMS, candidates=())), obs)


def test_observation_params_with_candidates_round_trip_and_name_a_bad_candidate():
    assert ObservationParams.from_json(json.loads(json.dumps(PARAMS.to_json()))) == PARAMS
    bad = PARAMS.to_json()
    del bad["candidates"][3]["barrier_gain"]
    bad["candidates"][5]["dls"]["speed"] = 1.0
    with pytest.raises(ValueError, match=r"candidates\[3\]\.barrier_gain.*candidates\[5\]\.dls\.speed"):
        ObservationParams.from_json(bad)
    bad = PARAMS.to_json()
    bad["candidates"][1]["dls"]["damping"] = "high"
    with pytest.raises(ValueError, match=r"candidates\[1\]\.dls\.damping.*must be a number"):
        ObservationParams.from_json(bad)
    with pytest.raises(ValueError, match=r"candidates\[0\]\.dls\.position_gain"):
        replace(PARAMS, candidates=(replace(PARAMS.limits, dls=replace(PARAMS.limits.dls, position_gain=0.0)),))


def test_chooser_output_is_a_convex_combination_that_keeps_to_the_candidates_constraints():
    chooser = _trained(weight=0.8)
    obs = np.concatenate([_obs(64, seed=s, start_set=k) for s, k in ((1, "near-collision"), (2, "beyond"))])
    x = with_candidates(obs, PARAMS)
    with torch.no_grad():
        out = chooser(torch.as_tensor(x, dtype=torch.float32)).numpy().astype(float)
        w = chooser.weights(torch.as_tensor(x, dtype=torch.float32)).numpy()
    u = x[:, OBS_DIM:].reshape(-1, 9, 7)
    assert w.max(axis=1).min() < 0.99 and w.max() > 0.5  # mixed weights, not one candidate everywhere
    assert np.all(out >= u.min(axis=1) - 1e-6) and np.all(out <= u.max(axis=1) + 1e-6)
    # the rate box and the joint range: each candidate is inside, so the combination is
    c = PARAMS.limits
    lower, upper = DEFAULT_PARAMS.joint_limits
    safe = SafeRates.of(c.dls.qdot_max, c.barrier, lower + c.joint_margin, upper - c.joint_margin)
    lo, hi = safe.bounds(unpack_observation(obs).state.joint_angles)
    assert np.all(u >= lo[:, None] - 1e-9) and np.all(u <= hi[:, None] + 1e-9)
    assert np.all(out >= lo - 1e-6) and np.all(out <= hi + 1e-6)


def test_soft_targets_favour_the_soonest_and_give_a_colliding_candidate_nothing():
    s = np.array([[100.0, 130.0, np.inf, 100.0], [601.0, 700.0, 650.0, np.inf]])
    p = soft_targets(s, tau=30.0)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    assert p[0, 0] == p[0, 3] and p[0, 1] == pytest.approx(p[0, 0] * np.exp(-1.0)) and p[0, 2] == 0.0
    assert p[1].argmax() == 0 and p[1, 3] == 0.0


def test_fit_learns_which_candidate_the_scores_prefer():
    """Scores that make candidate 3 soonest where joint 2 is positive and candidate 6 elsewhere: the
    fitted chooser follows them on held-out observations."""
    obs = np.concatenate([_obs(256, seed=s) for s in (11, 12, 13)])
    good = np.where(obs[:, S["joint_angles"]][:, 0] > 0, 3, 6)
    scores = np.full((len(obs), 9), 400.0)
    scores[np.arange(len(obs)), good] = 100.0
    scores[:, 8] = np.inf
    cfg = replace(CONFIG, fit_steps=600)
    chooser = make_chooser(cfg)
    fit(chooser, obs[:640].astype(np.float32), scores[:640], cfg, np.random.default_rng(0))
    with torch.no_grad():
        logits = chooser.logits(torch.as_tensor(with_candidates(obs[640:], PARAMS), dtype=torch.float32)).numpy()
    assert (logits.argmax(axis=1) == good[640:]).mean() > 0.9


def test_scores_are_dls_lookaheads_and_the_run_resumes_and_exports_to_the_runtime(tmp_path):
    cfg = ChooserConfig(iterations=1, episodes=3, max_steps=40, label_every=20, fit_steps=20, workers=1)
    out = tmp_path / "choose"
    log = run_chooser(out, replace(cfg, iterations=0), progress=False)
    assert [e["iteration"] for e in log["iterations"]] == [0] and log["iterations"][0]["labels"] == 3 * 2
    data = np.load(out / "chooser-data.npz")
    parts = unpack_observation(data["obs"].astype(float))
    np.testing.assert_allclose(data["scores"], DlsLookahead().scores(parts.state, parts.target_position,
                                                                      parts.target_direction), rtol=1e-5)  # obs kept as float32
    log = run_chooser(out, cfg, resume=True, progress=False)
    assert [e["iteration"] for e in log["iterations"]] == [0, 1]
    assert log["iterations"][1]["data"] == 6 + log["iterations"][1]["labels"]
    assert json.loads((out / "chooser.json").read_text()) == log and (out / "chooser-iter0.pt").exists()
    chooser, loaded = load_chooser(out)
    assert loaded == cfg
    path = export_run(out, tmp_path / "c.onnx")
    policy = Policy(path)
    assert policy.input_dim == PARAMS.input_dim and policy.observation_params == PARAMS
    assert policy.observation_layout[-1] == ("candidate_rates", 63, "rad/s")
    obs = _obs(16, seed=5)
    want = chooser_policy(chooser)(obs)
    np.testing.assert_allclose(policy.infer(obs), want, atol=1e-6)
    np.testing.assert_allclose(policy.infer(obs[3]), want[3], atol=1e-6)  # one observation, its IO binding


def test_scores_look_ahead_by_the_runs_horizon_in_any_number_of_processes():
    """``--horizon`` sets the look-ahead of the labels: a candidate that has not succeeded by it is scored
    past it, by its closeness there; in one process or two the scores are the same look-ahead's."""
    obs = _obs(6, seed=8)
    parts = unpack_observation(obs)
    short = DlsLookahead(horizon_steps=25).scores(parts.state, parts.target_position, parts.target_direction)
    for workers in (1, 2):
        np.testing.assert_allclose(score(obs, workers, horizon=25), short, rtol=1e-12)
    assert np.all(short[np.isfinite(short)] > 26)  # none reaches the target in 0.75 s: all scored by closeness
    assert ChooserConfig().horizon == DlsLookahead().horizon_steps
    with pytest.raises(ValueError, match="horizon"):
        ChooserConfig(horizon=0)


def test_runtime_refuses_a_chooser_whose_input_does_not_match_its_candidates(tmp_path):
    import onnx

    path = export_actor(_trained(), tmp_path / "c.onnx", CONFIG, CONFIG.env_config())
    model = onnx.load(str(path))
    fewer = replace(PARAMS, candidates=PARAMS.candidates[:4])
    mf.set_metadata(model, {mf.KEY_OBSERVATION_PARAMS: json.dumps(fewer.to_json()),
                            mf.KEY_OBSERVATION_LAYOUT: mf.layout_json(fewer)})
    onnx.save(model, str(tmp_path / "fewer.onnx"))
    with pytest.raises(PolicyLoadError, match=re.escape(f"must have shape (batch, {fewer.input_dim})")):
        Policy(tmp_path / "fewer.onnx")
    mf.set_metadata(model, {mf.KEY_OBSERVATION_PARAMS: json.dumps(PARAMS.to_json()),
                            mf.KEY_OBSERVATION_LAYOUT: mf.layout_json()})
    onnx.save(model, str(tmp_path / "layout.onnx"))
    with pytest.raises(PolicyLoadError, match="observation layout differs.*model has 18 blocks, runtime 19"):
        Policy(tmp_path / "layout.onnx")


def test_chooser_with_all_weight_on_the_base_setting_is_dls_limits():
    """A chooser that puts all weight on the base setting is dls-limits, command for command."""
    chooser = make_chooser(CONFIG)
    with torch.no_grad():
        last = chooser.net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([40.0] + [0.0] * 8))
    obs = _obs(8, seed=4)
    np.testing.assert_allclose(chooser_policy(chooser)(obs), obs[:, S["dls_rates"]], atol=1e-6)


def _near_target(n: int, seed: int, offset_m: float) -> np.ndarray:
    """Observations of random starts whose target is the start's own tip pose moved ``offset_m`` along x."""
    env = ManipulatorBatch(n, replace(CONFIG.env_config(), target_sampling="fixed"), seed=seed)
    obs = env.reset()
    tip = obs[:, S["target_position"]] - obs[:, S["target_minus_ee"]]
    return env.reset(joint_angles=unpack_observation(obs).state.joint_angles,
                     target_position=tip + [offset_m, 0.0, 0.0], target_direction=obs[:, S["ee_direction"]])


def test_the_choice_hands_over_to_dls_limits_inside_the_success_zone_in_torch_and_onnx(tmp_path):
    """With the fade (the default), inside the success zone the weights move quadratically onto the
    first setting, dls-limits itself: at the target the chooser is dls-limits, so it converges where
    dls-limits does; outside the zone it is the plain softmax chooser."""
    chooser = _trained(weight=0.8)
    plain = make_chooser(replace(CONFIG, fade=False))
    plain.load_state_dict(chooser.state_dict())
    plain.eval()
    ok = CONFIG.env_config().success
    for offset, g in ((0.0, 0.0), (0.5 * ok.distance, 0.25), (2.0 * ok.distance, 1.0)):
        obs = _near_target(32, seed=11, offset_m=offset)
        np.testing.assert_allclose(obs[:, S["d_et"]][:, 0], offset, atol=1e-9)
        np.testing.assert_allclose(obs[:, S["a_et"]][:, 0], 0.0, atol=1e-6)
        faded, soft = chooser_policy(chooser)(obs), chooser_policy(plain)(obs)
        np.testing.assert_allclose(faded, g * soft + (1 - g) * obs[:, S["dls_rates"]], atol=1e-5)
        assert g == 1.0 or np.abs(soft - obs[:, S["dls_rates"]]).max() > 1e-3  # the fade changed something
    policy = Policy(export_actor(chooser, tmp_path / "c.onnx", CONFIG))
    obs = _near_target(8, seed=12, offset_m=0.3 * ok.distance)
    np.testing.assert_allclose(policy.infer(obs), chooser_policy(chooser)(obs), atol=1e-6)


def test_a_run_saved_before_the_fade_loads_without_it():
    saved = {k: v for k, v in asdict(CONFIG).items() if k != "fade"}
    chooser, config = chooser_from({"chooser": saved, "actor": _trained().state_dict()})
    assert config.fade is False and chooser.fade is None
    assert make_chooser(CONFIG).fade == (CONFIG.env_config().success.distance, CONFIG.env_config().success.angle)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("iterations", -1, "an integer >= 0"), ("label_every", 0, "an integer >= 1"), ("tau", 0.0, "> 0"),
    ("paper_share", 1.5, "in [0, 1]"), ("workers", True, "an integer"), ("fade", 1, "a bool")])
def test_config_names_the_field_and_its_range(field, value, expected):
    with pytest.raises(ValueError, match=rf"^{field}: expected .*{re.escape(expected)}"):
        ChooserConfig(**{field: value})


def test_cli_names_what_is_wrong_and_refuses_a_chooser_as_a_dagger_init(tmp_path):
    def ffsm(*a):
        return subprocess.run([sys.executable, "-m", "ffsm", *a], capture_output=True, text=True)

    r = ffsm("choose", "--out", str(tmp_path / "o"), "--tau", "0")
    assert r.returncode == 2 and "--tau" in r.stderr and "Traceback" not in r.stderr
    r = ffsm("choose", "--out", str(tmp_path / "o"), "--episodes", "0")
    assert r.returncode == 2 and "--episodes" in r.stderr
    r = ffsm("choose", "--out", str(tmp_path / "nf"), "--no-fade", "--iterations", "0", "--episodes", "2",
             "--max-steps", "10", "--label-every", "10", "--fit-steps", "2", "--horizon", "5", "--workers", "1",
             "--no-progress")
    assert r.returncode == 0, r.stderr
    assert load_chooser(tmp_path / "nf")[0].fade is None  # --no-fade reaches the run's chooser
    run = tmp_path / "run"
    run.mkdir()
    torch.save({"chooser": asdict(CONFIG), "actor": _trained().state_dict(), "log": {}}, run / "best_actor.pt")
    r = ffsm("dagger", "--init", str(run), "--out", str(tmp_path / "d"))
    assert r.returncode == 2 and "a chooser" in r.stderr and "Traceback" not in r.stderr
    r = ffsm("export", "--run", str(run), "--out", str(tmp_path / "c.onnx"))
    assert r.returncode == 0, r.stderr
    assert Policy(tmp_path / "c.onnx").observation_params == PARAMS
    assert EnvConfig().observation_params.candidates == ()
