"""The reach domain: the targets a goal-conditioned policy is trained and evaluated for.

A target is a tip point ``p`` and a pointing direction ``d`` in I. Its **wrist point** is
``w = p - L_8 d`` (joint 8, where link 8 starts); its **depth** is the wrist point's share of
the arm's reach, ``|w - s| / R``, with ``s`` the shoulder (joint 2) and ``R = L_2 + ... + L_7``
(2.8 m) the longest distance joint 2 to joint 8, both with the base at its start pose
(Table 3: CoM at (0, 0, 1) m, identity attitude). The paper's target has depth 0.25.

The domain (:class:`ReachDomain`) holds the targets whose wrist point stays within reach when
the base turns by up to ``base_rotation`` about its CoM on the way (the joint motion turns it;
measured median 12–13° for the classical controllers on random targets): that moves the
shoulder by at most ``2 |s - c| sin(θ/2)``, so the domain ends at depth

    max_share = 1 - 2 |s - c| sin(θ/2) / R

(0.938 at the default θ = 12.5°), and no tip or wrist point inside the base's cube grown by one
link radius. Every pointing direction is in the domain: with joints in ±π, collision-free
configurations point every way at every depth (measured).

:func:`sample_targets` draws targets from random collision-free configurations (so each is
reachable: the configuration that reaches it is returned with it) and keeps those inside;
:func:`plant.batch.sample_pairs` pairs them with starts.
The runtime's ``reach`` target domain (:class:`runtime.policy.ReachTarget`) and the env's
``target_sampling="domain"`` both use this module; its JSON is the model file's
``ffsm.target_domain`` (:mod:`plant.model_format`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np

from plant.kinematics import arm_pose_B
from plant.params import DEFAULT_PARAMS, N_JOINTS, PAPER_BASE_POSITION, RobotParams
from plant.starts import START_DISTRIBUTIONS, StartDistribution

DEFAULT_BASE_ROTATION = math.radians(12.5)
"""Base rotation the domain leaves room for, rad: the median base rotation of the classical
controllers (DLS through the barrier, plain DLS) on random targets (12–13°, docs/validation.md)."""

DEPTH_EDGES = (0.70, 0.85, 0.95)
"""Edges of the depth bins that evaluations split success by (wrist point's share of the reach)."""
DEPTH_LABELS = ("< 70 %", "70–85 %", "85–95 %", "> 95 %")
"""Labels of the bins of :data:`DEPTH_EDGES`."""
DOMAIN_SIZES = (0.70, 0.75, 0.80, 0.85, 0.90)
"""Edges (depth) of the smaller domains an evaluation reports its trade-off for, beside its domain's own
(:func:`success_by_domain_size`)."""
RANDOM_TARGETS_SUCCESS = 0.97
"""Success a goal-conditioned policy must reach on held-out (start, target) pairs of its domain (the
``random-targets`` scenario's criterion)."""


def arm_reach(params: RobotParams = DEFAULT_PARAMS) -> tuple[np.ndarray, float, float]:
    """``(shoulder_B (3,), reach, wrist_offset)``: joint 2 in B in the reference configuration, m;
    the longest distance from joint 2 to joint 8 (links 2..7 stretched), m; link 8's length, m."""
    ref = arm_pose_B(np.zeros(N_JOINTS), params).joint_positions
    return ref[1].copy(), float(np.sum(params.lengths[1:7])), float(params.lengths[7])


def max_share_for_rotation(base_rotation: float, params: RobotParams = DEFAULT_PARAMS) -> float:
    """The deepest wrist-point share that stays within reach after the base turns ``base_rotation`` rad."""
    shoulder, reach, _ = arm_reach(params)
    return 1.0 - 2.0 * float(np.linalg.norm(shoulder)) * math.sin(base_rotation / 2.0) / reach


def spec_vector(spec: Mapping[str, Any], key: str) -> tuple[float, float, float]:
    """``spec[key]`` of a target-domain JSON object as 3 finite numbers (every domain kind's vectors)."""
    value = spec.get(key)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.empty(0)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"target domain: {key!r} must be 3 finite numbers, got {value!r}")
    return float(arr[0]), float(arr[1]), float(arr[2])


