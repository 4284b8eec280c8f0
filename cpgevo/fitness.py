"""The paper's fitness, Eqs. (8)-(13), for whole populations at once.

For a walk of ``T`` scored control steps (after ``warmup_steps`` that let the
oscillator settle)::

    E_v   = mean_t |d_v - v(t)|                 (Eq. 8, per time step)
    E_l   = mean_k |d_l - l_k|                  (Eq. 9, per step taken)
    h     = mean_k min(h_k, h_cap)                  (Eq. 10, per step taken)
    E_lat = mean_t |CoM_y(t) - support_y(t)|    (Eq. 11, the paper's z: lateral)
    E_fwd = mean_t |CoM_x(t) - support_x(t)|    (Eq. 12, the paper's x: forward)
    E_zmp = mean_t dist(ZMP(t), support polygon)  (not in the paper)
    f = w1 E_v + w2 E_l - w3 h + w4 E_lat + w5 E_fwd + w6 E_zmp  (Eq. 13, min.)

where ``h_k`` is Eq. (10)'s running maximum of the swing foot's height while
the trunk is behind its ankle, taken over the swing of step k. Two changes
from the paper, both because the plain form is won by not walking
(docs/decisions.md): the maximum is per step and averaged over the steps (a
walk without a step has ``h = 0``; over the whole run, standing on one leg
with the other lifted wins), and each ``h_k`` is capped at ``h_cap``
(``step_height_cap``, 0.04 m; uncapped, flinging a leg up to the hip outweighs
every other term).
``v(t)`` is the trunk's forward speed, ``l_k`` the forward distance between
successive support feet (a walk without a step has ``E_l = d_l``), CoM offsets
are measured from the support sole's centre. Eqs. (8), (11), (12) are sums in
the paper; they are divided by ``T`` here so that weights do not depend on the
evaluation time. The paper's frame has ``y`` up and ``z`` lateral; ours has
``z`` up (docs/decisions.md).

The sixth term is ours (docs/decisions.md, "A ZMP that means something"): the
cart-table zero-moment point of a low-passed CoM (``walker2d.zmp``), its
distance outside the support sole's rectangle (both soles' hull in double
support), averaged over T. The paper's preset gives it weight 0; the quick and
fast presets use :data:`STABLE_WEIGHTS`. How genes become joint targets (the
joint reading, the crossing rule) is ``FitnessConfig``'s ``walk`` settings.

Invalid walks get ``WORST_FITNESS``: a genome with a non-finite gene or a
walk that becomes non-finite. A foot cannot stay below the floor: the walker
puts it down as soon as it reaches the floor (``walker2d``). Evaluation
memory is O(N): every term is reduced inside the scan.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo import gait, genome, oscillator, walker2d
from cpgevo.errors import ConfigError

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
    """

    n_steps: int = 500
    warmup_steps: int = 100
    speed_filter_s: float = 0.25
    reading: str = gait.DEFAULT_READING
    foot_clearance: float = walker2d.MIN_SOLE_GAP
    zmp_filter_hz: float = walker2d.ZMP_FILTER_HZ
    double_support_height: float = walker2d.DOUBLE_SUPPORT_HEIGHT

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
        try:
            self.walk  # noqa: B018  (validates the walk settings)
        except ConfigError as err:
            raise ConfigError(f"fitness.{err}") from None

    @property
    def walk(self) -> walker2d.WalkSettings:
        return walker2d.WalkSettings(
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


class FitnessResult(NamedTuple):
    """fitness ``[N]`` (minimised) and the terms ``[N, 6]``."""

    fitness: jax.Array
    terms: jax.Array


class _Acc(NamedTuple):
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


def _acc_init() -> _Acc:
    z = jnp.zeros((), jnp.float32)
    return _Acc(z, z, z, z, z, z, z, z, z, jnp.ones((), bool))


def accumulate(
    acc: _Acc, obs: walker2d.WalkerObs, zmp_outside, params: FitnessParams, scored,
    config,
):  # fmt: skip
    """Add one control step's observation and ZMP distance (m) to the running
    sums (if ``scored``)."""
    w = jnp.where(scored, 1.0, 0.0)
    gain = (
        min(walker2d.DT / config.speed_filter_s, 1.0) if config.speed_filter_s else 1.0
    )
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
    return _Acc(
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


def terms_from(acc: _Acc, params: FitnessParams, n_scored: int) -> jax.Array:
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


def _finish(acc: _Acc, params: FitnessParams, config: FitnessConfig, valid):
    terms = terms_from(acc, params, config.n_steps)
    f = combine(terms, params.weights)
    valid = valid & acc.finite & jnp.all(jnp.isfinite(terms)) & jnp.isfinite(f)
    return jnp.where(valid, f, WORST_FITNESS), jnp.where(valid, terms, 0.0)


def _evaluate_one(genes, params: FitnessParams, config: FitnessConfig, osc, geom):
    finite_genes = jnp.all(jnp.isfinite(genes))
    genes = jnp.where(finite_genes, genes, 0.0)
    W, mu = genome.decode(genes)
    walk = config.walk

    def body(carry, t):
        walk_carry, acc = carry
        walk_carry, out = walker2d.walk_step(geom, walk, osc, W, mu, walk_carry)
        scored = t >= config.warmup_steps
        acc = accumulate(acc, out.obs, out.zmp_outside, params, scored, config)
        return (walk_carry, acc), None

    total = config.warmup_steps + config.n_steps
    carry0 = (walker2d.walk_start(geom, walk, mu), _acc_init())
    (_, acc), _ = jax.lax.scan(body, carry0, jnp.arange(total))
    return _finish(acc, params, config, finite_genes)


def score_trajectory(qs, params=None, config=None, robot=None) -> FitnessResult:
    """Fitness of a given joint trajectory ``qs[warmup + T, 12]`` (one walk).

    The walker starts from ``qs[0]``; the first ``config.warmup_steps`` steps
    are walked but not scored. The targets are taken as given (no reading, no
    crossing rule). Returns scalars ``fitness`` and ``terms[6]``.
    """
    config = default_config() if config is None else config
    params = default_params() if params is None else params
    qs = jnp.asarray(qs, jnp.float32)
    total = config.warmup_steps + config.n_steps
    if qs.shape != (total, 12):
        raise ConfigError(f"qs must have shape [{total}, 12], got {qs.shape}")
    geom = walker2d.geometry(robot)
    walk = config.walk

    def body(carry, inputs):
        walker, com_filter, acc = carry
        q, t = inputs
        walker, obs = walker2d.step(geom, walker, q)
        com_filter, _, outside = walker2d.zmp_step(geom, walk, com_filter, obs)
        acc = accumulate(acc, obs, outside, params, t >= config.warmup_steps, config)
        return (walker, com_filter, acc), None

    walker0 = walker2d.init(geom, qs[0])
    com0 = walker0.trunk + walker2d.leg_kinematics(geom, qs[0]).com
    carry0 = (walker0, walker2d.com_filter_init(com0), _acc_init())
    (_, _, acc), _ = jax.lax.scan(body, carry0, (qs, jnp.arange(total)))
    return FitnessResult(*_finish(acc, params, config, jnp.all(jnp.isfinite(qs))))


def evaluate(
    genes: jax.Array,
    params: FitnessParams,
    config: FitnessConfig,
    osc: oscillator.OscillatorParams,
    robot=None,
) -> FitnessResult:
    """Fitness of a population, pure and jittable (no ``jit`` inside).

    Args:
      genes: ``[N, 53]`` (N >= 1).
      params: weights and desired values, shared by the population.
      config: static evaluation settings.
      osc: oscillator params, shared.
      robot: a ``cpgevo.robot.Robot``; default ``cpgevo/assets/humanoid.xml``.

    Returns:
      ``FitnessResult(fitness[N], terms[N, 6])``; invalid walks get
      ``WORST_FITNESS`` and zero terms.
    """
    genes = jnp.asarray(genes, jnp.float32)
    if genes.ndim != 2 or genes.shape[-1] != genome.N_GENES:
        raise ConfigError(f"genes must have shape [N, 53], got {genes.shape}")
    geom = walker2d.geometry(robot)
    walker2d.feet(geom, config.walk)  # a clearance the robot cannot take: here
    f, terms = jax.vmap(lambda g: _evaluate_one(g, params, config, osc, geom))(genes)
    return FitnessResult(fitness=f, terms=terms)


@partial(jax.jit, static_argnums=(2,))
def _evaluate_jit(genes, params, config, osc):
    return evaluate(genes, params, config, osc)


def evaluate_population(genes, config=None, params=None, osc=None) -> FitnessResult:
    """Jitted ``evaluate`` with defaults for every argument but the genes."""
    config = default_config() if config is None else config
    params = default_params() if params is None else params
    osc = oscillator.default_params() if osc is None else osc
    validate_params(params)
    # evaluate() checks the shape while tracing: a ConfigError before compiling.
    return _evaluate_jit(jnp.asarray(genes, jnp.float32), params, config, osc)
