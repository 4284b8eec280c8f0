"""The paper's planar kinematic walker (Section III.B, Fig. 4b).

The walker turns the 12 leg joint angles of ``cpgevo.gait`` into a walking
pattern. Each control step (0.01 s):

1. forward kinematics of both legs from the trunk (the root body), with the
   leg chains, link masses and foot size of ``cpgevo/assets/humanoid.xml``
   (``cpgevo.robot``): hip roll and ankle roll act in the frontal plane, hip
   pitch, knee and ankle pitch in the sagittal plane, hip yaw is 0;
2. the support foot stays where it was put down (flat, on ``z = 0``) and the
   trunk hangs from it: the trunk stays upright, as in the paper's 2-D model;
3. the other (swing) foot follows from the kinematics; when it comes down to
   the floor while descending, support switches to it and it is put down
   where it touched;
4. the centre of mass follows from the link masses (the arms at zero angles).

The state is a pytree and ``step`` a pure function; ``simulate_walk`` runs a
whole walk for one genome as one ``lax.scan`` and keeps the trajectory, for
plots. ``cpgevo.fitness`` runs the same step and reduces over time instead.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo import gait, genome, oscillator
from cpgevo.controller import Controller
from cpgevo.errors import ConfigError
from cpgevo.robot import MIN_SOLE_GAP, Robot, foot_geometry, load_robot

DT = oscillator.CONTROL_PERIOD_S
LEFT, RIGHT = 0, 1
# The ZMP's CoM filter and double support (docs/decisions.md, "A ZMP that
# means something"): a 2 Hz critically damped low-pass, the step frequency of
# a 1 s gait cycle, which the robot's servos follow; double support while the
# swing sole is within 5 mm of the floor.
ZMP_FILTER_HZ = 2.0
DOUBLE_SUPPORT_HEIGHT = 0.005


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


def feet(geom: Geometry, settings: WalkSettings) -> gait.FootGeometry:
    """The crossing rule's geometry with the settings' clearance (checked)."""
    return gait.with_min_gap(geom.feet, settings.foot_clearance)


@dataclasses.dataclass(frozen=True, eq=False)
class Geometry:
    """The numbers the walker needs, as float32 numpy constants.

    ``offsets[2, 6, 3]`` and ``axes[2, 6, 3]`` are the leg chains,
    ``sole[2, 3]`` the sole centre from the last joint, ``mass[2, 6]`` and
    ``com[2, 6, 3]`` the links, ``trunk_mass`` / ``trunk_com[3]`` the rest.
    """

    offsets: np.ndarray
    axes: np.ndarray
    sole: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    trunk_mass: float
    trunk_com: np.ndarray
    total_mass: float
    standing_height: float
    foot_half_size: np.ndarray
    feet: gait.FootGeometry


@functools.lru_cache(maxsize=4)
def _geometry_cached(robot: Robot) -> Geometry:
    f32 = partial(np.asarray, dtype=np.float32)
    return Geometry(
        offsets=f32(robot.leg_offsets),
        axes=f32(robot.leg_axes),
        sole=f32(robot.sole_offset),
        mass=f32(robot.link_mass),
        com=f32(robot.link_com),
        trunk_mass=float(robot.trunk_mass),
        trunk_com=f32(robot.trunk_com),
        total_mass=float(robot.total_mass),
        standing_height=float(robot.standing_height),
        foot_half_size=f32(robot.foot_half_size),
        feet=foot_geometry(robot, 0.0),
    )


def geometry(robot: Robot | None = None) -> Geometry:
    """The walker's geometry from ``robot`` (default: the package's robot)."""
    return _geometry_cached(load_robot() if robot is None else robot)


class LegKinematics(NamedTuple):
    """Forward kinematics relative to the trunk origin, trunk upright.

    joints: ``[..., 2, 6, 3]`` joint positions; sole: ``[..., 2, 3]`` sole
    centres; sole_rot: ``[..., 2, 3, 3]`` sole orientations; com: ``[..., 3]``
    the whole robot's centre of mass.
    """

    joints: jax.Array
    sole: jax.Array
    sole_rot: jax.Array
    com: jax.Array


def _axis_rotation(axis: np.ndarray, angle):
    """Rotation matrices ``[..., 3, 3]`` about a constant unit ``axis``."""
    k = np.array(
        [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]],
        np.float32,
    )
    kk = k @ k
    s, c = jnp.sin(angle)[..., None, None], jnp.cos(angle)[..., None, None]
    # Constants with the batch axes made explicit (rank-promotion safe).
    lead = (1,) * (s.ndim - 2)
    eye = np.eye(3, dtype=np.float32).reshape(lead + (3, 3))
    return eye + s * k.reshape(lead + (3, 3)) + (1.0 - c) * kk.reshape(lead + (3, 3))


def _mat(a, b):
    return jnp.einsum("...ij,...jk->...ik", a, b)


def _vec(a, v):
    return jnp.einsum("...ij,...j->...i", a, v)


def leg_kinematics(geom: Geometry, q) -> LegKinematics:
    """Forward kinematics of both legs for joint angles ``q[..., 12]``."""
    q = jnp.asarray(q)
    batch = q.shape[:-1]
    joints, soles, rots = [], [], []
    com_sum = jnp.broadcast_to(geom.trunk_mass * geom.trunk_com, batch + (3,))
    for side in (LEFT, RIGHT):
        pos = jnp.zeros(batch + (3,), jnp.float32)
        rot = jnp.broadcast_to(np.eye(3, dtype=np.float32), batch + (3, 3))
        side_joints = []
        for k in range(6):
            pos = pos + _vec(rot, geom.offsets[side, k])
            rot = _mat(rot, _axis_rotation(geom.axes[side, k], q[..., 6 * side + k]))
            com_sum = com_sum + geom.mass[side, k] * (
                pos + _vec(rot, geom.com[side, k])
            )
            side_joints.append(pos)
        joints.append(jnp.stack(side_joints, axis=-2))
        soles.append(pos + _vec(rot, geom.sole[side]))
        rots.append(rot)
    return LegKinematics(
        joints=jnp.stack(joints, axis=-3),
        sole=jnp.stack(soles, axis=-2),
        sole_rot=jnp.stack(rots, axis=-3),
        com=com_sum / geom.total_mass,
    )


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


# -- the zero-moment point of the cart-table model ------------------------------

GRAVITY = 9.81


class ComFilter(NamedTuple):
    """A critically damped second-order low-pass of the CoM: ``pos[3]``,
    ``vel[3]`` (world, m and m/s)."""

    pos: jax.Array
    vel: jax.Array


def com_filter_init(com) -> ComFilter:
    com = jnp.asarray(com, jnp.float32)
    return ComFilter(pos=com, vel=jnp.zeros_like(com))


def com_filter_step(f: ComFilter, com, omega: float) -> tuple[ComFilter, jax.Array]:
    """One control step of ``c_f'' = omega^2 (c - c_f) - 2 omega c_f'``.

    Returns the new filter and the filtered CoM's acceleration ``[3]`` (m/s^2),
    exact for the filter (no differencing of the walker's CoM, whose speed
    jumps at every touch-down: docs/decisions.md, "A ZMP that means
    something").
    """
    acc = omega**2 * (com - f.pos) - 2.0 * omega * f.vel
    vel = f.vel + DT * acc  # semi-implicit Euler: stable for omega * DT < 2
    return ComFilter(pos=f.pos + DT * vel, vel=vel), acc


def zmp(com, acc):
    """Cart-table ZMP ``p = c - (c_z / g) c''`` on the floor, ``[2]`` (x, y)."""
    return com[:2] - (com[2] / GRAVITY) * acc[:2]


def _box_distance(d, half):
    e = jnp.maximum(jnp.abs(d) - half, 0.0)
    return jnp.sqrt(jnp.sum(e * e, axis=-1))


def distance_outside_support(p, support, other, double, half):
    """How far (m) the point ``p[2]`` lies outside the support polygon.

    ``support[2]`` and ``other[2]`` are the sole centres (the soles are level,
    axis-aligned rectangles of half size ``half[2]``); in double support
    (``double``) the polygon is the convex hull of both rectangles, the
    Minkowski sum of one rectangle and the segment between the centres, so the
    distance is ``f(t) = |q - t d|_box`` minimised over ``t`` in [0, 1]
    (``q = p - support``, ``d = other - support``). ``f^2`` is piecewise
    quadratic in ``t``, its pieces bounded where a coordinate of ``q - t d``
    crosses ``+-half``; the minimum is at a piece boundary, at a corner's
    closest approach, or at an end, so evaluating ``f`` at those candidates is
    exact (no iteration, so no comparison that rounding could flip).
    """
    q = p - support
    d = other - support
    dd = jnp.sum(d * d)
    safe = jnp.where(dd > 0, dd, 1.0)
    # Coordinate crossings: q_i - t d_i = +-half_i.
    ds = jnp.where(d != 0, d, 1.0)
    cross = jnp.concatenate([(q - half) / ds, (q + half) / ds])
    cross = jnp.where(jnp.concatenate([d, d]) != 0, cross, 0.0)
    # Closest approach of the segment to each of the four corners.
    corners = jnp.stack([half * np.array(s, np.float32)
                         for s in ((1, 1), (1, -1), (-1, 1), (-1, -1))])  # fmt: skip
    near = (q[None, :] - corners) @ d / safe
    t = jnp.clip(jnp.concatenate([jnp.array([0.0, 1.0]), cross, near]), 0.0, 1.0)
    hull = jnp.min(_box_distance(q[None, :] - t[:, None] * d[None, :], half[None, :]))
    return jnp.where(double, hull, _box_distance(q, half))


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
