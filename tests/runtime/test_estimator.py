"""The state estimator against the true state of a plant rollout (paper Section 4.4 noise)."""

from __future__ import annotations

import numpy as np
import pytest

from plant.batch import sample_starts
from plant.dynamics import PlantState, step
from plant.kinematics import attitude_change, system_com
from runtime import RuntimeConfig, StateEstimator
from runtime.estimator import _check_measurement, _JointFilter, _kalman_joint_step

DT = 0.03
NOISE = np.deg2rad(5.0)


def _rollout(n: int, steps: int, seed: int):
    """True states and the commands that produced them: smooth random joint rates ≤ 0.15 rad/s."""
    rng = np.random.default_rng(seed)
    q0 = sample_starts(n, rng)
    state = PlantState(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)), q0)
    freq = rng.uniform(0.05, 0.5, (n, 7))
    phase = rng.uniform(0, 2 * np.pi, (n, 7))
    states, commands = [state], []
    arm = None
    for k in range(steps):
        u = 0.15 * np.sin(2 * np.pi * freq * k * DT + phase)
        state, arm = step(state, u, DT, arm_start=arm)
        states.append(state)
        commands.append(u)
    return states, commands, rng


def _run(states, commands, rng, config=RuntimeConfig(), outliers=0.0, drop=0.0, quat=True, gap=None):
    n = states[0].joint_angles.shape[0]
    noisy = lambda s: s.joint_angles + rng.uniform(-NOISE, NOISE, (n, 7))  # noqa: E731
    first = states[0]
    est = StateEstimator(PlantState(first.base_position, first.base_quaternion_wxyz, noisy(first)), DT, config)
    raw_err, est_err, att_err, pos_err, flags = [], [], [], [], []
    for k, u in enumerate(commands, start=1):
        true = states[k]
        z = noisy(true)
        spikes = rng.random((n, 7)) < outliers
        z = np.where(spikes, true.joint_angles + rng.choice([-1, 1], (n, 7)) * np.deg2rad(30.0), z)
        mask = rng.random((n, 7)) >= drop
        if gap is not None and gap[0] <= k < gap[1]:
            out = est.update(u, None, base_quaternion_wxyz=true.base_quaternion_wxyz if quat else None)
        else:
            out = est.update(u, z, mask, base_quaternion_wxyz=true.base_quaternion_wxyz if quat else None)
        raw_err.append(z - true.joint_angles)
        est_err.append(out.state.joint_angles - true.joint_angles)
        att_err.append(attitude_change(true.base_quaternion_wxyz, out.state.base_quaternion_wxyz))
        pos_err.append(np.linalg.norm(out.state.base_position - true.base_position, axis=-1))
        flags.append((out, spikes, mask))
    return (np.array(raw_err), np.array(est_err), np.array(att_err), np.array(pos_err), flags)


def _rms(x: np.ndarray, skip: int = 50) -> float:
    return float(np.sqrt(np.mean(x[skip:] ** 2)))


def test_three_times_lower_joint_error_under_uniform_5deg_noise() -> None:
    states, commands, rng = _rollout(n=32, steps=400, seed=0)
    raw, est, att, pos, _ = _run(states, commands, rng)
    ratio = _rms(raw) / _rms(est)
    assert _rms(raw) == pytest.approx(NOISE / np.sqrt(3), rel=0.05)  # the noise is what Section 4.4 says
    assert ratio >= 3.0, f"RMS error {np.rad2deg(_rms(est)):.3f}° vs raw {np.rad2deg(_rms(raw)):.3f}°"
    # The worst joint too, not only the average.
    assert np.max(np.sqrt(np.mean(est[50:] ** 2, axis=(0, 1)))) < _rms(raw) / 3
    assert att.max() < 1e-12  # measured attitude used as is
    # Base position from the conserved CoM: consistent with the estimated joint angles.
    assert pos.max() < 0.01


