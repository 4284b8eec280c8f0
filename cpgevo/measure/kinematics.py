"""Leg kinematics of the robot's model, shared by every walker (Eqs. 4-6's
joint angles to positions).

``Geometry`` holds the leg chains, link masses and foot size read from the
robot's MJCF (``cpgevo.model.robot``) as float32 constants;
``leg_kinematics`` is the forward kinematics of both legs relative to the
trunk origin with the trunk upright. The planar walker places its feet with
it, the feedback's corrective signs are measured on it, and the 3-D side
reads the same geometry.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import partial
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import gait
from cpgevo.model.robot import Robot, foot_geometry, load_robot

if TYPE_CHECKING:
    from cpgevo.measure.terms import WalkSettings

LEFT, RIGHT = 0, 1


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
