"""The validation scenarios (paper Sections 4.3–4.4, plus random starts) and their criteria.

| scenario | starts | measurement error | criterion (default) |
|---|---|---|---|
| ``paper`` | Table 3's two test configurations, Fig. 13's, Section 4.4's | none | every run succeeds (paper: converged after about 23 s, links always > 0.1 m apart) |
| ``montecarlo`` | Section 4.4's start, 1000 runs | uniform ±5° on every joint angle, every step | every run succeeds (paper: all 1000 terminal states in the target zone) |
| ``montecarlo`` with ``--dispersion`` | Section 4.4's start, dispersed start, target and base per run (:mod:`validation.dispersion`) | the same | the same |
| ``random`` | N random collision-free starts (uniform ±π/2, d_min > 0.2 m; ``--starts`` picks another set of :mod:`plant.starts`: ``near-collision``, ``beyond``, ``far``, ``mixed``) | none | success rate ≥ 90 % (the paper's training success rate) |
| ``random-targets`` | N = 500 held-out (start, target) pairs: starts as ``random`` (``--starts`` too), each with a target of the reach domain (:mod:`plant.domain`) from a random collision-free configuration | none | success rate ≥ 97 % (the goal-conditioned policy's figure) |

Every scenario accepts other noise (``--noise-deg`` and the rest of :class:`NoiseConfig`), a
hand camera on top of its joint-angle errors (``--camera``: :class:`CameraOptions`), a noisy or
interrupted attitude sensor (``--attitude-noise-arcsec``, ``--attitude-outage``: :class:`AttitudeOptions`), a
number of runs and a criterion of its own (``--min-success-rate``). A run that collides
never counts as a success.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from plant.batch import EnvConfig, sample_pairs, sample_starts
from plant.domain import DEFAULT_DOMAIN, RANDOM_TARGETS_SUCCESS, TargetSample
from plant.params import PAPER_STARTS, PAPER_TARGET_DIRECTION, PAPER_TARGET_POSITION
from validation.dispersion import DispersedRuns, Dispersion, draw_runs
from validation.noise import PAPER_MONTECARLO_NOISE, NoiseConfig

SCENARIOS = ("paper", "montecarlo", "random", "random-targets")
ALL_SCENARIOS = ("paper", "montecarlo", "random")
"""``--scenario all``: the scenarios of the paper's target, which every controller accepts
(``random-targets`` is asked for by name: a single-target policy refuses its targets)."""
RANDOM_TARGETS_SEED = 30_011
"""``random-targets`` draws its pairs from seed ``RANDOM_TARGETS_SEED + --seed`` (training uses 1 and
10,007, ``ffsm evaluate`` 20,011)."""


@dataclass(frozen=True)
class Scenario:
    """Starts, measurement error and pass criterion of one campaign."""

    name: str
    """``paper``, ``montecarlo`` or ``random``."""
    starts: np.ndarray
    """Start joint angles of joints 2..8, ``(runs, 7)`` rad."""
    labels: tuple[str, ...]
    """One label per run (for tables and plot legends)."""
    noise: NoiseConfig
    """Measurement error of the joint angles."""
    min_success_rate: float
    """The scenario passes when at least this fraction of runs succeeds."""
    description: str
    targets: TargetSample | None = None
    """One target per run (``random-targets``); ``None``: the paper's target for every run."""
    dispersed: DispersedRuns | None = None
    """Per-run targets and base of a dispersed Monte Carlo (``None``: the nominal ones for every run)."""

    @property
    def runs(self) -> int:
        return int(self.starts.shape[0])


PAPER_SCENARIO_STARTS: tuple[str, ...] = ("table3-test1", "table3-test2", "fig13", "sec4.4")
"""The runs of the ``paper`` scenario, in order: keys of :data:`plant.params.PAPER_STARTS`
(``--runs k`` keeps the first ``k``)."""
MONTECARLO_START = "sec4.4"
"""The start of every ``montecarlo`` run (Section 4.4)."""


@dataclass(frozen=True)
class CameraOptions:
    """A hand camera added to a scenario's measurement errors (``ffsm validate --camera``): the
    camera fields of :class:`NoiseConfig`, the joint-angle errors left as they are."""

    position_std: float = 0.005
    """Position noise, m per axis."""
    direction_std_deg: float = 0.2
    """Direction noise, deg per axis."""
    range: float | None = None
    """The camera sees the target within this distance of the tip, m (``None``: always)."""

    def apply(self, noise: NoiseConfig) -> NoiseConfig:
        return replace(noise, camera=True, camera_position_std=self.position_std,
                       camera_direction_std_deg=self.direction_std_deg, camera_range=self.range)


