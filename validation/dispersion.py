"""Dispersed Monte Carlo: what varies from run to run besides the joint-angle measurement error.

| quantity | draw (per run) | ``--dispersion`` |
|---|---|---|
| start configuration | each joint uniform in ±``start_deg`` around the nominal start (Section 4.4's), redrawn while ``d_min <= 0.2 m`` (the rule of the random starts) | ``start=DEG`` |
| target point and direction | uniform in a ball of ``target_m`` around the nominal point, direction uniform in a cone of ``target_deg`` around the nominal direction; or, with ``target=domain``, uniform inside the policy's target domain (``single``: its tolerance ball and cone; ``box``: the box and its cone) | ``target=M,DEG`` or ``target=domain`` |
| base mass and principal moments of inertia | each ``× (1 + u)``, ``u`` uniform in ±``mass_pct`` % (mass and the three moments drawn independently) | ``mass=PCT`` |

Everything is drawn from the campaign's seed, one stream per quantity (``SeedSequence([seed, 0x64697370, k])``,
``k`` = 1 start, 2 target, 3 mass), none of them the measurement-error or the camera's stream: switching one
dispersion on leaves the draws of the others, and the measurement errors, as they were.

The controller keeps its nominal model (Table 1's base): a mass dispersion is a model error the
closed loop has to tolerate, as it would be in flight. The plant takes the dispersed base through
:class:`validation.plants.PerRunParamsPlant` (one compiled plant call per run and step: the plant's
kernels take one parameter vector per call, see docs/validation.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from plant.batch import EnvConfig
from plant.collision import min_link_distance
from plant.kinematics import arm_pose_B
from plant.params import DEFAULT_PARAMS, N_JOINTS, RobotParams

_TAG = 0x64697370  # "disp": keeps these streams apart from the others drawn from (seed, k), the camera's
_START, _TARGET, _MASS = 1, 2, 3
"""The keys of the three streams (see the module docstring)."""
MAX_MASS_PCT = 50.0
"""``mass_pct`` must stay below this: a cube's moments must keep the triangle inequality."""


@dataclass(frozen=True)
class Dispersion:
    """What a dispersed Monte Carlo varies per run (zero: nothing; see the module docstring)."""

    start_deg: float = 0.0
    """Half-width of the uniform start dispersion of every joint, deg."""
    target_m: float = 0.0
    """Radius of the ball the target point is drawn in, m."""
    target_deg: float = 0.0
    """Half-angle of the cone the target direction is drawn in, deg."""
    target_domain: dict[str, Any] | None = None
    """A policy's target domain (the JSON of ``ffsm.target_domain``) to draw targets inside, instead of
    ``target_m`` / ``target_deg``."""
    mass_pct: float = 0.0
    """Half-width of the uniform dispersion of the base mass and of each principal moment, %."""

    def __post_init__(self) -> None:
        for name in ("start_deg", "target_m", "target_deg", "mass_pct"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"dispersion {name}: expected a finite value >= 0, got {v}")
        if self.start_deg > 180:
            raise ValueError(f"dispersion start_deg: expected at most 180 deg, got {self.start_deg}")
        if self.target_deg > 180:
            raise ValueError(f"dispersion target_deg: expected at most 180 deg, got {self.target_deg}")
        if self.mass_pct >= MAX_MASS_PCT:
            raise ValueError(f"dispersion mass_pct: expected less than {MAX_MASS_PCT:g} % (the base's moments of "
                             f"inertia must keep the triangle inequality), got {self.mass_pct}")
        if self.target_domain is not None and (self.target_m or self.target_deg):
            raise ValueError("dispersion: give target=domain or target=M,DEG, not both")

    @property
    def is_zero(self) -> bool:
        return not (self.start_deg or self.target_m or self.target_deg or self.mass_pct) and self.target_domain is None

    def describe(self) -> str:
        """Short text, e.g. ``"start ±5°, target in the model's domain, base mass and inertia ±10 %"``."""
        parts = []
        if self.start_deg:
            parts.append(f"start ±{self.start_deg:g}°")
        if self.target_domain is not None:
            parts.append(f"target in the model's {self.target_domain.get('kind')} domain")
        elif self.target_m or self.target_deg:
            parts.append(f"target within {self.target_m:g} m / {self.target_deg:g}°")
        if self.mass_pct:
            parts.append(f"base mass and inertia ±{self.mass_pct:g} %")
        return ", ".join(parts) if parts else "none"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class DispersedRuns:
    """The per-run draws of a dispersed campaign of ``n`` runs."""

    config: Dispersion
    target_position: np.ndarray
    """``(n, 3)`` m, in I."""
    target_direction: np.ndarray
    """``(n, 3)`` unit vectors in I."""
    base_mass: np.ndarray
    """``(n,)`` kg."""
    base_inertia_diag: np.ndarray
    """``(n, 3)`` kg m²."""

    @property
    def varies_params(self) -> bool:
        """The plant's robot parameters differ between runs."""
        return bool(self.config.mass_pct)

    def rows(self, first: int, count: int) -> DispersedRuns:
        """Runs ``first .. first + count - 1`` (a shard)."""
        s = slice(first, first + count)
        return replace(self, target_position=self.target_position[s], target_direction=self.target_direction[s],
                       base_mass=self.base_mass[s], base_inertia_diag=self.base_inertia_diag[s])

    def params(self, base: RobotParams = DEFAULT_PARAMS) -> list[RobotParams]:
        """The robot of each run: ``base`` with its dispersed base mass and inertia."""
        return [replace(base, base_mass=float(m), base_inertia_diag=(float(i[0]), float(i[1]), float(i[2])))
                for m, i in zip(self.base_mass, self.base_inertia_diag, strict=True)]

    def record(self, i: int) -> dict[str, Any]:
        """Run ``i``'s draws, for its record in the report."""
        return {"target_position_m": [float(v) for v in self.target_position[i]],
                "target_direction": [float(v) for v in self.target_direction[i]],
                "base_mass_kg": float(self.base_mass[i]),
                "base_inertia_diag_kgm2": [float(v) for v in self.base_inertia_diag[i]]}


