"""The evaluator: its result record, the paper's starts from the plant's one table, and
``ffsm evaluate`` through ``runtime.Policy``."""

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from plant import model_format as mf
from plant.batch import EnvConfig
from plant.dynamics import PlantState, step
from plant.kinematics import attitude_change
from plant.observation import OBS_DIM
from plant.params import PAPER_STARTS
from runtime import Policy
from training.config import preset
from training.evaluate import paper_configurations, run_episodes
from training.evaluate_cli import env_of, evaluate_model
from training.export import export_actor
from training.networks import Actor

SHIPPED = Path(__file__).resolve().parents[2] / "models" / "policy.onnx"

torch.set_num_threads(1)


def _still(obs: np.ndarray) -> np.ndarray:
    return np.zeros((len(obs), 7))


def test_run_episodes_refuses_no_starts():
    with pytest.raises(ValueError, match=r"starts: expected one or more start configurations \(N >= 1, 7\), got shape \(0, 7\)"):
        run_episodes(_still, np.zeros((0, 7)), EnvConfig(), max_steps=5)


def test_run_episodes_counts_each_outcome_once():
    starts = np.array(list(PAPER_STARTS.values())[:3])
    res = run_episodes(_still, starts, EnvConfig(), max_steps=5)
    assert res.episodes == 3 and res.timeout_rate == 1.0 and res.success_rate == res.collision_rate == 0.0
    assert res.median_time_to_success_s is None
    assert [r["steps"] for r in res.records] == [5, 5, 5]
    assert res.records[0]["time_s"] == pytest.approx(5 * EnvConfig().dt)
    assert res.wall_s > 0
    assert set(res.summary()) == {"episodes", "success_rate", "collision_rate", "timeout_rate",
                                  "median_time_to_success_s", "mean_final_d_et", "median_base_attitude_change_deg",
                                  "max_peak_base_attitude_change_deg"}
    assert res.max_peak_base_attitude_change_deg == 0.0  # the arms never moved


def test_the_base_turn_of_a_record_is_the_plants_at_the_end_and_on_the_way():
    """Joint 3 out for 20 steps and back for 20: the base turns out and back (zero momentum), so the
    record's end-to-end turn is about zero and its peak the plant's turn after the first 20 steps."""
    calls = []

    def out_and_back(obs: np.ndarray) -> np.ndarray:
        rates = np.zeros((len(obs), 7), np.float32)
        rates[:, 1] = 0.1 if len(calls) < 20 else -0.1
        calls.append(1)
        return rates

    start = np.array([PAPER_STARTS["sec4.4"]])
    rec = run_episodes(out_and_back, start, EnvConfig(), max_steps=40).records[0]
    state = PlantState.at_rest(start, EnvConfig().base_position)
    for _ in range(20):
        state = step(state, np.array([[0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0]], np.float32), EnvConfig().dt)[0]
    far = float(np.rad2deg(attitude_change(np.array([1.0, 0.0, 0.0, 0.0]), state.base_quaternion_wxyz[0])))
    assert far > 0.1 and rec["peak_base_attitude_change_deg"] == pytest.approx(far, rel=1e-6)
    assert rec["base_attitude_change_deg"] < 0.02 * far


def test_paper_configurations_are_the_plants_table_in_its_order():
    out = paper_configurations(_still, EnvConfig(), max_steps=2)
    assert list(out) == list(PAPER_STARTS) == ["table3-test1", "table3-test2", "sec4.4", "fig13"]
    for name, rec in out.items():
        np.testing.assert_array_equal(rec["start"], PAPER_STARTS[name])


def test_export_refuses_an_actor_scaled_to_another_limit(tmp_path):
    actor = Actor(OBS_DIM, 7, 16, 0.15, 10.0)
    with pytest.raises(ValueError, match=r"action limit 0.15.* differs from the env's qdot_max 0.05"):
        export_actor(actor, tmp_path / "p.onnx", preset("fast", qdot_max=0.05))


def test_ffsm_evaluate_runs_the_model_at_its_own_limit(tmp_path, capsys):
    torch.manual_seed(0)
    actor = Actor(OBS_DIM, 7, 16, 0.05, 10.0)
    model = export_actor(actor, tmp_path / "p.onnx", preset("fast", qdot_max=0.05))
    out = tmp_path / "eval.json"
    assert evaluate_model(str(model), episodes=3, seed=5, json_path=str(out), max_steps=20, paper_max_steps=30) == 0
    table = capsys.readouterr().out
    assert "random starts" in table and "table3-test1" in table
    rec = json.loads(out.read_text())
    assert rec["episodes"] == 3 and rec["max_steps"] == 20 and rec["wall_s"] > 0
    assert list(rec["paper_configurations"]) == list(PAPER_STARTS)
    assert all(r["steps"] <= 30 for r in rec["paper_configurations"].values())
    assert len(rec["records"]) == 3 and all(r["steps"] <= 20 for r in rec["records"])


def test_ffsm_evaluate_refuses_a_missing_model(tmp_path):
    with pytest.raises(ValueError, match="not found"):
        evaluate_model(str(tmp_path / "absent.onnx"), episodes=1, seed=0, json_path=None)


def test_the_shipped_model_is_evaluated_on_the_default_env():
    assert env_of(Policy(SHIPPED)) == EnvConfig(dls_feature="dls-limits")  # the residual's feature is its teacher


def test_evaluation_refuses_a_model_whose_observation_the_env_cannot_build(tmp_path):
    path = export_actor(Actor(OBS_DIM, 7, 16, 0.15, 10.0), tmp_path / "p.onnx", preset("fast"))
    proto = onnx.load(str(path))
    params = json.loads({p.key: p.value for p in proto.metadata_props}[mf.KEY_OBSERVATION_PARAMS])
    params["dls"]["position_gain"] = 2.0
    mf.set_metadata(proto, {mf.KEY_OBSERVATION_PARAMS: json.dumps(params)})
    onnx.save_model(proto, str(path))
    with pytest.raises(ValueError, match="the env cannot build the observation of .*'position_gain': 2.0"):
        env_of(Policy(path))


def test_ffsm_evaluate_runs_a_classical_controller_raw_on_a_start_set(tmp_path, capsys):
    from plant.collision import min_link_distance
    from plant.kinematics import arm_pose_B

    out = tmp_path / "eval.json"
    assert evaluate_model(None, episodes=4, seed=3, json_path=str(out), max_steps=20, paper_max_steps=20,
                          starts="near-collision", controller="dls-limits") == 0
    assert "the classical controller dls-limits" in capsys.readouterr().out
    rec = json.loads(out.read_text())
    assert rec["controller"] == "dls-limits" and rec["starts"] == "near-collision" and "model" not in rec
    d, _ = min_link_distance(arm_pose_B(np.array([r["start"] for r in rec["records"]])).joint_positions)
    assert np.all((d > 0.2) & (d < 0.26))
    with pytest.raises(ValueError, match=r"controller: expected 'policy' or one of \['gjm-dls', 'dls-limits', "
                                         r"'dls-barrier', 'dls-lookahead', 'dls-lookahead-long', 'dls-plan'\], "
                                         r"got 'oracle'"):
        evaluate_model(None, episodes=1, seed=0, json_path=None, controller="oracle")
