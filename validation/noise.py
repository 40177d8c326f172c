"""Measurement-error models for closed-loop validation.

The controller never sees the plant's true state: it sees a *measurement* of it. The
paper's robustness test (Section 4.4) adds a uniform random error in [-5°, +5°] to every
joint-angle input at every step; :class:`NoiseConfig` reproduces that and goes past it
(Gaussian noise, a constant bias, dropouts, outliers). Base position and attitude are
measured exactly (the paper perturbs only the joint angles), unless ``attitude_std_arcsec`` gives the
attitude sensor a white noise of its own (a star tracker's: each measured attitude turned by a rotation
vector of that standard deviation per body axis, :func:`draw_attitude_errors`), from a generator of its own,
or ``attitude_outages`` takes the attitude away for a while (no draw: the same errors of a seed otherwise).

A hand camera (``camera=True``) adds, every step, a measurement of the target relative to the
end-effector (:func:`camera_view`): the target point and pointing direction in the end-effector
frame, from the *true* state, with its own noise (``camera_position_std`` m per axis,
``camera_direction_std_deg`` per axis of the direction), seen only within ``camera_range`` m of
the target. No joint bias shifts it. Its draws come from a generator of their own, so switching
the camera on leaves the joint-angle errors of a seed as they are.

All draws come from one explicit ``np.random.Generator``, one ``(N, 7)`` block per step for
the whole batch, so a campaign is reproducible from its seed whatever plant or transport
(in-process, FMU, HTTP) runs it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from plant.dynamics import PlantState
from plant.kinematics import ArmPoseB, quat_to_rotation, rotate_vector
from plant.params import JOINT_NUMBERS, N_JOINTS


@dataclass(frozen=True)
class NoiseConfig:
    """Errors added to the joint-angle measurements, every step, every joint."""

    uniform_deg: float = 0.0
    """Half-width of a uniform error in [-a, +a], deg (paper Section 4.4: 5)."""
    gaussian_deg: float = 0.0
    """Standard deviation of a zero-mean Gaussian error, deg."""
    bias_deg: float = 0.0
    """Constant error added to every joint angle (or to :attr:`bias_joint`'s alone) at every step, deg."""
    bias_joint: int | None = None
    """The one joint the bias is on, in the paper's numbering (2..8: joint 2 the shoulder, ``joint_angles[:,
    0]``); ``None``: every joint."""
    dropout_prob: float = 0.0
    """Probability that a whole measurement is missing at a step (the estimator must cope)."""
    outlier_prob: float = 0.0
    """Probability, per joint and step, of an outlier."""
    outlier_deg: float = 30.0
    """Size of an outlier (random sign), deg."""
    camera: bool = False
    """A hand camera measures the target relative to the end-effector every step (:func:`camera_view`)."""
    camera_position_std: float = 0.005
    """Its position noise, m per axis (5 mm)."""
    camera_direction_std_deg: float = 0.2
    """Its direction noise, deg per axis."""
    camera_range: float | None = None
    """It sees the target only while the end-effector is within this distance of it, m (``None``: always)."""
    attitude_std_arcsec: float = 0.0
    """White noise of each measured base attitude, standard deviation per body axis, arcsec (a star tracker's:
    a few arcsec; 0: exact)."""
    attitude_outages: tuple[tuple[float, float], ...] = ()
    """Windows ``(start, duration)`` in s, ``start > 0``, in which no base attitude is measured (a star tracker
    blinded by the Sun or the Earth's limb, or in a reset): the runtime predicts the attitude from its model
    of the base. The base position stays measured."""

    def __post_init__(self) -> None:
        outages = []
        for w in self.attitude_outages:
            try:
                start, duration = (float(v) for v in w)
            except (TypeError, ValueError):
                raise ValueError(f"attitude_outages: expected (start, duration) pairs in s, got {w!r}") from None
            if not (math.isfinite(start) and math.isfinite(duration) and start > 0 and duration > 0):
                raise ValueError(f"attitude_outages: expected a start > 0 s (the first step measures the attitude) "
                                 f"and a duration > 0 s, got ({start:g}, {duration:g})")
            outages.append((start, duration))
        object.__setattr__(self, "attitude_outages", tuple(outages))  # a report's lists read back as pairs
        for name in ("uniform_deg", "gaussian_deg", "outlier_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {v}")
        for name in ("camera_position_std", "camera_direction_std_deg", "attitude_std_arcsec"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {v}")
        if self.camera_range is not None and not self.camera_range > 0:
            raise ValueError(f"camera_range: expected a distance > 0 (m; None: always), got {self.camera_range}")
        if not np.isfinite(self.bias_deg):
            raise ValueError(f"bias_deg: expected a finite value, got {self.bias_deg}")
        if self.bias_joint is not None and self.bias_joint not in JOINT_NUMBERS:
            raise ValueError(f"bias_joint: expected a joint of the paper's numbering, one of {list(JOINT_NUMBERS)} "
                             f"(None: every joint), got {self.bias_joint!r}")
        for name in ("dropout_prob", "outlier_prob"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name}: expected a probability in [0, 1], got {v}")

    @property
    def is_zero(self) -> bool:
        """True when measurements are exact."""
        return (self.uniform_deg == 0 and self.gaussian_deg == 0 and self.bias_deg == 0
                and self.dropout_prob == 0 and self.outlier_prob == 0 and not self.camera
                and self.attitude_std_arcsec == 0 and not self.attitude_outages)

    def attitude_measured(self, t: float) -> bool:
        """Whether the base attitude is measured at time ``t`` s (outside every :attr:`attitude_outages`)."""
        return not any(start <= t < start + duration for start, duration in self.attitude_outages)

    @property
    def bias_rad(self) -> np.ndarray:
        """The constant error of each joint ``(7,)``, rad: :attr:`bias_deg` on :attr:`bias_joint`, or on every joint."""
        bias = np.zeros(N_JOINTS)
        bias[slice(None) if self.bias_joint is None else self.bias_joint - JOINT_NUMBERS[0]] = np.deg2rad(self.bias_deg)
        return bias

    def describe(self) -> str:
        """Short human-readable summary, e.g. ``"uniform ±5°"``."""
        parts = []
        if self.uniform_deg:
            parts.append(f"uniform ±{self.uniform_deg:g}°")
        if self.gaussian_deg:
            parts.append(f"gaussian σ={self.gaussian_deg:g}°")
        if self.bias_deg:
            parts.append(f"bias {self.bias_deg:+g}°" + ("" if self.bias_joint is None else f" on joint {self.bias_joint}"))
        if self.dropout_prob:
            parts.append(f"dropout p={self.dropout_prob:g}")
        if self.outlier_prob:
            parts.append(f"outliers p={self.outlier_prob:g} ±{self.outlier_deg:g}°")
        if self.camera:
            seen = "" if self.camera_range is None else f" within {self.camera_range:g} m"
            parts.append(f"camera {1000 * self.camera_position_std:g} mm / {self.camera_direction_std_deg:g}°{seen}")
        if self.attitude_std_arcsec:
            parts.append(f"attitude σ={self.attitude_std_arcsec:g}″")
        for start, duration in self.attitude_outages:
            parts.append(f"no attitude {start:g}–{start + duration:g} s")
        return ", ".join(parts) if parts else "none"

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


PAPER_MONTECARLO_NOISE = NoiseConfig(uniform_deg=5.0)
"""Section 4.4: uniform [-5°, +5°] on every joint-angle input at every step."""


def draw_joint_errors(config: NoiseConfig, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """One step's joint-angle errors for ``n`` runs: ``(errors (n, 7) rad, valid (n,) bool)``.

    ``valid[i]`` is False where run ``i``'s measurement dropped out. The number of draws
    does not depend on the values, so the stream stays aligned across runs.
    """
    err = np.zeros((n, N_JOINTS))
    if config.uniform_deg:
        err += rng.uniform(-1.0, 1.0, size=(n, N_JOINTS)) * np.deg2rad(config.uniform_deg)
    if config.gaussian_deg:
        err += rng.standard_normal((n, N_JOINTS)) * np.deg2rad(config.gaussian_deg)
    if config.bias_deg:
        err += config.bias_rad
    if config.outlier_prob:
        hit = rng.random((n, N_JOINTS)) < config.outlier_prob
        sign = np.where(rng.random((n, N_JOINTS)) < 0.5, -1.0, 1.0)
        err += hit * sign * np.deg2rad(config.outlier_deg)
    valid = np.ones(n, dtype=bool)
    if config.dropout_prob:
        valid = rng.random(n) >= config.dropout_prob
    return err, valid


ARCSEC = math.pi / (180.0 * 3600.0)
"""One arcsecond, rad."""


def draw_attitude_errors(config: NoiseConfig, rng: np.random.Generator, n: int) -> np.ndarray | None:
    """One step's attitude-sensor errors for ``n`` runs: rotation vectors in the body frame ``(n, 3)`` rad
    (:attr:`NoiseConfig.attitude_std_arcsec` per axis), or ``None`` where the attitude is exact (nothing drawn).
    Drawn for every run of the campaign, so that a shard takes its rows of the same block."""
    if not config.attitude_std_arcsec:
        return None
    return rng.standard_normal((n, 3)) * (config.attitude_std_arcsec * ARCSEC)


def camera_view(config: NoiseConfig, rng: np.random.Generator, state: PlantState, arm: ArmPoseB,
                target_position: np.ndarray, target_direction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A hand camera's view of the target from the *true* state of ``k`` runs: ``(position_E (k, 3) m,
    direction_E (k, 3) unit, seen (k,) bool)``, in the end-effector frame ``E`` (link 8's).

    ``position_E = R_I_Eᵀ (p_T - p_E) + ε_p``, ``direction_E ∝ R_I_Eᵀ d_T + ε_d`` (ε Gaussian,
    ``camera_position_std`` m and ``camera_direction_std_deg`` per axis); ``seen`` where the tip is
    within ``camera_range`` of the target. ``arm``: the B-frame pose of ``state``. The same number of
    draws whatever is seen."""
    R_I_B = quat_to_rotation(state.base_quaternion_wxyz)
    R_I_E = R_I_B @ arm.link_rotations[:, 7]
    p_E = state.base_position + rotate_vector(R_I_B, arm.ee_position)
    k = p_E.shape[0]
    pos = np.einsum("nji,nj->ni", R_I_E, target_position - p_E) + config.camera_position_std * rng.standard_normal((k, 3))
    d = np.einsum("nji,nj->ni", R_I_E, target_direction)
    d = d + math.radians(config.camera_direction_std_deg) * rng.standard_normal((k, 3))
    seen = (np.ones(k, dtype=bool) if config.camera_range is None
            else np.linalg.norm(target_position - p_E, axis=-1) <= config.camera_range)
    return pos, d / np.linalg.norm(d, axis=-1, keepdims=True), seen


def draw_joint_error_rows(config: NoiseConfig, rng: np.random.Generator, n: int, first: int,
                          count: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``first .. first + count - 1`` of :func:`draw_joint_errors` ``(config, rng, n)``, leaving ``rng``
    where that call leaves it: what a shard of a campaign of ``n`` runs sees of the campaign's stream.

    Uniform errors, outliers and dropouts take one 64-bit output per value, so the other rows are
    skipped with the bit generator's ``advance`` (``O(count)`` per step, not ``O(n)``); Gaussian errors
    (the ziggurat takes a varying number of outputs) draw the whole block and keep the rows."""
    if not 0 <= first <= first + count <= n:
        raise ValueError(f"rows: expected 0 <= first <= first + count <= n = {n}, got first={first}, count={count}")
    if config.gaussian_deg:
        err, valid = draw_joint_errors(config, rng, n)
        return err[first:first + count], valid[first:first + count]
    bitgen = rng.bit_generator
    if not hasattr(bitgen, "advance"):
        raise ValueError(f"rng: expected a bit generator that can advance (PCG64), got {type(bitgen).__name__}")

    def rows(width: int, draw: Callable[[tuple[int, ...]], np.ndarray]) -> np.ndarray:
        bitgen.advance(first * width)
        out = draw((count, width) if width > 1 else (count,))
        bitgen.advance((n - first - count) * width)
        return out

    err = np.zeros((count, N_JOINTS))
    if config.uniform_deg:
        err += rows(N_JOINTS, lambda size: rng.uniform(-1.0, 1.0, size=size)) * np.deg2rad(config.uniform_deg)
    if config.bias_deg:
        err += config.bias_rad
    if config.outlier_prob:
        hit = rows(N_JOINTS, rng.random) < config.outlier_prob
        sign = np.where(rows(N_JOINTS, rng.random) < 0.5, -1.0, 1.0)
        err += hit * sign * np.deg2rad(config.outlier_deg)
    valid = np.ones(count, dtype=bool)
    if config.dropout_prob:
        valid = rows(1, rng.random) >= config.dropout_prob
    return err, valid
