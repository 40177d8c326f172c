"""Measurement-error models: bounds, moments, reproducibility, bad input."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from validation.noise import PAPER_MONTECARLO_NOISE, NoiseConfig, draw_joint_errors


def test_paper_noise_is_uniform_5deg() -> None:
    err, valid = draw_joint_errors(PAPER_MONTECARLO_NOISE, np.random.default_rng(0), 20000)
    a = np.deg2rad(5.0)
    assert err.shape == (20000, 7) and valid.all()
    assert np.all(np.abs(err) <= a)
    assert np.abs(err).max() > 0.99 * a
    np.testing.assert_allclose(err.std(), a / np.sqrt(3), rtol=0.02)
    assert abs(err.mean()) < 0.01 * a


def test_gaussian_bias_dropout_outliers() -> None:
    rng = np.random.default_rng(1)
    err, _ = draw_joint_errors(NoiseConfig(gaussian_deg=2.0), rng, 20000)
    np.testing.assert_allclose(err.std(), np.deg2rad(2.0), rtol=0.02)
    err, _ = draw_joint_errors(NoiseConfig(bias_deg=-3.0), rng, 10)
    np.testing.assert_array_equal(err, np.full((10, 7), np.deg2rad(-3.0)))
    _, valid = draw_joint_errors(NoiseConfig(dropout_prob=0.25), rng, 20000)
    assert abs((~valid).mean() - 0.25) < 0.02
    err, _ = draw_joint_errors(NoiseConfig(outlier_prob=0.1, outlier_deg=30.0), rng, 20000)
    hit = err != 0
    assert abs(hit.mean() - 0.1) < 0.01
    np.testing.assert_allclose(np.abs(err[hit]), np.deg2rad(30.0))


def test_a_bias_on_one_joint_moves_that_joint_alone() -> None:
    rng = np.random.default_rng(2)
    for joint in (2, 5, 8):  # the paper's numbering: joint 2 is joint_angles[:, 0]
        cfg = NoiseConfig(bias_deg=1.5, bias_joint=joint)
        err, valid = draw_joint_errors(cfg, rng, 4)
        expected = np.zeros((4, 7))
        expected[:, joint - 2] = np.deg2rad(1.5)
        np.testing.assert_array_equal(err, expected)
        assert valid.all() and not cfg.is_zero and cfg.describe() == f"bias +1.5° on joint {joint}"
    # the same draws with the bias on one joint as without it: the other errors are unchanged
    noisy = dict(uniform_deg=2.0, outlier_prob=0.2)
    a, _ = draw_joint_errors(NoiseConfig(**noisy, bias_deg=-1.0, bias_joint=3), np.random.default_rng(5), 30)
    b, _ = draw_joint_errors(NoiseConfig(**noisy), np.random.default_rng(5), 30)
    d = a - b
    np.testing.assert_allclose(d[:, 1], np.deg2rad(-1.0), atol=1e-15)
    assert not np.delete(d, 1, axis=1).any()
    assert NoiseConfig(bias_joint=4).is_zero  # a joint without a bias is no error


def test_reproducible_and_zero() -> None:
    cfg = NoiseConfig(uniform_deg=5, gaussian_deg=1, dropout_prob=0.1, outlier_prob=0.05)
    a = draw_joint_errors(cfg, np.random.default_rng(7), 50)
    b = draw_joint_errors(cfg, np.random.default_rng(7), 50)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    err, valid = draw_joint_errors(NoiseConfig(), np.random.default_rng(0), 5)
    assert NoiseConfig().is_zero and not err.any() and valid.all()
    assert cfg.describe().startswith("uniform ±5°")
    assert NoiseConfig(attitude_std_arcsec=5.0).describe() == "attitude σ=5″"
    assert not NoiseConfig(attitude_std_arcsec=5.0).is_zero


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"uniform_deg": -1}, "uniform_deg: expected a finite value >= 0, got -1"),
    ({"dropout_prob": 1.5}, r"dropout_prob: expected a probability in \[0, 1\], got 1.5"),
    ({"outlier_prob": -0.1}, r"outlier_prob: expected a probability in \[0, 1\], got -0.1"),
    ({"gaussian_deg": float("nan")}, "gaussian_deg: expected a finite value >= 0, got nan"),
    ({"bias_deg": float("inf")}, "bias_deg: expected a finite value, got inf"),
    ({"bias_deg": 1.0, "bias_joint": 1}, r"bias_joint: expected a joint of the paper's numbering, one of \[2, 3, 4, 5, "
                                         r"6, 7, 8\] \(None: every joint\), got 1"),
    ({"bias_deg": 1.0, "bias_joint": 9}, "bias_joint: .* got 9"),
    ({"attitude_std_arcsec": -2.0}, "attitude_std_arcsec: expected a finite value >= 0, got -2.0"),
    ({"attitude_outages": ((0.0, 5.0),)}, r"attitude_outages: expected a start > 0 s \(the first step measures the "
                                          r"attitude\) and a duration > 0 s, got \(0, 5\)"),
    ({"attitude_outages": ((2.0, -1.0),)}, r"attitude_outages: .* got \(2, -1\)"),
    ({"attitude_outages": ((2.0, float("inf")),)}, r"attitude_outages: .* got \(2, inf\)"),
    ({"attitude_outages": ((2.0,),)}, r"attitude_outages: expected \(start, duration\) pairs in s, got \(2.0,\)"),
    ({"attitude_outages": (5.0,)}, r"attitude_outages: expected \(start, duration\) pairs in s, got 5.0"),
])
def test_bad_config_raises(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        NoiseConfig(**kwargs)


def test_camera_view_is_the_target_in_the_end_effector_frame() -> None:
    from plant.dynamics import PlantState
    from plant.kinematics import arm_pose_B, quat_to_rotation, rotate_vector
    from plant.params import PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
    from validation.noise import camera_view

    rng = np.random.default_rng(3)
    n = 50
    q = rng.uniform(-1.5, 1.5, (n, 7))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    state = PlantState(rng.normal(size=(n, 3)), quat, q)
    arm = arm_pose_B(q)
    tp, td = np.tile(PAPER_TARGET_POSITION, (n, 1)), np.tile(PAPER_TARGET_DIRECTION, (n, 1)).astype(float)
    exact = NoiseConfig(camera=True, camera_position_std=0.0, camera_direction_std_deg=0.0)
    pos, d, seen = camera_view(exact, rng, state, arm, tp, td)
    R_I_B = quat_to_rotation(quat)
    R_I_E = R_I_B @ arm.link_rotations[:, 7]
    p_E = state.base_position + rotate_vector(R_I_B, arm.ee_position)
    np.testing.assert_allclose(p_E + np.einsum("nij,nj->ni", R_I_E, pos), tp, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R_I_E, d), td, atol=1e-12)
    assert seen.all()
    noisy = NoiseConfig(camera=True, camera_range=2.0)
    pos2, d2, seen2 = camera_view(noisy, np.random.default_rng(4), state, arm, tp, td)
    np.testing.assert_allclose((pos2 - pos).std(), 0.005, rtol=0.2)
    assert np.all(seen2 == (np.linalg.norm(tp - p_E, axis=-1) <= 2.0))
    assert "camera 5 mm / 0.2° within 2 m" in noisy.describe() and not noisy.is_zero
    with pytest.raises(ValueError, match="camera_range: expected a distance > 0"):
        NoiseConfig(camera=True, camera_range=0.0)
    with pytest.raises(ValueError, match="camera_position_std: expected a finite value >= 0"):
        NoiseConfig(camera=True, camera_position_std=-1.0)


def test_a_campaign_adds_the_camera_to_the_scenario_noise() -> None:
    """``CampaignOptions.camera`` (``ffsm validate --camera``) adds the camera to the given joint errors,
    which stay as they are; the report records both; the camera options need ``--camera``."""
    import argparse

    from ffsm.args import CommandError
    from validation.campaign import CampaignOptions, run_campaign
    from validation.cli import _camera
    from validation.harness import LoopConfig
    from validation.scenarios import CameraOptions

    opts = CampaignOptions(scenarios=("montecarlo",), runs=3, noise=NoiseConfig(bias_deg=3.0),
                           loop=LoopConfig(max_steps=60), min_success_rate=0.0)
    plain, _ = run_campaign(opts)
    cam, _ = run_campaign(CampaignOptions(**{**opts.__dict__, "camera": CameraOptions()}))
    assert plain[0]["noise"]["camera"] is False and cam[0]["noise"]["camera"] is True
    assert plain[0]["noise"]["bias_deg"] == cam[0]["noise"]["bias_deg"] == 3.0
    none = argparse.Namespace(camera=False, camera_noise_mm=2.0, camera_noise_deg=None, camera_range=None)
    with pytest.raises(CommandError, match="--camera-noise-mm, --camera-noise-deg, --camera-range: need --camera"):
        _camera(none)
    got = _camera(argparse.Namespace(camera=True, camera_noise_mm=2.0, camera_noise_deg=None, camera_range=0.5))
    assert got == CameraOptions(position_std=0.002, range=0.5)


class _Watcher:
    """A controller that commands a fixed rate and keeps every measurement it is given."""

    name, stack = "watch", "runtime"

    def __init__(self) -> None:
        self.seen: list = []

    def reset(self, n, target_position, target_direction) -> None:
        pass

    def step(self, idx, measurement):
        from validation.pipeline import StepOutput

        q = measurement.base_quaternion_wxyz
        self.seen.append((idx.copy(), None if q is None else q.copy(), measurement.joint_angles.copy()))
        rates = np.zeros((len(idx), 7))
        rates[:, 1] = 0.1
        return StepOutput(rates, np.zeros(len(idx), bool))

    def close(self) -> None:
        pass


def test_the_attitude_sensor_noise_has_its_stated_spread_and_a_stream_of_its_own() -> None:
    """``attitude_std_arcsec``: each measured base attitude is the true one turned by a body-frame rotation
    vector of that spread per axis; the joint-angle errors of the seed are those without it; a shard of the
    campaign sees its rows of the same draws."""
    from plant.kinematics import quat_log, quat_multiply
    from plant.params import PAPER_STARTS
    from validation.harness import LoopConfig, run_closed_loop
    from validation.noise import ARCSEC
    from validation.plants import NumpyPlant

    starts = np.tile(PAPER_STARTS["sec4.4"], (6, 1))
    config = LoopConfig(max_steps=200)
    runs = {}
    for arcsec in (0.0, 20.0):
        w = _Watcher()
        plant = NumpyPlant()
        truth: list = []
        orig = plant.step

        def step(idx, rates, orig=orig, truth=truth, plant=plant):
            out = orig(idx, rates)
            truth.append(plant.state.base_quaternion_wxyz[idx].copy())
            return out

        plant.step = step  # type: ignore[method-assign]
        run_closed_loop(w, plant, starts, NoiseConfig(uniform_deg=1.0, attitude_std_arcsec=arcsec), seed=3,
                        config=config)
        runs[arcsec] = (w.seen, truth)
    (clean, _), (noisy, truth) = runs[0.0], runs[20.0]
    for (_, _, z0), (_, _, z1) in zip(clean, noisy, strict=True):
        np.testing.assert_array_equal(z0, z1)  # the joint errors are the seed's
    # the measurement at step k is of the state after step k - 1
    err = np.concatenate([quat_log(quat_multiply(t * np.array([1.0, -1, -1, -1]), q))
                          for t, (_, q, _) in zip(truth[:-1], noisy[1:], strict=True)])
    np.testing.assert_allclose(err.std(axis=0), 20.0 * ARCSEC, rtol=0.1)
    assert np.abs(err.mean(axis=0)).max() < 0.2 * 20.0 * ARCSEC
    w = _Watcher()
    run_closed_loop(w, NumpyPlant(), starts[2:5], NoiseConfig(uniform_deg=1.0, attitude_std_arcsec=20.0), seed=3,
                    config=config, shard_of=(2, 6))
    for (_, q_full, _), (_, q_shard, _) in zip(noisy, w.seen, strict=True):
        np.testing.assert_array_equal(q_full[2:5], q_shard)


def test_an_attitude_outage_takes_the_attitude_away_in_its_window_and_nothing_else() -> None:
    """``attitude_outages``: no attitude reaches the controller at the steps whose time lies in a window
    (``start <= k dt < start + duration``), every other step measures it as without the outage, and the
    joint-angle errors of the seed are those without it (an outage draws nothing). A report's lists read back
    as pairs."""
    from plant.params import CONTROL_DT, PAPER_STARTS
    from validation.harness import LoopConfig, run_closed_loop
    from validation.plants import NumpyPlant

    cfg = NoiseConfig(uniform_deg=1.0, attitude_outages=((0.285, 0.6), (1.485, 0.09)))  # edges between steps
    assert NoiseConfig(attitude_outages=[[0.285, 0.6], [1.485, 0.09]]) == replace(cfg, uniform_deg=0.0)
    assert not replace(cfg, uniform_deg=0.0).is_zero
    assert cfg.describe() == "uniform ±1°, no attitude 0.285–0.885 s, no attitude 1.485–1.575 s"
    assert [cfg.attitude_measured(t) for t in (0.0, 0.2849, 0.285, 0.8849, 0.8851, 1.5, 1.5751)] == \
        [True, True, False, False, True, False, True]
    starts = np.tile(PAPER_STARTS["sec4.4"], (3, 1))
    seen = {}
    for noise in (replace(cfg, attitude_outages=()), cfg):
        w = _Watcher()
        run_closed_loop(w, NumpyPlant(), starts, noise, seed=5, config=LoopConfig(max_steps=70))
        seen[noise.attitude_outages] = w.seen
    full, cut = seen[()], seen[cfg.attitude_outages]
    lost = [k for k, (_, q, _) in enumerate(cut) if q is None]
    assert lost == [k for k in range(70) if cfg.attitude_measured(k * CONTROL_DT) is False]
    assert lost == [*range(10, 30), *range(50, 53)]
    for (_, q0, z0), (_, q1, z1) in zip(full, cut, strict=True):
        np.testing.assert_array_equal(z0, z1)
        if q1 is not None:
            np.testing.assert_array_equal(q0, q1)
