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
cart-table zero-moment point of a low-passed CoM (``cpgevo.measure.zmp``), its
distance outside the support sole's rectangle (both soles' hull in double
support), averaged over T. The paper's preset gives it weight 0; the quick and
fast presets use :data:`STABLE_WEIGHTS`. How genes become joint targets (the
joint reading, the crossing rule) is ``FitnessConfig``'s ``walk`` settings.

Invalid walks get ``WORST_FITNESS``: a genome with a non-finite gene or a
walk that becomes non-finite. A foot cannot stay below the floor: the walker
puts it down as soon as it reaches the floor (``walker2d``). Evaluation
memory is O(N): every term is reduced inside the scan. The running sums
(``accumulate``, ``terms_from``, ``combine``) and the settings are in
``cpgevo.measure.terms``, shared with the 3-D fitness; this module walks the
planar walker and reduces.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import gait, genome, oscillator
from cpgevo.errors import ConfigError

# The terms, weights and settings are defined in cpgevo.measure.terms (the 3-D
# fitness shares them) and are this module's public names too.
from cpgevo.measure.terms import (  # noqa: F401
    DEFAULT_WEIGHTS,
    N_TERMS,
    PAPER_WEIGHTS,
    STABLE_WEIGHTS,
    TERM_NAMES,
    WORST_FITNESS,
    FitnessConfig,
    FitnessParams,
    FitnessWeights,
    TermSums,
    accumulate,
    combine,
    default_config,
    default_params,
    init_sums,
    terms_from,
    validate_params,
)
from cpgevo.planar import walker2d


class FitnessResult(NamedTuple):
    """fitness ``[N]`` (minimised) and the terms ``[N, 6]``."""

    fitness: jax.Array
    terms: jax.Array


def _finish(acc: TermSums, params: FitnessParams, config: FitnessConfig, valid):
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
    carry0 = (walker2d.walk_start(geom, walk, mu), init_sums())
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
    geom = walker2d.geometry(config.robot if robot is None else robot)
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
    carry0 = (walker0, walker2d.com_filter_init(com0), init_sums())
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
      robot: a ``cpgevo.model.robot.Robot``; default ``config.robot`` (the
        package's ``cpgevo/model/assets/humanoid.xml`` unless
        ``config.model`` names another).

    Returns:
      ``FitnessResult(fitness[N], terms[N, 6])``; invalid walks get
      ``WORST_FITNESS`` and zero terms.
    """
    genes = jnp.asarray(genes, jnp.float32)
    if genes.ndim != 2 or genes.shape[-1] != genome.N_GENES:
        raise ConfigError(f"genes must have shape [N, 53], got {genes.shape}")
    geom = walker2d.geometry(config.robot if robot is None else robot)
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


class WalkReport(NamedTuple):
    """One genome through the planar walker (``cpgevo walk``): Eq. (13)'s
    fitness with the paper's weights (``WORST_FITNESS`` if not ``valid``), the
    stable weights' fitness, the six terms by name, the whole walk
    (``walker2d.WalkTrace``) with the neuron outputs ``y[T, 12]`` and the
    reading's Eq. (4) angles ``theta[T, 6]``, the control period ``dt`` (s),
    the forward distance (m, None if non-finite) over the scored ``seconds``
    and the steps taken in them."""

    fitness: float
    stable_fitness: float
    terms: dict[str, float]
    valid: bool
    trace: walker2d.WalkTrace
    y: np.ndarray
    theta: np.ndarray
    dt: float
    distance: float | None
    seconds: float
    steps: int


def walk_report(genes, reading: str = gait.DEFAULT_READING, model: str = "",
                joint_map: str = "") -> WalkReport:  # fmt: skip
    """Walk ``genes[53]`` for the default evaluation (warm-up and scored
    steps) with ``reading`` on the robot ``model`` (``joint_map``; ``""`` the
    package's) and report fitness, terms, distance and steps."""
    config = FitnessConfig(reading=reading, model=model, joint_map=joint_map)
    result = evaluate_population(jnp.asarray(genes)[None], config)
    total = config.warmup_steps + config.n_steps
    trace = walker2d.simulate_walk(
        genes, total, robot=config.robot, settings=config.walk
    )
    _, mu = genome.decode(genes)
    y = np.asarray(trace.y)
    theta = np.asarray(gait.oscillator_angles(y, mu, reading))
    obs = trace.obs
    trunk_x = np.asarray(obs.trunk[:, 0])
    distance = float(trunk_x[-1] - trunk_x[config.warmup_steps - 1])
    terms = np.asarray(result.terms[0])
    stable = default_params(weights=STABLE_WEIGHTS)
    f = float(result.fitness[0])
    return WalkReport(
        fitness=f,
        stable_fitness=float(combine(jnp.asarray(terms), stable.weights)),
        terms=dict(zip(TERM_NAMES, map(float, terms), strict=True)),
        valid=f < WORST_FITNESS,
        trace=trace,
        y=y,
        theta=theta,
        dt=oscillator.CONTROL_PERIOD_S,
        distance=distance if np.isfinite(distance) else None,
        seconds=config.n_steps * oscillator.CONTROL_PERIOD_S,
        steps=int(np.asarray(obs.switched)[config.warmup_steps :].sum()),
    )
