"""Measurement-error models: bounds, moments, reproducibility, bad input."""

from __future__ import annotations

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


def test_reproducible_and_zero() -> None:
    cfg = NoiseConfig(uniform_deg=5, gaussian_deg=1, dropout_prob=0.1, outlier_prob=0.05)
    a = draw_joint_errors(cfg, np.random.default_rng(7), 50)
    b = draw_joint_errors(cfg, np.random.default_rng(7), 50)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    err, valid = draw_joint_errors(NoiseConfig(), np.random.default_rng(0), 5)
    assert NoiseConfig().is_zero and not err.any() and valid.all()
    assert cfg.describe().startswith("uniform ±5°")


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"uniform_deg": -1}, "uniform_deg: expected a finite value >= 0, got -1"),
    ({"dropout_prob": 1.5}, r"dropout_prob: expected a probability in \[0, 1\], got 1.5"),
    ({"outlier_prob": -0.1}, r"outlier_prob: expected a probability in \[0, 1\], got -0.1"),
    ({"gaussian_deg": float("nan")}, "gaussian_deg: expected a finite value >= 0, got nan"),
    ({"bias_deg": float("inf")}, "bias_deg: expected a finite value, got inf"),
])
def test_bad_config_raises(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        NoiseConfig(**kwargs)
