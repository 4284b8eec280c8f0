"""The fitness terms of Eqs. (8)-(13) and the ZMP term, as running sums that
every walker feeds one control step at a time, and the settings they need.

A walker (the planar one, ``cpgevo.planar.walker2d``, or the 3-D robot's
observations, ``cpgevo.body.fitness3d``) reports a ``WalkerObs`` per control
step; ``accumulate`` adds it to ``TermSums``; ``terms_from`` turns the sums
into the six terms and ``combine`` into Eq. (13)'s fitness. The formulas and
the paper's changes are documented in ``cpgevo.planar.fitness``.
``FitnessConfig`` (static) and ``FitnessParams`` (a pytree: weights, d_v, d_l,
the step-height cap) are the run's ``[fitness]`` section; ``WalkSettings`` how
genes become a walk beyond the oscillator (joint reading, crossing rule, the
ZMP filter).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import gait, oscillator
from cpgevo.errors import ConfigError
from cpgevo.measure.zmp import DOUBLE_SUPPORT_HEIGHT, ZMP_FILTER_HZ
from cpgevo.model.robot import MIN_SOLE_GAP, Robot, load_robot

DT = oscillator.CONTROL_PERIOD_S

TERM_NAMES = (
    "speed_error",
    "step_length_error",
    "step_height",
    "com_lateral",
    "com_forward",
    "zmp_outside",
)
N_TERMS = len(TERM_NAMES)
PAPER_WEIGHTS = (0.2, 0.3, 0.2, 0.2, 0.1, 0.0)  # Table III; no ZMP term
# Table III plus the ZMP term (docs/results.md, "The stable fitness").
STABLE_WEIGHTS = (0.2, 0.3, 0.2, 0.2, 0.1, 0.5)
DEFAULT_WEIGHTS = PAPER_WEIGHTS
WORST_FITNESS = 1.0e6


@dataclasses.dataclass(frozen=True)
class WalkSettings:
    """How genes become a walk beyond the oscillator (hashable, static).

    Attributes:
      reading: the joint reading, a name in ``gait.READINGS``.
      foot_clearance: smallest lateral gap (m) between the soles that the
        crossing rule keeps (``gait.leg_targets``); part of the robot's
        physics, in every preset.
      zmp_filter_hz: natural frequency (Hz) of the CoM filter behind the ZMP.
      double_support_height: the swing sole counts as down below this (m).
    """

    reading: str = gait.DEFAULT_READING
    foot_clearance: float = MIN_SOLE_GAP
    zmp_filter_hz: float = ZMP_FILTER_HZ
    double_support_height: float = DOUBLE_SUPPORT_HEIGHT
    model: str = ""
    joint_map: str = ""
    timestep: float = 0.0
    iterations: int = 0
    ls_iterations: int = 0

    def __post_init__(self):
        check_settings(self.reading, self.foot_clearance, self.zmp_filter_hz,
                       self.double_support_height)  # fmt: skip

    @property
    def omega(self) -> float:
        return 2.0 * np.pi * self.zmp_filter_hz


def check_settings(reading, foot_clearance, zmp_filter_hz, double_support_height):
    """ConfigError for a bad reading name or out-of-range walk settings."""
    try:
        gait.reading(reading)
    except ConfigError as err:
        raise ConfigError(f"reading: {err}") from None
    if not (isinstance(foot_clearance, int | float) and foot_clearance >= 0):
        raise ConfigError(f"foot_clearance must be >= 0 m, got {foot_clearance!r}")
    # Semi-implicit Euler needs omega * DT < 2 (com_filter_step).
    top = 1.0 / (np.pi * DT)
    if not (isinstance(zmp_filter_hz, int | float) and 0 < zmp_filter_hz < top):
        raise ConfigError(
            f"zmp_filter_hz must be in (0, {top:.0f}) Hz, got {zmp_filter_hz!r}"
        )
    if not (isinstance(double_support_height, int | float)
            and double_support_height >= 0):  # fmt: skip
        raise ConfigError(
            f"double_support_height must be >= 0 m, got {double_support_height!r}"
        )


class WalkerObs(NamedTuple):
    """What one control step shows (world frame, metres, m/s).

    trunk[3], com[3], support (int), anchor[3] (support sole), swing[3]
    (swing sole), swing_ankle[3], speed (forward trunk speed), switched
    (support changed this step), step_length (forward distance between the
    old and the new support foot, 0 when no switch).
    """

    trunk: jax.Array
    com: jax.Array
    support: jax.Array
    anchor: jax.Array
    swing: jax.Array
    swing_ankle: jax.Array
    speed: jax.Array
    switched: jax.Array
    step_length: jax.Array
    penetration: jax.Array


@dataclasses.dataclass(frozen=True)
class FitnessConfig:
    """Static settings of an evaluation (hashable: a ``jit`` static argument).

    Attributes:
      n_steps: scored control steps T (0.01 s each); 500 = 5 s, about 5 gait
        cycles of the default oscillator.
      warmup_steps: control steps walked before scoring starts (the
        oscillator's start-up transient, about one gait cycle).
      speed_filter_s: time constant (s) of the first-order low-pass filter
        that turns the trunk's step-to-step speed into Eq. (8)'s v(t); 0 uses
        the raw speed.
      reading, foot_clearance, zmp_filter_hz, double_support_height: the
        walk settings (``walker2d.WalkSettings``, which documents them).
      model, joint_map: the robot walked (beyond the paper): an MJCF file and
        its joint map (``cpgevo.model.jointmap``, docs/robots.md); ``""`` for
        the package's robot, and for the model's own map (or none).
      timestep, iterations, ls_iterations: the 3-D walks' physics step (s)
        and CG solver and line-search iterations; 0 (the default) for the
        model's own ``<option>`` (``humanoid.HumanoidConfig.resolved``).
    """

    n_steps: int = 500
    warmup_steps: int = 100
    speed_filter_s: float = 0.25
    reading: str = gait.DEFAULT_READING
    foot_clearance: float = MIN_SOLE_GAP
    zmp_filter_hz: float = ZMP_FILTER_HZ
    double_support_height: float = DOUBLE_SUPPORT_HEIGHT
    model: str = ""
    joint_map: str = ""
    timestep: float = 0.0
    iterations: int = 0
    ls_iterations: int = 0

    def __post_init__(self):
        for name in ("n_steps", "warmup_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ConfigError(f"fitness.{name} must be an integer, got {value!r}")
        if self.n_steps < 1:
            raise ConfigError(f"fitness.n_steps must be at least 1, got {self.n_steps}")
        if not (np.isfinite(self.speed_filter_s) and self.speed_filter_s >= 0):
            raise ConfigError(
                f"fitness.speed_filter_s must be >= 0, got {self.speed_filter_s}"
            )
        if self.warmup_steps < 0:
            raise ConfigError(
                f"fitness.warmup_steps must be >= 0, got {self.warmup_steps}"
            )
        if not (np.isfinite(self.timestep) and self.timestep >= 0):
            raise ConfigError(f"fitness.timestep must be >= 0 s, got {self.timestep}")
        for name in ("iterations", "ls_iterations"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(
                    f"fitness.{name} must be an integer >= 0 (0: the model's own), "
                    f"got {value!r}"
                )
        try:
            self.walk  # noqa: B018  (validates the walk settings)
        except ConfigError as err:
            raise ConfigError(f"fitness.{err}") from None

    @property
    def robot(self) -> Robot:
        """The robot walked (``robot.load_robot`` of ``model``, ``joint_map``)."""
        return load_robot(self.model or None, self.joint_map or None)

    @property
    def walk(self) -> WalkSettings:
        return WalkSettings(
            reading=self.reading,
            foot_clearance=self.foot_clearance,
            zmp_filter_hz=self.zmp_filter_hz,
            double_support_height=self.double_support_height,
        )


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["weights", "desired_speed", "desired_step_length", "step_height_cap"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class FitnessParams:
    """The numbers a sweep varies (a pytree: vmap over it).

    weights: ``[6]``, Eq. (13)'s w1..w5 and the ZMP term's w6, in
      ``TERM_NAMES`` order.
    desired_speed: d_v (m/s). desired_step_length: d_l (m).
    step_height_cap: the step height (m) above which h earns nothing more.
    """

    weights: jax.Array
    desired_speed: jax.Array
    desired_step_length: jax.Array
    step_height_cap: jax.Array

    def replace(self, **changes) -> FitnessParams:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class FitnessWeights:
    """The config form of :class:`FitnessParams` (frozen, hashable, JSON-able):
    a run config's ``[fitness_params]`` and a sweep member's overrides.

    The one place for the defaults: Table III's weights (ZMP weight 0),
    d_v = 0.1 m/s, d_l = 0.05 m, h_cap = 0.04 m (docs/decisions.md). Two steps
    per gait cycle of about 0.96 s at 0.05 m each is 0.104 m/s, so the two
    targets agree for the default oscillator.

    Attributes:
        weights: w_1..w_5 of Eq. (13) and w_6 of the ZMP term, in
            ``TERM_NAMES`` order.
        desired_speed: d_v of Eq. (8), m/s.
        desired_step_length: d_l of Eq. (9), m.
        step_height_cap: step height h (m) above which Eq. (10) earns no more.
    """

    weights: tuple[float, ...] = DEFAULT_WEIGHTS
    desired_speed: float = 0.1
    desired_step_length: float = 0.05
    step_height_cap: float = 0.04

    def validate(self, where: str = "fitness_params") -> None:
        """Raises ``ConfigError`` naming ``where.field``."""
        if not isinstance(self.weights, tuple):  # hashable: a jit static argument
            raise ConfigError(f"{where}.weights must be a tuple, got {self.weights!r}")
        if len(self.weights) != N_TERMS:
            raise ConfigError(
                f"{where}.weights must have {N_TERMS} numbers, got {len(self.weights)}"
            )
        _check_values(
            f"{where}.",
            np.asarray(self.weights, np.float64),
            *(getattr(self, n) for n in _DESIRED),
        )

    def to_params(self) -> FitnessParams:
        """The float32 pytree the evaluation takes (validated)."""
        params = FitnessParams(
            **{
                f.name: jnp.asarray(getattr(self, f.name), jnp.float32)
                for f in dataclasses.fields(self)
            }
        )
        validate_params(params)
        return params


_DESIRED = ("desired_speed", "desired_step_length", "step_height_cap")


def default_config() -> FitnessConfig:
    return FitnessConfig()


def default_params(**changes) -> FitnessParams:
    """``FitnessWeights(**changes).to_params()``: the defaults of
    :class:`FitnessWeights` with any of its fields changed."""
    return dataclasses.replace(FitnessWeights(), **changes).to_params()


def _check_values(where, weights, *desired) -> None:
    if not np.all(np.isfinite(weights)):
        raise ConfigError(f"{where}weights must be finite, got {weights}")
    for name, value in zip(_DESIRED, desired, strict=True):
        if not (np.all(np.isfinite(value)) and np.all(np.asarray(value) >= 0)):
            raise ConfigError(f"{where}{name} must be finite and >= 0, got {value}")


def validate_params(params: FitnessParams) -> None:
    """Raises ``ConfigError`` for non-finite, negative or mis-shaped params
    (eager only)."""
    try:
        weights = np.asarray(params.weights)
        desired = [np.asarray(getattr(params, n)) for n in _DESIRED]
    except jax.errors.TracerArrayConversionError:
        return
    if weights.shape[-1:] != (N_TERMS,):
        raise ConfigError(
            f"fitness weights must have {N_TERMS} entries ({', '.join(TERM_NAMES)}), "
            f"got shape {weights.shape}"
        )
    _check_values("fitness ", weights, *desired)


class TermSums(NamedTuple):
    """The running sums of the terms over a walk (scalars)."""

    speed: jax.Array  # the low-pass filtered trunk speed v(t)
    speed_error: jax.Array
    step_error: jax.Array
    n_steps: jax.Array
    swing_height: jax.Array  # running maximum over the current swing
    height: jax.Array  # sum over steps of the capped swing maxima
    com_lateral: jax.Array
    com_forward: jax.Array
    zmp_outside: jax.Array
    finite: jax.Array


def init_sums() -> TermSums:
    z = jnp.zeros((), jnp.float32)
    return TermSums(z, z, z, z, z, z, z, z, z, jnp.ones((), bool))


def accumulate(
    acc: TermSums, obs: WalkerObs, zmp_outside, params: FitnessParams, scored,
    config,
):  # fmt: skip
    """Add one control step's observation and ZMP distance (m) to the running
    sums (if ``scored``)."""
    w = jnp.where(scored, 1.0, 0.0)
    gain = min(DT / config.speed_filter_s, 1.0) if config.speed_filter_s else 1.0
    speed = acc.speed + gain * (obs.speed - acc.speed)
    step_w = jnp.where(scored & obs.switched, 1.0, 0.0)
    # Eq. (10) over the swing that ends now; obs.swing is already the next swing
    # foot when support switched, so its height counts for the next step.
    behind = obs.trunk[0] < obs.swing_ankle[0]
    height_now = jnp.where(behind, obs.swing[2], 0.0)
    step_height = jnp.minimum(acc.swing_height, params.step_height_cap)
    swing_height = jnp.where(
        obs.switched, height_now, jnp.maximum(acc.swing_height, height_now)
    )
    return TermSums(
        speed=speed,
        speed_error=acc.speed_error + w * jnp.abs(params.desired_speed - speed),
        step_error=acc.step_error
        + step_w * jnp.abs(params.desired_step_length - obs.step_length),
        n_steps=acc.n_steps + step_w,
        swing_height=swing_height,
        height=acc.height + step_w * step_height,
        com_lateral=acc.com_lateral + w * jnp.abs(obs.com[1] - obs.anchor[1]),
        com_forward=acc.com_forward + w * jnp.abs(obs.com[0] - obs.anchor[0]),
        zmp_outside=acc.zmp_outside + w * zmp_outside,
        finite=acc.finite & jnp.all(jnp.isfinite(obs.trunk)),
    )


def terms_from(acc: TermSums, params: FitnessParams, n_scored: int) -> jax.Array:
    """The terms ``[6]`` from the running sums."""
    took_steps = acc.n_steps > 0
    per_step = 1.0 / jnp.maximum(acc.n_steps, 1.0)
    step_error = jnp.where(
        took_steps, acc.step_error * per_step, jnp.abs(params.desired_step_length)
    )
    return jnp.stack(
        [
            acc.speed_error / n_scored,
            step_error,
            acc.height * per_step,
            acc.com_lateral / n_scored,
            acc.com_forward / n_scored,
            acc.zmp_outside / n_scored,
        ]
    )


def combine(terms: jax.Array, weights: jax.Array) -> jax.Array:
    """Eq. (13) and the ZMP term: ``w1 E_v + w2 E_l - w3 h + w4 E_lat + w5 E_fwd
    + w6 E_zmp``."""
    signs = jnp.array([1.0, 1.0, -1.0, 1.0, 1.0, 1.0], jnp.float32)
    return jnp.sum(terms * (weights * signs), axis=-1)
