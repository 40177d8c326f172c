"""Dispersed Monte Carlo: the draws stay in their stated ranges, come from one seed, leave each other
alone; the per-run plant is the batched plant's arithmetic with each run's base."""

from __future__ import annotations

import numpy as np
import pytest

from plant.collision import min_link_distance
from plant.domain import DEFAULT_DOMAIN
from plant.kinematics import angle_between, arm_pose_B
from plant.params import DEFAULT_PARAMS, PAPER_STARTS, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION, RobotParams
from runtime import Policy, RuntimeConfig, TargetDomain
from validation.campaign import CampaignOptions, run_campaign
from validation.dispersion import Dispersion, draw_runs, parse_dispersion
from validation.plants import NumpyPlant, PerRunParamsPlant
from validation.scenarios import make_scenario

NOMINAL = np.asarray(PAPER_STARTS["sec4.4"])
P0, D0 = np.asarray(PAPER_TARGET_POSITION), np.asarray(PAPER_TARGET_DIRECTION)


def _draw(d: Dispersion, n: int = 400, seed: int = 4):
    return draw_runs(d, n, seed, NOMINAL, P0, D0)


def test_every_draw_stays_in_its_stated_range():
    starts, runs = _draw(Dispersion(start_deg=8.0, target_m=0.02, target_deg=3.0, mass_pct=15.0))
    assert np.all(np.abs(starts - NOMINAL) <= np.deg2rad(8.0))
    assert np.abs(starts - NOMINAL).max() > np.deg2rad(7.5)  # the range is used, not a fraction of it
    d, _ = min_link_distance(arm_pose_B(starts).joint_positions)
    assert np.all(d > 0.2)
    r = np.linalg.norm(runs.target_position - P0, axis=-1)
    assert r.max() <= 0.02 and r.max() > 0.018
    np.testing.assert_allclose(np.linalg.norm(runs.target_direction, axis=-1), 1.0, atol=1e-12)
    a = angle_between(runs.target_direction, D0)
    assert a.max() <= np.deg2rad(3.0) + 1e-12 and a.max() > np.deg2rad(2.7)
    m = runs.base_mass / DEFAULT_PARAMS.base_mass - 1
    i = runs.base_inertia_diag / np.asarray(DEFAULT_PARAMS.base_inertia_diag) - 1
    assert np.abs(m).max() <= 0.15 and np.abs(i).max() <= 0.15 and np.abs(m).max() > 0.14
    assert not np.allclose(i[:, 0], i[:, 1])  # the three moments are drawn independently


def test_one_seed_reproduces_and_each_quantity_has_its_own_stream():
    full = Dispersion(start_deg=5.0, target_m=0.01, target_deg=1.0, mass_pct=10.0)
    a_starts, a = _draw(full)
    b_starts, b = _draw(full)
    np.testing.assert_array_equal(a_starts, b_starts)
    np.testing.assert_array_equal(a.base_mass, b.base_mass)
    c_starts, c = _draw(full, seed=5)
    assert not np.allclose(a_starts, c_starts)
    only_mass_starts, only_mass = _draw(Dispersion(mass_pct=10.0))
    np.testing.assert_array_equal(only_mass.base_mass, a.base_mass)  # the start draws leave the mass alone
    np.testing.assert_array_equal(only_mass_starts, np.tile(NOMINAL, (400, 1)))
    np.testing.assert_array_equal(only_mass.target_position, np.tile(P0, (400, 1)))
    only_start, _ = _draw(Dispersion(start_deg=5.0))
    np.testing.assert_array_equal(only_start, a_starts)


def test_targets_drawn_in_the_shipped_models_domain_are_inside_it(shipped_policy):
    domain = Policy(shipped_policy).target_domain
    _, runs = _draw(Dispersion(target_domain=domain.to_json()), n=2000)
    assert domain.contains(runs.target_position, runs.target_direction).all()
    box = TargetDomain.from_json({"kind": "box", "position_low": [0.4, 1.5, 0.9], "position_high": [0.6, 1.7, 1.1],
                                  "direction": [0, 1, 0], "max_angle": 0.2})
    _, runs = _draw(Dispersion(target_domain=box.to_json()), n=2000)
    assert box.contains(runs.target_position, runs.target_direction).all()
    assert np.ptp(runs.target_position, axis=0).min() > 0.19
    with pytest.raises(ValueError, match="of kind 'any', which has no extent"):
        _draw(Dispersion(target_domain={"kind": "any"}))