def test_base_attitude_and_position_from_the_model_without_base_measurements() -> None:
    states, commands, rng = _rollout(n=8, steps=300, seed=1)
    raw, est, att, pos, flags = _run(states, commands, rng, quat=False)
    assert _rms(raw) / _rms(est) >= 3.0
    # Propagating the base attitude with ω_0 = H_base φ̇_cmd (Eq. 12) tracks the true attitude.
    assert att.max() < 2e-3, att.max()
    out = flags[-1][0]
    com_est = system_com(out.state.joint_angles, out.state.base_position, out.state.base_quaternion_wxyz)
    com_true = system_com(states[0].joint_angles, states[0].base_position, states[0].base_quaternion_wxyz)
    np.testing.assert_allclose(com_est, np.broadcast_to(com_true, com_est.shape), atol=0.02)


def test_outliers_are_rejected_by_the_innovation_gate() -> None:
    states, commands, rng = _rollout(n=16, steps=300, seed=2)
    raw, est, _, _, flags = _run(states, commands, np.random.default_rng(7), outliers=0.05)
    _, est_nogate, _, _, _ = _run(states, commands, np.random.default_rng(7), outliers=0.05,
                                  config=RuntimeConfig(gate_sigma=1e9))
    assert _rms(raw) / _rms(est) >= 3.0
    assert _rms(est) < 0.6 * _rms(est_nogate)
    spikes = np.array([f[1] for f in flags[50:]])
    rejected = np.array([f[0].rejected for f in flags[50:]])
    assert rejected[spikes].mean() > 0.99  # the 30° spikes are caught
    assert rejected[~spikes].mean() < 0.01  # and the ±5° measurements are not


def test_dropped_measurements_keep_predicting() -> None:
    states, commands, rng = _rollout(n=16, steps=300, seed=3)
    raw, est, _, _, flags = _run(states, commands, rng, drop=0.3, gap=(100, 160))
    assert _rms(raw) / _rms(est) >= 3.0
    gap = np.array([f[0].missing for f in flags[99:159]])
    assert gap.all()
    # During the 60-step gap the prediction with the known commands holds the estimate and its
    # variance grows by σ_q² per step.
    stds = np.array([f[0].joint_std for f in flags[99:159]])
    assert np.all(np.diff(stds, axis=0) > 0)
    assert np.sqrt(np.mean(est[100:160] ** 2)) < _rms(raw) / 3
    missing = np.array([f[0].missing for f in flags[:99]])
    masks = np.array([f[2] for f in flags[:99]])
    np.testing.assert_array_equal(missing, ~masks)


def test_reinitialises_after_repeated_rejections() -> None:
    """If the prediction is wrong (the arm did not follow the command), the estimator must not
    reject the truth forever."""
    q = np.array([[0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0]])
    state = PlantState(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0, 0, 0]]), q)
    config = RuntimeConfig(max_rejections=5)
    est = StateEstimator(state, DT, config)
    moved = q + np.array([[0.0, 0.0, 0.0, np.deg2rad(40.0), 0.0, 0.0, 0.0]])
    for k in range(1, 6):
        out = est.update(None, moved)
        assert out.rejected[0, 3]
        assert out.reinitialised[0, 3] == (k == 5)
    np.testing.assert_allclose(out.state.joint_angles, moved, atol=1e-3)


def test_single_and_batched_agree() -> None:
    q = np.array([0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0])
    single = StateEstimator(PlantState(np.array([0, 0, 1.0]), np.array([1.0, 0, 0, 0]), q), DT)
    batch = StateEstimator(PlantState(np.tile([0, 0, 1.0], (3, 1)), np.tile([1.0, 0, 0, 0], (3, 1)),
                                      np.tile(q, (3, 1))), DT)
    u = np.full(7, 0.1)
    z = q + 0.01
    a = single.update(u, z)
    b = batch.update(np.tile(u, (3, 1)), np.tile(z, (3, 1)))
    for i in range(3):
        np.testing.assert_allclose(b.state.joint_angles[i], a.state.joint_angles[0], rtol=0, atol=1e-15)