@dataclass(frozen=True)
class AttitudeOptions:
    """The base's attitude sensor made worse than exact (``ffsm validate --attitude-noise-arcsec``,
    ``--attitude-outage``): the attitude fields of :class:`NoiseConfig`, the joint-angle errors left as they are."""

    noise_arcsec: float = 0.0
    """White noise of each measured attitude, arcsec per body axis (:attr:`NoiseConfig.attitude_std_arcsec`)."""
    outages: tuple[tuple[float, float], ...] = ()
    """Windows ``(start, duration)`` s without an attitude (:attr:`NoiseConfig.attitude_outages`)."""

    def apply(self, noise: NoiseConfig) -> NoiseConfig:
        return replace(noise, attitude_std_arcsec=self.noise_arcsec, attitude_outages=self.outages)


def make_scenario(name: str, runs: int | None = None, seed: int = 0, noise: NoiseConfig | None = None,
                  min_success_rate: float | None = None, camera: CameraOptions | None = None,
                  dispersion: Dispersion | None = None, start_set: str = "random",
                  attitude: AttitudeOptions | None = None) -> Scenario:
    """The scenario ``name`` with its defaults, each overridable (``None`` keeps the default);
    ``camera`` adds a hand camera to its (given or default) measurement errors, ``attitude`` the attitude
    sensor's noise and outages; ``dispersion``
    (``montecarlo`` only) draws each run's start, target and base from ``seed``; ``start_set``: the
    start set of the ``random`` and ``random-targets`` scenarios (:data:`plant.starts.START_SETS`;
    the other scenarios have fixed starts)."""
    if dispersion is not None and not dispersion.is_zero and name != "montecarlo":
        raise ValueError(f"dispersion: applies to the montecarlo scenario, not to {name!r}")
    if name == "paper":
        labels = PAPER_SCENARIO_STARTS
        starts = np.array([PAPER_STARTS[k] for k in labels])
        if runs is not None:
            if not 1 <= runs <= len(labels):
                raise ValueError(f"--runs: the paper scenario has {len(labels)} starts, expected 1..{len(labels)}, got {runs}")
            starts, labels = starts[:runs], labels[:runs]
        sc = Scenario(name, starts, labels, NoiseConfig(), 1.0,
                      "Table 3's two test starts, Fig. 13's and Section 4.4's, exact measurements")
    elif name == "montecarlo":
        n = 1000 if runs is None else runs
        if n < 1:
            raise ValueError(f"runs: expected at least 1, got {n}")
        starts = np.tile(PAPER_STARTS[MONTECARLO_START], (n, 1))
        sc = Scenario(name, starts, tuple(f"mc{i}" for i in range(n)), PAPER_MONTECARLO_NOISE, 1.0,
                      "Section 4.4's start, uniform ±5° error on every joint angle at every step")
        if dispersion is not None and not dispersion.is_zero:
            starts, dispersed = draw_runs(dispersion, n, seed, starts[0], np.asarray(PAPER_TARGET_POSITION),
                                          np.asarray(PAPER_TARGET_DIRECTION))
            sc = replace(sc, starts=starts, dispersed=dispersed,
                         description=f"{sc.description}; dispersed: {dispersion.describe()}")
    elif name == "random":
        n = 200 if runs is None else runs
        if n < 1:
            raise ValueError(f"runs: expected at least 1, got {n}")
        q = sample_starts(n, np.random.default_rng(seed), EnvConfig(start_set=start_set))
        what = ("random collision-free starts, uniform in ±π/2 per joint, d_min > 0.2 m" if start_set == "random"
                else f"random starts of the {start_set!r} set (plant.starts)")
        sc = Scenario(name, q, tuple(f"rand{i}" for i in range(n)), NoiseConfig(), 0.9, what)
    elif name == "random-targets":
        n = 500 if runs is None else runs
        if n < 1:
            raise ValueError(f"runs: expected at least 1, got {n}")
        starts, targets = sample_pairs(n, RANDOM_TARGETS_SEED + seed, DEFAULT_DOMAIN, EnvConfig(start_set=start_set))
        sc = Scenario(name, starts, tuple(f"pair{i}" for i in range(n)), NoiseConfig(), RANDOM_TARGETS_SUCCESS,
                      f"held-out {start_set} starts, each with a random target of the reach domain "
                      f"(wrist point within {DEFAULT_DOMAIN.max_share:.1%} of the reach), exact measurements", targets)
    else:
        raise ValueError(f"scenario: expected one of {SCENARIOS}, got {name!r}")
    if noise is not None:
        sc = replace(sc, noise=noise)
    if camera is not None:
        sc = replace(sc, noise=camera.apply(sc.noise))
    if attitude is not None:
        sc = replace(sc, noise=attitude.apply(sc.noise))
    if min_success_rate is not None:
        if not 0.0 <= min_success_rate <= 1.0:
            raise ValueError(f"min_success_rate: expected a fraction in [0, 1], got {min_success_rate}")
        sc = replace(sc, min_success_rate=min_success_rate)
    return sc