def test_the_per_run_plant_is_the_batched_plant_with_each_runs_base():
    params = [RobotParams(base_mass=m, base_inertia_diag=(i, 800.0, 900.0)) for m, i in ((2500.0, 700.0),
                                                                                       (3400.0, 950.0))]
    starts = np.array([PAPER_STARTS["sec4.4"], PAPER_STARTS["fig13"]])
    rates = np.array([[0.1, -0.15, 0.05, 0.1, 0.0, -0.1, 0.15], [0.15, 0.1, -0.1, 0.0, 0.1, 0.05, -0.15]])
    per_run = PerRunParamsPlant(params)
    per_run.reset(starts, np.array([0.0, 0.0, 1.0]))
    idx = np.arange(2)
    for _ in range(20):
        per_run.step(idx, rates)
    for k in range(2):
        one = NumpyPlant(params=params[k])
        one.reset(starts[k:k + 1], np.array([0.0, 0.0, 1.0]))
        for _ in range(20):
            one.step(np.arange(1), rates[k:k + 1])
        for field in ("base_position", "base_quaternion_wxyz", "joint_angles"):
            np.testing.assert_array_equal(getattr(per_run.state, field)[k], getattr(one.state, field)[0])
    # a lighter base turns more under the same arm motion
    nominal = NumpyPlant()
    nominal.reset(starts, np.array([0.0, 0.0, 1.0]))
    for _ in range(20):
        nominal.step(idx, rates)
    assert not np.allclose(per_run.state.base_quaternion_wxyz[0], nominal.state.base_quaternion_wxyz[0])


def test_a_dispersed_monte_carlo_with_the_shipped_policy(shipped_policy):
    d = Dispersion(start_deg=5.0, mass_pct=20.0)  # the paper's target
    (s,), _ = run_campaign(CampaignOptions(scenarios=("montecarlo",), runs=8, seed=2, model=shipped_policy,
                                           dispersion=d))
    assert s["runs"] == 8 and s["collisions"] == 0 and s["successes"] == 8
    assert s["dispersion"]["mass_pct"] == 20.0 and "dispersed: start ±5°" in s["description"]
    masses = [r["base_mass_kg"] for r in s["records"]]
    assert len(set(masses)) == 8 and all(2400 <= m <= 3600 for m in masses)
    starts = np.array([r["start_joint_angles"] for r in s["records"]])
    assert np.all(np.abs(starts - NOMINAL) <= np.deg2rad(5.0)) and len({tuple(x) for x in starts}) == 8


def test_a_base_off_the_model_is_learnt_by_the_attitude_offset_and_recorded(shipped_policy):
    """The base's mass and moments ±20 % per run, the runtime learning the offset from the attitude: every
    run succeeds (taken for an encoder bias, the same base lost 95 % of the runs), each record holds what
    the runtime learnt, and the learnt moments leave a tenth of the model's error (median of the runs and
    axes); without the flag the records hold nothing learnt."""
    d = Dispersion(mass_pct=20.0)
    (s,), _ = run_campaign(CampaignOptions(scenarios=("montecarlo",), runs=8, seed=2, model=shipped_policy,
                                           dispersion=d, runtime=RuntimeConfig(attitude_offset=True)))
    assert s["successes"] == 8 and s["collisions"] == 0
    rec = s["records"][0]
    assert len(rec["final_joint_offset_deg"]) == 7 and len(rec["final_base_inertia_error"]) == 3
    learnt = s["learnt_base_inertia"]
    assert learnt["model_error"]["median"] > 0.05
    assert learnt["error_left"]["median"] < 0.1 * learnt["model_error"]["median"]
    true = np.array([r["base_inertia_diag_kgm2"] for r in s["records"]]) / DEFAULT_PARAMS.base_inertia_diag - 1
    np.testing.assert_allclose(np.array([r["final_base_inertia_error"] for r in s["records"]]), true, atol=0.05)
    (plain,), _ = run_campaign(CampaignOptions(scenarios=("montecarlo",), runs=2, seed=2, model=shipped_policy,
                                               dispersion=d))
    assert "final_joint_offset_deg" not in plain["records"][0] and "learnt_base_inertia" not in plain