def test_bad_measurements_raise() -> None:
    q = np.zeros((2, 7))
    est = StateEstimator(PlantState(np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), q), DT)
    with pytest.raises(ValueError, match=r"joint_angles: expected shape \(2, 7\)"):
        est.update(None, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="finite values where the mask"):
        est.update(None, np.full((2, 7), np.nan))
    z = np.full((2, 7), np.nan)
    est.update(None, z, joint_mask=np.zeros(2, bool))  # NaN where absent is fine
    with pytest.raises(ValueError, match=r"base_quaternion_wxyz: expected a unit quaternion .*norm 1 ± 0\.001, got norm 2"):
        est.update(None, base_quaternion_wxyz=np.tile([2.0, 0, 0, 0], (2, 1)))
    with pytest.raises(ValueError, match=r"base_quaternion_wxyz: .* got norm 0"):  # refused, never NaN
        est.update(None, base_quaternion_wxyz=np.zeros(4))
    with pytest.raises(ValueError, match=r"joint_mask: expected a boolean mask of shape \(2,\) or \(2, 7\)"):
        est.update(None, np.zeros((2, 7)), joint_mask=np.ones(3, bool))
    with pytest.raises(ValueError, match=r"commanded_rates: expected shape \(\.\.\., 7\)"):
        est.update(np.zeros(6))


def test_a_rejected_call_leaves_the_estimate_unchanged() -> None:
    """After refused calls the estimator goes on exactly as a twin that never saw them."""
    q = np.array([[0.3, -0.2, 0.1, 0.5, 0.4, -0.3, 0.0]])
    start = PlantState(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0, 0, 0]]), q)
    est, twin = StateEstimator(start, DT), StateEstimator(start, DT)
    with pytest.raises(ValueError, match="base_quaternion_wxyz: expected a unit quaternion"):
        est.update(np.full((1, 7), 0.1), q + 0.01, base_quaternion_wxyz=[[0.5, 0, 0, 0]])
    with pytest.raises(ValueError, match="base_position: expected finite values"):
        est.update(np.full((1, 7), 0.1), q + 0.01, base_position=[[0.0, np.nan, 0.0]])
    a = est.update(np.full((1, 7), 0.1), q + 0.01, base_position=[[0.0, 0.0, 1.0]])
    b = twin.update(np.full((1, 7), 0.1), q + 0.01, base_position=[[0.0, 0.0, 1.0]])
    for x, y in ((a.state.joint_angles, b.state.joint_angles), (a.state.base_position, b.state.base_position),
                 (a.state.base_quaternion_wxyz, b.state.base_quaternion_wxyz), (a.joint_std, b.joint_std)):
        np.testing.assert_array_equal(x, y)


def test_rows_advance_only_those_runs_and_never_touch_earlier_estimates() -> None:
    rng = np.random.default_rng(4)
    q = rng.uniform(-1, 1, (5, 7))
    start = PlantState(np.tile([0.0, 0.0, 1.0], (5, 1)), np.tile([1.0, 0, 0, 0], (5, 1)), q)
    est, twin = StateEstimator(start, DT), StateEstimator(start, DT)
    first = est.update(np.full((5, 7), 0.1), q + 0.01)
    twin.update(np.full((5, 7), 0.1), q + 0.01)
    kept = first.state.joint_angles.copy()
    rows = np.array([3, 1])
    u, z, r0 = np.full((2, 7), -0.1), q[rows] - 0.02, np.array([[0.0, 0.01, 1.0], [0.0, 0.0, 1.01]])
    part = est.update(u, z, base_position=r0, rows=rows)
    np.testing.assert_array_equal(first.state.joint_angles, kept)  # handed out earlier: unchanged
    full = twin.update(np.full((5, 7), -0.1), np.tile(z[:1], (5, 1)), base_position=np.tile(r0[:1], (5, 1)))
    # Run 3 advanced as in a full update with the same inputs; the runs not asked for did not move.
    np.testing.assert_array_equal(part.state.joint_angles[0], full.state.joint_angles[3])
    np.testing.assert_array_equal(part.state.base_position[0], full.state.base_position[3])
    others = [0, 2, 4]
    np.testing.assert_array_equal(est.state.joint_angles[others], first.state.joint_angles[others])
    np.testing.assert_array_equal(est.state.base_position[others], first.state.base_position[others])
    np.testing.assert_array_equal(est.state.joint_angles[rows], part.state.joint_angles)


