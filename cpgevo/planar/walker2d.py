"""The paper's planar kinematic walker (Section III.B, Fig. 4b).

The walker turns the 12 leg joint angles of ``cpgevo.cpg.gait`` into a walking
pattern. Each control step (0.01 s):

1. forward kinematics of both legs from the trunk (the root body), with the
   leg chains, link masses and foot size of ``cpgevo/model/assets/humanoid.xml``
   (``cpgevo.model.robot``): hip roll and ankle roll act in the frontal plane, hip
   pitch, knee and ankle pitch in the sagittal plane, hip yaw is 0;
2. the support foot stays where it was put down (flat, on ``z = 0``) and the
   trunk hangs from it: the trunk stays upright, as in the paper's 2-D model;
3. the other (swing) foot follows from the kinematics; when it comes down to
   the floor while descending, support switches to it and it is put down
   where it touched;
4. the centre of mass follows from the link masses (the arms at zero angles).

The leg kinematics, the ZMP and the fitness terms it reports to are shared
with the 3-D side and live in ``cpgevo.measure``.

The state is a pytree and ``step`` a pure function; ``simulate_walk`` runs a
whole walk for one genome as one ``lax.scan`` and keeps the trajectory, for
plots. ``cpgevo.planar.fitness`` runs the same step and reduces over time instead.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import genome, oscillator
from cpgevo.cpg.controller import Controller

# Defined in cpgevo.measure (shared with the 3-D side); the walker's public
# names too (its geometry, kinematics, ZMP and settings).
from cpgevo.measure.kinematics import (
    LEFT,
    RIGHT,
    Geometry,
    LegKinematics,  # noqa: F401
    feet,
    geometry,
    leg_kinematics,
)
from cpgevo.measure.terms import (
    WalkerObs,
    WalkSettings,
    check_settings,  # noqa: F401
    default_config,
)
from cpgevo.measure.zmp import (  # noqa: F401
    DOUBLE_SUPPORT_HEIGHT,
    GRAVITY,
    ZMP_FILTER_HZ,
    ComFilter,
    com_filter_init,
    com_filter_step,
    distance_outside_support,
    zmp,
)
from cpgevo.model.robot import MIN_SOLE_GAP  # noqa: F401

DT = oscillator.CONTROL_PERIOD_S


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["support", "anchor", "trunk", "swing_z", "n_steps"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class WalkerState:
    """support: 0 left / 1 right; anchor[3]: the support sole's world
    position; trunk[3]: the trunk origin's world position; swing_z: the swing
    sole's height at the last step; n_steps: support switches so far."""

    support: jax.Array
    anchor: jax.Array
    trunk: jax.Array
    swing_z: jax.Array
    n_steps: jax.Array


def init(geom: Geometry, q0) -> WalkerState:
    """Start with the trunk above the origin and the lower foot as support."""
    kin = leg_kinematics(geom, q0)
    support = jnp.where(kin.sole[RIGHT, 2] < kin.sole[LEFT, 2], RIGHT, LEFT)
    sole = kin.sole[support]
    trunk = jnp.array([0.0, 0.0, 0.0], jnp.float32).at[2].set(-sole[2])
    anchor = trunk + sole
    swing = trunk + kin.sole[1 - support]
    return WalkerState(
        support=support.astype(jnp.int32),
        anchor=anchor,
        trunk=trunk,
        swing_z=swing[2],
        n_steps=jnp.zeros((), jnp.int32),
    )


def _pick(pair, index):
    """``pair[index]`` for a leading axis of 2, branch-free."""
    return jnp.where(index == RIGHT, pair[RIGHT], pair[LEFT])


def step(geom: Geometry, state: WalkerState, q) -> tuple[WalkerState, WalkerObs]:
    """One 0.01 s control step for the joint angles ``q[12]``."""
    kin = leg_kinematics(geom, q)
    sup, other = state.support, 1 - state.support
    trunk = state.anchor - _pick(kin.sole, sup)
    swing = trunk + _pick(kin.sole, other)
    # The swing foot comes down: it reaches the floor while descending.
    switched = (swing[2] <= 0.0) & (swing[2] < state.swing_z)
    new_anchor = swing.at[2].set(0.0)
    anchor = jnp.where(switched, new_anchor, state.anchor)
    support = jnp.where(switched, other, sup)
    trunk = jnp.where(switched, anchor - _pick(kin.sole, other), trunk)
    new_swing = trunk + _pick(kin.sole, 1 - support)
    swing_ankle = trunk + _pick(kin.joints[:, 4], 1 - support)
    step_length = jnp.where(switched, new_anchor[0] - state.anchor[0], 0.0)
    obs = WalkerObs(
        trunk=trunk,
        com=trunk + kin.com,
        support=support,
        anchor=anchor,
        swing=new_swing,
        swing_ankle=swing_ankle,
        speed=(trunk[0] - state.trunk[0]) / DT,
        switched=switched,
        step_length=step_length,
        penetration=jnp.where(switched, -swing[2], 0.0),
    )
    new_state = WalkerState(
        support=support,
        anchor=anchor,
        trunk=trunk,
        swing_z=new_swing[2],
        n_steps=state.n_steps + switched.astype(jnp.int32),
    )
    return new_state, obs


class WalkCarry(NamedTuple):
    """What a walk carries from one control step to the next."""

    osc: oscillator.OscillatorState
    walker: WalkerState
    com_filter: ComFilter