def test_a_base_taken_as_exact_that_is_not_is_refused_the_attitude_offset(shipped_policy):
    """The base ±30 % per run, its moments taken as exact (``attitude_inertia_prior_std=0``): the offsets the
    attitude teaches run past the runtime's 2° limit within the first seconds, every run is refused the update
    (its record says so, the scenario counts it) and ends with nothing learnt, flying on its joint measurements
    as without the flag; with no limit the same runs end with offsets degrees astray."""
    from dataclasses import replace

    from validation.harness import LoopConfig

    common = dict(scenarios=("montecarlo",), runs=4, seed=2, model=shipped_policy,
                  dispersion=Dispersion(mass_pct=30.0), loop=LoopConfig(max_steps=300))
    fixed = RuntimeConfig(attitude_offset=True, attitude_inertia_prior_std=0.0)
    (s,), _ = run_campaign(CampaignOptions(**common, runtime=fixed))
    assert s["attitude_refused_runs"] == 4 and all(r["attitude_refused"] for r in s["records"])
    assert all(not any(r["final_joint_offset_deg"]) for r in s["records"])
    (free,), _ = run_campaign(CampaignOptions(**common, runtime=replace(fixed, attitude_offset_limit=np.inf)))
    assert free["attitude_refused_runs"] == 0
    assert max(max(abs(v) for v in r["final_joint_offset_deg"]) for r in free["records"]) > 2.0
    (learnt,), _ = run_campaign(CampaignOptions(**common, runtime=RuntimeConfig(attitude_offset=True)))
    assert learnt["attitude_refused_runs"] == 0  # the moments learnt: nothing to refuse


def test_targets_dispersed_in_the_shipped_policy_s_domain(shipped_policy):
    domain = Policy(shipped_policy).target_domain.to_json()
    assert domain["kind"] == "reach"
    (s,), _ = run_campaign(CampaignOptions(scenarios=("montecarlo",), runs=8, seed=2, model=shipped_policy,
                                           dispersion=Dispersion(start_deg=5.0, target_domain=domain)))
    assert s["runs"] == 8 and s["collisions"] == 0 and "target in the model's reach domain" in s["description"]
    positions = np.array([r["target_position_m"] for r in s["records"]])
    directions = np.array([r["target_direction"] for r in s["records"]])
    assert DEFAULT_DOMAIN.contains(positions, directions).all() and len({tuple(p) for p in positions}) == 8
    assert s["successes"] == sum(r["success"] for r in s["records"]) > 0


def test_no_dispersion_is_the_nominal_monte_carlo_and_other_scenarios_refuse_one():
    a = make_scenario("montecarlo", 5, 1)
    b = make_scenario("montecarlo", 5, 1, dispersion=Dispersion())
    np.testing.assert_array_equal(a.starts, b.starts)
    assert b.dispersed is None
    with pytest.raises(ValueError, match="applies to the montecarlo scenario, not to 'random'"):
        make_scenario("random", 5, 1, dispersion=Dispersion(start_deg=1.0))


@pytest.mark.parametrize(("items", "message"), [
    (["start=-1"], "start_deg: expected a finite value >= 0"),
    (["start=nan"], "start_deg: expected a finite value >= 0"),
    (["mass=50"], "mass_pct: expected less than 50 %"),
    (["target=0.1"], "expected start=DEG, target=M,DEG, target=domain or mass=PCT"),
    (["target=domain", "target=0.1,2"], "target=M,DEG, not both"),
    (["mass"], "expected start=DEG"),
])
def test_bad_dispersions_are_refused_naming_the_item(items, message):
    with pytest.raises(ValueError, match=message):
        parse_dispersion(items)