def _positive(spec: Mapping[str, Any], key: str, high: float = math.inf, allow_zero: bool = False) -> float:
    value = spec.get(key)
    ok = (not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)
          and (value >= 0 if allow_zero else value > 0) and value <= high)
    if not ok:
        rng = f"in {'[0' if allow_zero else '(0'}, {high:.6g}]" if high != math.inf else \
            ("a non-negative number" if allow_zero else "a positive number")
        raise ValueError(f"target domain: {key!r} must be {rng}, got {value!r}")
    return float(value)  # type: ignore[arg-type]


@dataclass(frozen=True)
class ReachDomain:
    """Targets whose wrist point lies within ``max_share`` of the arm's reach from the shoulder,
    with tip and wrist point outside the base's cube grown by ``base_clearance`` (all in I, the
    base at its start pose); any pointing direction. See the module docstring."""

    max_share: float = max_share_for_rotation(DEFAULT_BASE_ROTATION)
    """Deepest wrist-point share of the reach in the domain, in (0, 1]."""
    shoulder: tuple[float, float, float] = tuple(  # type: ignore[assignment]
        float(v) for v in np.add(PAPER_BASE_POSITION, arm_reach()[0]))
    """Joint 2 in I with the base at its start pose, m."""
    reach: float = arm_reach()[1]
    """Longest distance joint 2 to joint 8, m (links 2..7)."""
    wrist_offset: float = arm_reach()[2]
    """Tip to wrist point (link 8's length), m."""
    base_center: tuple[float, float, float] = PAPER_BASE_POSITION
    """The base's CoM at its start pose in I, m (identity attitude)."""
    base_half_size: float = DEFAULT_PARAMS.base_size / 2.0
    """Half the base cube's edge, m."""
    base_clearance: float = DEFAULT_PARAMS.link_radius
    """Tip and wrist point stay this far outside the base cube, m (a link's radius)."""

    kind = "reach"

    def __post_init__(self) -> None:
        if not (0.0 < self.max_share <= 1.0):
            raise ValueError(f"target domain: 'max_share' must be in (0, 1], got {self.max_share!r}")

    # -- JSON (the model file's ffsm.target_domain) ---------------------------------------
    KEYS = ("max_share", "shoulder", "reach", "wrist_offset", "base_center", "base_half_size", "base_clearance")

    @classmethod
    def from_json(cls, spec: Mapping[str, Any]) -> ReachDomain:
        """Parse ``{"kind": "reach", ...}`` (every key required); ``ValueError`` says what is wrong."""
        unknown = sorted(set(spec) - {"kind", *cls.KEYS})
        missing = [k for k in cls.KEYS if k not in spec]
        if unknown or missing:
            raise ValueError(f"target domain: kind 'reach' expects the keys {list(cls.KEYS)}"
                             + (f"; unknown {unknown}" if unknown else "") + (f"; missing {missing}" if missing else ""))
        return cls(_positive(spec, "max_share", 1.0), spec_vector(spec, "shoulder"), _positive(spec, "reach"),
                   _positive(spec, "wrist_offset", allow_zero=True), spec_vector(spec, "base_center"),
                   _positive(spec, "base_half_size", allow_zero=True), _positive(spec, "base_clearance", allow_zero=True))

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "max_share": self.max_share, "shoulder": list(self.shoulder), "reach": self.reach,
                "wrist_offset": self.wrist_offset, "base_center": list(self.base_center),
                "base_half_size": self.base_half_size, "base_clearance": self.base_clearance}

    # -- geometry ---------------------------------------------------------------------------
    @cached_property
    def _shoulder(self) -> np.ndarray:
        return np.asarray(self.shoulder, float)

    @property
    def max_distance(self) -> float:
        """Largest shoulder-to-wrist-point distance in the domain, m."""
        return self.max_share * self.reach

    def wrist_point(self, position: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """``p - L_8 d`` of targets ``(N, 3)`` with unit directions ``(N, 3)``."""
        return np.asarray(position, float) - self.wrist_offset * np.asarray(direction, float)

    def depth(self, position: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The wrist point's share of the reach, ``(N,)`` (unit directions)."""
        return np.linalg.norm(self.wrist_point(position, direction) - self._shoulder, axis=-1) / self.reach

    def _inside_base(self, points: np.ndarray) -> np.ndarray:
        """How deep ``points`` ``(N, 3)`` are inside the grown base cube, m (0 outside)."""
        h = self.base_half_size + self.base_clearance
        return np.maximum(np.min(h - np.abs(points - np.asarray(self.base_center, float)), axis=-1), 0.0)

    def excess(self, position: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(beyond_reach (N,), inside_base (N,))``, m: how far the wrist point is beyond the
        domain's reach, and how deep the tip or wrist point is inside the grown base cube."""
        w = self.wrist_point(position, direction)
        beyond = np.maximum(np.linalg.norm(w - self._shoulder, axis=-1) - self.max_distance, 0.0)
        inside = np.maximum(self._inside_base(np.asarray(position, float)), self._inside_base(w))
        return beyond, inside

    def contains(self, position: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Boolean ``(N,)``: which targets (unit directions) lie in the domain."""
        beyond, inside = self.excess(position, direction)
        return (beyond <= 0.0) & (inside <= 0.0)

    def describe_edge(self) -> str:
        """Where the domain ends, in words (the runtime's refusals end with it)."""
        return (f"the reach domain holds targets whose wrist point (target_position - {self.wrist_offset:g} m × "
                f"target_direction) lies within {self.max_distance:.4g} m ({self.max_share:.1%} of the arm's "
                f"{self.reach:g} m reach) of the shoulder, joint 2 at {[round(v, 6) for v in self.shoulder]} m in I, "
                f"with tip and wrist point outside the base cube (half edge {self.base_half_size:g} m + "
                f"{self.base_clearance:g} m around {list(self.base_center)}); any direction")


def depth_bin(depth: np.ndarray) -> np.ndarray:
    """Index into :data:`DEPTH_LABELS` of each depth ``(N,)``."""
    return np.searchsorted(np.asarray(DEPTH_EDGES), np.asarray(depth, float), side="right")


def success_by_depth(depth: np.ndarray, success: np.ndarray, collision: np.ndarray) -> list[dict[str, Any]]:
    """Per depth bin (:data:`DEPTH_LABELS`) of runs ``(N,)``: ``depth`` (label), ``episodes``,
    ``success_rate``, ``collision_rate`` and ``timeout_rate`` (the rest; ``None`` in an empty bin).
    A run that collided never counts as a success."""
    bins = depth_bin(depth)
    return [{"depth": label} | _rates(success, collision, bins == k) for k, label in enumerate(DEPTH_LABELS)]


def _rates(success: np.ndarray, collision: np.ndarray, runs: np.ndarray) -> dict[str, Any]:
    """``episodes``, ``success_rate``, ``collision_rate`` and ``timeout_rate`` of the ``runs`` (a mask) of
    ``(N,)`` outcomes (``None`` without runs); a run that collided never counts as a success."""
    success, collision, runs = np.asarray(success, bool), np.asarray(collision, bool), np.asarray(runs, bool)
    n = int(runs.sum())
    ok, hit = int(np.sum(success[runs] & ~collision[runs])), int(np.sum(collision[runs]))
    return {"episodes": n, "success_rate": ok / n if n else None, "collision_rate": hit / n if n else None,
            "timeout_rate": (n - ok - hit) / n if n else None}


def target_of_configuration(joint_angles: np.ndarray, base_position: tuple[float, float, float] = PAPER_BASE_POSITION,
                            params: RobotParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """Tip point ``(N, 3)`` and pointing ``(N, 3)`` in I of configurations ``(N, 7)``, the base at
    its start pose (CoM at ``base_position``, identity attitude)."""
    pose = arm_pose_B(np.asarray(joint_angles, float), params)
    return pose.ee_position + np.asarray(base_position, float), pose.ee_direction.copy()


@dataclass(frozen=True)
class TargetSample:
    """Targets drawn by :func:`sample_targets`, ``(N, ...)`` each."""

    position: np.ndarray
    """Tip points in I, m."""
    direction: np.ndarray
    """Unit pointing vectors in I."""
    joint_angles: np.ndarray
    """A collision-free configuration that reaches each (base at its start pose), rad."""
    depth: np.ndarray
    """Each target's wrist-point share of the reach."""

    def rows(self, first: int, count: int) -> TargetSample:
        """Targets ``first .. first + count - 1``."""
        s = slice(first, first + count)
        return TargetSample(self.position[s], self.direction[s], self.joint_angles[s], self.depth[s])


def sample_targets(count: int, rng: np.random.Generator, domain: ReachDomain | None = None,
                   configurations: StartDistribution = START_DISTRIBUTIONS["random"],
                   params: RobotParams = DEFAULT_PARAMS) -> TargetSample:
    """``count`` targets from random collision-free configurations (drawn from ``configurations``,
    :mod:`plant.starts`; the ``random`` starts' distribution, uniform ±π/2 with ``d_min > 0.2 m``,
    by default) that lie in ``domain`` (``None``: every such target). Each is reachable: its
    configuration comes with it."""
    qs, ps, ds = [], [], []
    have = 0
    while have < count:
        q = configurations.sample(max(2 * (count - have), 16), rng, params)
        p, d = target_of_configuration(q, domain.base_center if domain else PAPER_BASE_POSITION, params)
        keep = np.ones(len(q), bool) if domain is None else domain.contains(p, d)
        qs.append(q[keep])
        ps.append(p[keep])
        ds.append(d[keep])
        have += int(keep.sum())
    q, p, d = (np.concatenate(x)[:count] for x in (qs, ps, ds))
    return TargetSample(p, d, q, (domain or ReachDomain()).depth(p, d))


DEFAULT_DOMAIN = ReachDomain()
"""The declared domain: room for the default base rotation (:data:`DEFAULT_BASE_ROTATION`)."""


def domain_sizes(domain: ReachDomain) -> tuple[float, ...]:
    """The edges of :data:`DOMAIN_SIZES` inside ``domain``, then ``domain``'s own (ascending)."""
    return tuple(sorted({m for m in DOMAIN_SIZES if m < domain.max_share} | {domain.max_share}))


def random_target_share(max_shares: Sequence[float], domain: ReachDomain = DEFAULT_DOMAIN, count: int = 20_000,
                        seed: int = 0) -> np.ndarray:
    """``(len(max_shares),)``: the share of the targets of ``count`` random collision-free configurations
    (:func:`sample_targets` without a domain) inside ``domain`` ended at each depth of ``max_shares``."""
    drawn = sample_targets(count, np.random.default_rng(seed), params=DEFAULT_PARAMS)
    return np.array([replace(domain, max_share=float(m)).contains(drawn.position, drawn.direction).mean()
                     for m in max_shares])


def success_by_domain_size(depth: np.ndarray, success: np.ndarray, collision: np.ndarray,
                           max_shares: Sequence[float]) -> list[dict[str, Any]]:
    """What a smaller domain would get, for each edge of ``max_shares``: of the runs ``(N,)`` whose
    target lies at most that deep, ``max_share``, ``episodes``, ``success_rate``, ``collision_rate`` and
    ``timeout_rate`` (``None`` where there are none). The pairs of a domain are drawn by rejection from
    random configurations, so those at most ``m`` deep are a sample of the same domain ended at ``m``."""
    depth = np.asarray(depth, float)
    return [{"max_share": float(m)} | _rates(success, collision, depth <= m) for m in max_shares]