class WalkStep(NamedTuple):
    """One control step of a genome's walk: joint targets ``q[12]``, neuron
    outputs ``y[12]``, the walker's ``obs``, the ZMP ``zmp[2]`` (x, y, world)
    and its distance outside the support polygon ``zmp_outside`` (m)."""

    q: jax.Array
    y: jax.Array
    obs: WalkerObs
    zmp: jax.Array
    zmp_outside: jax.Array


def controller(geom: Geometry, settings: WalkSettings, osc_params=None) -> Controller:
    """The gait controller of a walk: the settings' reading, the crossing rule
    with the settings' clearance, ``osc_params`` (default constants if None)."""
    osc = oscillator.default_params() if osc_params is None else osc_params
    return Controller(osc=osc, reading=settings.reading, feet=feet(geom, settings))


def walk_start(geom: Geometry, settings: WalkSettings, mu) -> WalkCarry:
    """The oscillator's start state, the walker standing on its start pose."""
    osc0, q0 = controller(geom, settings).start(mu)
    walker0 = init(geom, q0)
    com0 = walker0.trunk + leg_kinematics(geom, q0).com
    return WalkCarry(osc=osc0, walker=walker0, com_filter=com_filter_init(com0))


def zmp_step(geom: Geometry, settings: WalkSettings, com_filter: ComFilter, obs):
    """The ZMP part of a control step, after the walker's ``obs``: the CoM
    filter advanced, the ZMP ``p[2]`` and its distance outside the support
    polygon (m). Returns ``(com_filter, p, outside)``."""
    com_filter, acc = com_filter_step(com_filter, obs.com, settings.omega)
    p = zmp(com_filter.pos, acc)
    double = obs.swing[2] <= settings.double_support_height
    half = geom.foot_half_size[:2]
    outside = distance_outside_support(p, obs.anchor[:2], obs.swing[:2], double, half)
    return com_filter, p, outside


def walk_step(geom: Geometry, settings: WalkSettings, osc_params, W, mu, carry):
    """One 0.01 s control step: oscillator -> joint targets (reading, crossing
    rule) -> walker -> ZMP. Returns ``(carry, WalkStep)``."""
    osc_state, y, q = controller(geom, settings, osc_params).step(W, mu, carry.osc)
    walker, obs = step(geom, carry.walker, q)
    com_filter, p, outside = zmp_step(geom, settings, carry.com_filter, obs)
    new = WalkCarry(osc=osc_state, walker=walker, com_filter=com_filter)
    return new, WalkStep(q=q, y=y, obs=obs, zmp=p, zmp_outside=outside)


class WalkTrace(NamedTuple):
    """A whole walk of one genome, for plots: per-step arrays ``[T, ...]``.

    q[T, 12] joint targets, y[T, 12] neuron outputs, joints[T, 2, 6, 3] joint
    positions and sole[T, 2, 3] sole centres in the world, the fields of
    ``WalkerObs``, zmp[T, 2] and zmp_outside[T] (``WalkStep``).
    """

    q: jax.Array
    y: jax.Array
    joints: jax.Array
    sole: jax.Array
    obs: WalkerObs
    zmp: jax.Array
    zmp_outside: jax.Array


def simulate_walk(
    genes, n_steps: int = 600, osc=None, robot=None, settings=None
) -> WalkTrace:
    """Walk one genome for ``n_steps`` control steps and keep the trajectory.

    ``settings``: a :class:`WalkSettings` (default: ``WalkSettings()``).
    """
    geom = geometry(robot)
    osc = oscillator.default_params() if osc is None else osc
    settings = WalkSettings() if settings is None else settings
    feet(geom, settings)  # a ConfigError here, not while tracing
    return _simulate_walk(geom, jnp.asarray(genes, jnp.float32), n_steps, osc, settings)


@partial(jax.jit, static_argnums=(0, 2, 4))
def _simulate_walk(geom, genes, n_steps, osc, settings):
    W, mu = genome.decode(genes)

    def body(carry, _):
        carry, out = walk_step(geom, settings, osc, W, mu, carry)
        kin = leg_kinematics(geom, out.q)
        world = carry.walker.trunk
        return carry, WalkTrace(
            q=out.q,
            y=out.y,
            joints=kin.joints + world[None, None, :],
            sole=kin.sole + world[None, :],
            obs=out.obs,
            zmp=out.zmp,
            zmp_outside=out.zmp_outside,
        )

    _, trace = jax.lax.scan(body, walk_start(geom, settings, mu), None, length=n_steps)
    return trace


def forward_distance(genes, config=None) -> np.ndarray:
    """Forward trunk distance (m) on the walker over the scored steps,
    ``[N]``, for ``genes[N, 53]``."""
    config = default_config() if config is None else config
    return np.asarray(_forward_jit(jnp.asarray(genes, jnp.float32), config))


def _forward(genes, config):
    geom = geometry(config.robot)
    osc = oscillator.default_params()
    walk = config.walk

    def one(g):
        W, mu = genome.decode(g)

        def body(carry, _):
            carry, out = walk_step(geom, walk, osc, W, mu, carry)
            return carry, out.obs.trunk[0]

        n = config.warmup_steps + config.n_steps
        _, x = jax.lax.scan(body, walk_start(geom, walk, mu), None, length=n)
        start = x[config.warmup_steps - 1] if config.warmup_steps else 0.0
        return x[-1] - start

    return jax.vmap(one)(genes)


_forward_jit = jax.jit(_forward, static_argnums=(1,))
