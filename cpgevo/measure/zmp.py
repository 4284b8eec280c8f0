"""The zero-moment point of the cart-table model and the support polygon
(not in the paper: docs/decisions.md, "A ZMP that means something").

A critically damped low-pass of the CoM (``ComFilter``) gives an exact
acceleration, the ZMP ``p = c - (c_z / g) c''`` follows, and
``distance_outside_support`` measures how far it lies outside the support
sole (both soles' hull in double support). The planar walker and the 3-D
fitness both call these.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import oscillator

DT = oscillator.CONTROL_PERIOD_S
# The ZMP's CoM filter and double support (docs/decisions.md, "A ZMP that
# means something"): a 2 Hz critically damped low-pass, the step frequency of
# a 1 s gait cycle, which the robot's servos follow; double support while the
# swing sole is within 5 mm of the floor.
ZMP_FILTER_HZ = 2.0
DOUBLE_SUPPORT_HEIGHT = 0.005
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