def test_row_indices() -> None:
    est = StateEstimator(PlantState(np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1)), np.zeros((4, 7))), DT)
    assert est.row_indices(None) is None
    np.testing.assert_array_equal(est.row_indices([2, 0]), [2, 0])
    np.testing.assert_array_equal(est.row_indices(np.array([True, False, False, True])), [0, 3])
    with pytest.raises(ValueError, match=r"rows: a boolean mask must have shape \(4,\), got \(3,\)"):
        est.row_indices(np.ones(3, bool))
    with pytest.raises(ValueError, match=r"rows: expected distinct indices in \[0, 4\), got \[1, 1\]"):
        est.row_indices([1, 1])
    with pytest.raises(ValueError, match=r"rows: expected distinct indices in \[0, 4\), got \[4\]"):
        est.row_indices([4])
    with pytest.raises(ValueError, match=r"rows: expected run indices \(M,\)"):
        est.row_indices([0.5])


def test_kalman_joint_step_by_hand() -> None:
    """dt 0.1, σ_q² 0.01, σ_z² 0.04, gate 2σ, re-initialise after 2 rejections; every joint at
    φ = 0, P = 0.05, commanded 1 rad/s: φ⁻ = 0.1, P⁻ = 0.06, S = 0.1, gate 2√0.1 = 0.632."""
    cfg = _JointFilter(dt=0.1, process_var=0.01, measurement_var=0.04, gate_sigma=2.0, max_rejections=2)
    phi, P, u = np.zeros((1, 4)), np.full((1, 4), 0.05), np.ones((1, 4))
    rejections = np.array([[1, 0, 1, 1]])
    z = np.array([[0.3, 1.1, 1.1, np.nan]])
    present = np.array([[True, True, True, False]])
    out = _kalman_joint_step(phi, P, rejections, u, z, present, cfg)
    # a: y = 0.2 accepted, K = 0.6 → φ = 0.1 + 0.12, P = 0.4 · 0.06, its rejection count reset.
    # b: y = 1.0 > 0.632 rejected → φ⁻, P⁻, count 1.  c: rejected a second time → re-initialised
    # to z with P = σ_z², count 0.  d: missing → φ⁻, P⁻, count kept.
    np.testing.assert_allclose(out.phi, [[0.22, 0.1, 1.1, 0.1]], rtol=1e-12)
    np.testing.assert_allclose(out.P, [[0.024, 0.06, 0.04, 0.06]], rtol=1e-12)
    np.testing.assert_array_equal(out.rejections, [[0, 1, 0, 1]])
    np.testing.assert_array_equal(out.accepted, [[True, False, False, False]])
    np.testing.assert_array_equal(out.rejected, [[False, True, True, False]])
    np.testing.assert_array_equal(out.reinitialised, [[False, False, True, False]])
    lost = _kalman_joint_step(phi, P, rejections, u, None, np.zeros((1, 4), bool), cfg)  # no measurement
    np.testing.assert_allclose(lost.phi, np.full((1, 4), 0.1), rtol=1e-12)
    np.testing.assert_allclose(lost.P, np.full((1, 4), 0.06), rtol=1e-12)
    np.testing.assert_array_equal(lost.rejections, rejections)


def test_check_measurement_broadcasts_and_normalises() -> None:
    m = _check_measurement(3, None, np.arange(7.0), None, [0.0, 0.0, 0.0, 1.0005], [0.0, 0.0, 1.0])
    assert m.rates.shape == (3, 7) and not m.rates.any()
    assert m.joint_angles is not None and m.joint_angles.shape == (3, 7) and m.present.all()
    assert m.base_quaternion_wxyz is not None and m.base_position is not None
    np.testing.assert_array_equal(m.base_quaternion_wxyz, np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)))
    assert m.base_position.shape == (3, 3)
    lost = _check_measurement(3, np.zeros(7), None, None, None, None)
    assert lost.joint_angles is None and not lost.present.any() and lost.base_quaternion_wxyz is None