def _stream(seed: int, key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, _TAG, key]))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def in_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """``n`` points uniform in a ball of ``radius`` around the origin, ``(n, 3)``."""
    if radius == 0:
        return np.zeros((n, 3))
    return _unit(rng.standard_normal((n, 3))) * (radius * rng.random(n) ** (1.0 / 3.0))[:, None]


def in_cone(rng: np.random.Generator, n: int, axis: np.ndarray, half_angle: float) -> np.ndarray:
    """``n`` unit vectors uniform on the cap within ``half_angle`` rad of the unit ``axis``, ``(n, 3)``."""
    axis = _unit(np.asarray(axis, float))
    cos_t = 1.0 - rng.random(n) * (1.0 - np.cos(half_angle))
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _unit(np.cross(axis, helper))
    e2 = np.cross(axis, e1)
    sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, None))
    return _unit(cos_t[:, None] * axis + sin_t[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2))


def _targets(config: Dispersion, rng: np.random.Generator, n: int, position: np.ndarray,
             direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dom = config.target_domain
    if dom is None:
        return position + in_ball(rng, n, config.target_m), in_cone(rng, n, direction, np.deg2rad(config.target_deg))
    kind = dom.get("kind")
    if kind == "single":
        p0, d0 = np.asarray(dom["position"], float), np.asarray(dom["direction"], float)
        return p0 + in_ball(rng, n, float(dom["position_tolerance"])), in_cone(rng, n, d0,
                                                                               float(dom["angle_tolerance"]))
    if kind == "box":
        lo, hi = np.asarray(dom["position_low"], float), np.asarray(dom["position_high"], float)
        return lo + rng.random((n, 3)) * (hi - lo), in_cone(rng, n, np.asarray(dom["direction"], float),
                                                            float(dom["max_angle"]))
    if kind == "reach":  # targets of random collision-free configurations inside the reach domain
        from plant.domain import ReachDomain, sample_targets

        drawn = sample_targets(n, rng, ReachDomain.from_json(dom))
        return drawn.position, drawn.direction
    raise ValueError(f"dispersion target=domain: the model's target domain is of kind {kind!r}, which has no "
                     "extent to draw from; give target=M,DEG (a ball in m and a cone in deg) instead")


def _starts(config: Dispersion, rng: np.random.Generator, n: int, nominal: np.ndarray) -> np.ndarray:
    if not config.start_deg:
        return np.tile(nominal, (n, 1))
    half = np.deg2rad(config.start_deg)
    min_distance = EnvConfig().start_min_distance
    out = np.empty((0, N_JOINTS))
    while out.shape[0] < n:
        q = nominal + rng.uniform(-half, half, size=(max(2 * (n - out.shape[0]), 8), N_JOINTS))
        d, _ = min_link_distance(arm_pose_B(q).joint_positions)
        out = np.concatenate((out, q[d > min_distance]))
    return out[:n]


def draw_runs(config: Dispersion, n: int, seed: int, nominal_start: np.ndarray, target_position: np.ndarray,
              target_direction: np.ndarray, base: RobotParams = DEFAULT_PARAMS) -> tuple[np.ndarray, DispersedRuns]:
    """The starts ``(n, 7)`` and the other per-run draws of ``n`` dispersed runs around the nominal
    start ``(7,)`` and target (point ``(3,)``, direction ``(3,)``), from ``seed``."""
    starts = _starts(config, _stream(seed, _START), n, np.asarray(nominal_start, float))
    tp, td = _targets(config, _stream(seed, _TARGET), n, np.asarray(target_position, float),
                      _unit(np.asarray(target_direction, float)))
    rng = _stream(seed, _MASS)
    f = config.mass_pct / 100.0
    mass = base.base_mass * (1.0 + f * rng.uniform(-1.0, 1.0, n))
    inertia = np.asarray(base.base_inertia_diag, float) * (1.0 + f * rng.uniform(-1.0, 1.0, (n, 3)))
    return starts, DispersedRuns(config, tp, td, mass, inertia)


def parse_dispersion(items: list[str]) -> Dispersion:
    """``--dispersion`` values (``start=DEG``, ``target=M,DEG``, ``target=domain``, ``mass=PCT``) as a
    :class:`Dispersion`; ``target=domain`` leaves ``target_domain`` as ``{}`` for the caller to fill with
    the policy's domain. ``ValueError`` names the item and what was expected."""
    kw: dict[str, Any] = {}
    expected = "expected start=DEG, target=M,DEG, target=domain or mass=PCT"
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in ("start", "target", "mass"):
            raise ValueError(f"--dispersion {item!r}: {expected}")
        try:
            if key == "start":
                kw["start_deg"] = float(value)
            elif key == "mass":
                kw["mass_pct"] = float(value)
            elif value == "domain":
                kw["target_domain"] = {}
            else:
                m, sep2, deg = value.partition(",")
                if not sep2:
                    raise ValueError
                kw["target_m"], kw["target_deg"] = float(m), float(deg)
        except ValueError:
            raise ValueError(f"--dispersion {item!r}: {expected} (numbers)") from None
    try:
        return Dispersion(**kw)
    except ValueError as exc:
        raise ValueError(f"--dispersion: {exc}") from None