def test_kalman_joint_step_equals_the_reference() -> None:
    """The compiled Kalman step (production) against its NumPy reference, gates, re-initialisations,
    lost measurements and NaN where a measurement is absent included."""
    from runtime.estimator import _kalman_joint_step_reference

    rng = np.random.default_rng(11)
    cfg = _JointFilter(0.03, 1e-6, 0.05**2, 4.0, 3)
    n = 400
    phi, P = rng.uniform(-2, 2, (n, 7)), rng.uniform(1e-6, 1e-2, (n, 7))
    rejections = rng.integers(0, 3, (n, 7))
    u = rng.uniform(-0.15, 0.15, (n, 7))
    z = phi + rng.normal(0, 0.3, (n, 7))
    present = rng.uniform(size=(n, 7)) < 0.8
    z[~present] = np.nan
    for zz, pr in ((z, present), (None, np.zeros((n, 7), bool))):
        got, want = _kalman_joint_step(phi, P, rejections, u, zz, pr, cfg), _kalman_joint_step_reference(
            phi, P, rejections, u, zz, pr, cfg)
        for name in ("phi", "P"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-12, atol=0, err_msg=name)
        for name in ("rejections", "accepted", "rejected", "reinitialised"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    assert got is not None and want.reinitialised.sum() == 0
    assert _kalman_joint_step(phi, P, rejections, u, z, present, cfg).reinitialised.any()
    bad = z.copy()
    bad[present.nonzero()[0][0], present.nonzero()[1][0]] = np.nan
    with pytest.raises(ValueError, match="joint_angles: expected finite values where the mask"):
        _kalman_joint_step(phi, P, rejections, u, bad, present, cfg)


def _offset_covariance(rng: np.random.Generator, n: int, nx: int) -> np.ndarray:
    A = rng.normal(0, 1e-2, (n, nx, nx))
    return A @ np.swapaxes(A, -1, -2) + 1e-6 * np.eye(nx)


def test_the_offset_step_equals_the_reference() -> None:
    """The compiled extended-Kalman step of the offset's state (production; the camera's and the
    attitude's) against its NumPy reference to 1e-12, 6- and 3-row measurements, the gate rejecting about
    half of them; a NaN innovation is refused."""
    from plant import kernels
    from runtime.estimator import _offset_update_reference

    rng = np.random.default_rng(5)
    n, nx = 300, 10
    x, P = rng.normal(0, 0.02, (n, nx)), _offset_covariance(rng, n, nx)
    walk = np.r_[np.full(7, 1e-10), np.zeros(3)]
    for k in (6, 3):
        H = rng.normal(0, 1.0, (n, k, nx))
        y = rng.normal(0, 1.0, (n, k)) * np.where(np.arange(n) % 2, 0.01, 0.3)[:, None]  # near and far
        jv, noise = rng.uniform(1e-8, 1e-4, (n, 7)), rng.uniform(1e-6, 1e-4, (n, k))
        got = kernels.offset_ekf_step(x, P, y, H, jv, noise, walk, 3.0)
        want = _offset_update_reference(x, P, y, H, jv, noise, walk, 3.0)
        np.testing.assert_array_equal(got[2], want[2])
        assert 0.2 < want[2].mean() < 0.8, "the gate should pass some measurements and reject others"
        np.testing.assert_allclose(got[0], want[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-12, atol=1e-18)
    y[0, 1] = np.nan
    with pytest.raises(ValueError, match="offset measurement: expected finite values"):
        kernels.offset_ekf_step(x, P, y, H, jv, noise, walk, 3.0)


def test_the_attitude_offset_step_equals_the_reference() -> None:
    """The compiled attitude update (production) against its NumPy reference: the same measured turn,
    prediction at the runs' own base moments and forward-difference Jacobian, so the same state to 1e-8
    relative (the differences' rounding: their step is 1e-6), passes and rejections alike."""
    from plant import kernels
    from plant.kinematics import arm_kinematics_B, quat_rotate_body
    from plant.params import DEFAULT_PARAMS
    from runtime.estimator import _attitude_offset_update_reference

    rng = np.random.default_rng(8)
    n = 40
    phi0 = rng.uniform(-2.5, 2.5, (n, 7))
    rates = rng.uniform(-0.15, 0.15, (n, 7))
    phi1 = phi0 + DT * rates
    x = np.c_[rng.normal(0, 0.01, (n, 7)), rng.normal(0, 0.1, (n, 3))]
    P = _offset_covariance(rng, n, 10)
    q0 = rng.normal(size=(n, 4))
    q0 /= np.linalg.norm(q0, axis=1, keepdims=True)
    # turned as joints 2 mrad off the estimate would turn the model's base, or pushed by 0.01 rad (every 4th)
    w = arm_kinematics_B(0.5 * (phi0 + phi1) - x[:, :7] - 0.002).H_base__B[:, 3:] @ rates[:, :, None]
    turn = DT * w[:, :, 0] + np.where(np.arange(n)[:, None] % 4 == 0, 0.01, 0.0)
    q1 = quat_rotate_body(q0, turn)
    jv = rng.uniform(1e-8, 1e-5, (n, 7))
    walk = np.r_[np.full(7, 1e-10), np.zeros(3)]
    args = (x, P, phi0, phi1, q0, q1, rates, jv, DT)
    var, m2 = rng.uniform(1e-11, 1e-9, n), rng.uniform(1e-11, 1e-9, n)
    turns = np.where(np.arange(n) % 5 == 1, 10, 60)  # every fifth run still measuring the sensor's noise
    noise = (var, m2, turns, 0.02, 3.0, 1e-10, walk, 6.0)
    want = _attitude_offset_update_reference(*args, DEFAULT_PARAMS, *noise)
    got = kernels.attitude_offset_step(*args, kernels.packed_params(DEFAULT_PARAMS), *noise)
    np.testing.assert_array_equal(got[2], want[3])
    pushed, warm = np.arange(n) % 4 == 0, turns < 50
    assert want[2].any() and want[3][pushed & ~warm].all() and not want[3][warm].any()
    assert np.abs(got[0] - want[0]).max() <= 1e-8 * np.abs(want[0] - x).max()
    assert np.abs(got[1] - want[1]).max() <= 1e-8 * np.abs(want[1]).max()
    np.testing.assert_array_equal(got[0][1::5], x[1::5])  # measuring the noise, nothing learnt
    np.testing.assert_allclose(got[3], want[4], rtol=1e-8)  # the turn's noise, adapted to the innovations
    np.testing.assert_allclose(got[4], want[5], rtol=1e-8)
    np.testing.assert_array_equal(got[5], turns + 1)
    assert (want[4] >= 1e-10).all() and not np.array_equal(want[4], var)


def test_the_kinematics_at_each_runs_learnt_base_moments_equal_the_reference() -> None:
    """``plant.kernels.arm_kinematics_of_runs``, each run at its own base moments ``I (1 + s)``: with ``s = 0``
    the model's kinematics to the bit; else each run's kinematics at those moments (its NumPy reference), to
    1e-12, the geometry untouched and the base's turn per joint rate scaled as the moments say."""
    from dataclasses import fields

    from plant import kernels
    from plant.kinematics import ArmKinematicsB, arm_kinematics_B
    from plant.params import DEFAULT_PARAMS
    from runtime.estimator import _arm_of_runs_reference

    rng = np.random.default_rng(4)
    phi = rng.uniform(-1.5, 1.5, (5, 7))
    pv = kernels.packed_params(DEFAULT_PARAMS)
    zero = kernels.arm_kinematics_of_runs(phi, pv, np.zeros((5, 3)))
    for a, b in zip(zero, kernels.arm_kinematics(phi, pv), strict=True):
        np.testing.assert_array_equal(a, b)
    s = rng.uniform(-0.3, 0.3, (5, 3))
    got = ArmKinematicsB(*kernels.arm_kinematics_of_runs(phi, pv, s))
    ref = _arm_of_runs_reference(phi, DEFAULT_PARAMS, s)
    for f in fields(ArmKinematicsB):
        np.testing.assert_allclose(getattr(got, f.name), getattr(ref, f.name), rtol=0, atol=1e-12, err_msg=f.name)
    nominal = arm_kinematics_B(phi)
    np.testing.assert_array_equal(got.joint_positions, nominal.joint_positions)
    assert np.abs(got.H_base__B - nominal.H_base__B).max() > 1e-4  # the base turns otherwise
