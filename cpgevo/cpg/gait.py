"""Oscillator outputs to the 12 leg joint targets: Eqs. (4)-(6).

Joint angles are differences of neuron pairs, ``theta = mu * (y_a - y_b)``
(Eq. 4; docs/decisions.md, reading note 3). Which hip pair drives pitch and
which drives roll, and which gain gene scales which, is not fixed by Table I
(its hip block is symmetric under relabelling the pairs) and the paper states
it two ways. A :class:`Reading` is that choice as data; :data:`READINGS` names
the ones offered and :data:`DEFAULT_READING` is the one chosen from the
evidence of docs/decisions.md ("The joint reading"). For reading ``section3a`` (the
default)::

    neurons 1-2   left hip roll     gain G51 (hip-x)
    neurons 3-4   left hip pitch    gain G52
    neurons 5-6   right hip roll    gain G51
    neurons 7-8   right hip pitch   gain G52
    neurons 9-10  left knee         gain G53
    neurons 11-12 right knee        gain G53

and reading ``abstract`` (before 2026-12) swaps the two hip pairs and the two
hip gains. Either way the legs map into each other under the leg swap
(1-4 <-> 5-8, 9-10 <-> 11-12), the symmetry of Table I.

Sign conventions (docs/conventions.md, shared with the robot model,
``cpgevo/model/assets/humanoid.xml``):
MuJoCo's world frame (x forward, y left, z up); all pitch joints turn about
``-y`` (positive = swing forward; the knee bends with negative angles), all
roll joints about ``+x``, yaw about ``+z``; both legs use the same axes. A
positive oscillator roll angle means abduction for both legs, so the right
leg's roll joint target is ``-theta``: under the mirror ``y -> -y`` that
relates the legs, roll angles change sign and pitch angles do not.

Knee sign: the Table IV network's knee angles of Eq. (4) are never negative
(neurons 10 and 12 stay silent), so a positive knee theta means flexion and
the knee joint target is ``-theta`` (our knee bends with negative angles).

Joint limits (Section II): hip pitch in [-pi/2, pi/2], hip roll in
[-pi/4, pi/4], knee joint in [-pi/2, 0]. The ankles keep the foot parallel to the
ground (Eqs. 5, 6 for these axes): ``ankle_pitch = -(hip_pitch + knee)``,
``ankle_roll = -hip_roll``; hip yaw is 0.

Feet that cannot cross (docs/decisions.md, "Feet never cross"): given a
:class:`FootGeometry` (read from the robot by ``cpgevo.model.robot``), the hip roll
targets are opened just enough that the two soles' rectangles keep a lateral
gap of at least ``min_gap`` in the frontal plane. With the soles held level
by Eq. (6), a sole's lateral position is exactly
``y = roll_y + sole_y + L_z(pitch, knee) * sin(roll)``, so the correction is
closed-form and exact for every genome.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from cpgevo.errors import ConfigError

LEG_JOINT_NAMES = (
    "l_hip_yaw", "l_hip_roll", "l_hip_pitch", "l_knee", "l_ankle_pitch", "l_ankle_roll",
    "r_hip_yaw", "r_hip_roll", "r_hip_pitch", "r_knee", "r_ankle_pitch", "r_ankle_roll",
)  # fmt: skip
ARM_JOINT_NAMES = (
    "l_shoulder_pitch", "l_shoulder_roll", "r_shoulder_pitch", "r_shoulder_roll",
)  # fmt: skip

# Per-leg index of each joint within a leg's 6 (same for both legs).
HIP_YAW, HIP_ROLL, HIP_PITCH, KNEE, ANKLE_PITCH, ANKLE_ROLL = range(6)

HIP_PITCH_LIMIT = (-np.pi / 2, np.pi / 2)
HIP_ROLL_LIMIT = (-np.pi / 4, np.pi / 4)
KNEE_LIMIT = (-np.pi / 2, 0.0)

# Neuron pairs (flexor, extensor), 0-based: pair n is neurons 2n+1, 2n+2.
PAIRS = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [8, 9], [10, 11]])
# theta's order (what every reading returns): the oscillator's six joints.
THETA_NAMES = (
    "l_hip_pitch", "l_hip_roll", "r_hip_pitch", "r_hip_roll", "l_knee", "r_knee",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Reading:
    """Which neuron pair and gain gene drive each hip joint, and the signs.

    Attributes:
      name: the key in :data:`READINGS`.
      pitch_pair: 0 when hip pitch is neurons 1-2 (left) / 5-6 (right) and
        roll 3-4 / 7-8; 1 for the swap (pitch on 3-4 / 7-8).
      pitch_gain: which gain gene scales hip pitch, 0 = G51, 1 = G52; the
        other one scales hip roll; G53 is always the knee's.
      pitch_sign, roll_sign: +1 or -1 on Eq. (4)'s hip angles.
    """

    name: str
    pitch_pair: int
    pitch_gain: int
    pitch_sign: int = 1
    roll_sign: int = 1

    @property
    def gain_names(self) -> tuple[str, str, str]:
        """What genes 51, 52, 53 scale under this reading."""
        hips = ("hip_pitch", "hip_roll") if self.pitch_gain == 0 else (
            "hip_roll", "hip_pitch")  # fmt: skip
        return (*hips, "knee")


READINGS = {
    # Section III.A: "hip-x, hip-z, and knee" -- neurons 1-2 and G51 = hip-x
    # (roll), 3-4 and G52 = pitch. The chosen default (docs/decisions.md).
    "section3a": Reading("section3a", pitch_pair=1, pitch_gain=1),
    # Pitch on neurons 3-4 as above, but G51 scales pitch.
    "section3a-g51": Reading("section3a-g51", pitch_pair=1, pitch_gain=0),
    # The abstract's gain order ("hip-y, hip-x, knee") with pitch on 1-2: the
    # project's reading until 2026-12, kept for old runs and comparison.
    "abstract": Reading("abstract", pitch_pair=0, pitch_gain=0),
}
DEFAULT_READING = "section3a"


def reading(name: str | Reading) -> Reading:
    """The :class:`Reading` named ``name`` (a ``Reading`` passes through)."""
    if isinstance(name, Reading):
        return name
    if name not in READINGS:
        close = difflib.get_close_matches(str(name), list(READINGS), n=1, cutoff=0.5)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(
            f"unknown joint reading {name!r}{hint}; choose one of {', '.join(READINGS)}"
        )
    return READINGS[name]


def _pair_order(r: Reading) -> tuple[np.ndarray, np.ndarray]:
    """Neuron pairs ``[6, 2]`` and gain index ``[6]`` in ``THETA_NAMES`` order."""
    pitch, roll = (0, 1) if r.pitch_pair == 0 else (1, 0)
    pairs = PAIRS[[pitch, roll, pitch + 2, roll + 2, 4, 5]]
    g_pitch, g_roll = (0, 1) if r.pitch_gain == 0 else (1, 0)
    return pairs, np.array([g_pitch, g_roll, g_pitch, g_roll, 2, 2])


def oscillator_angles(y, mu, reading_: str | Reading = DEFAULT_READING):
    """Eq. (4): the six oscillator joint angles, before limits.

    Args:
      y: neuron outputs ``[..., 12]``.
      mu: gains ``[..., 3]`` (genes 51, 52, 53).
      reading_: a :class:`Reading` or its name.

    Returns:
      ``theta[..., 6]`` in ``THETA_NAMES`` order: left hip pitch, left hip
      roll, right hip pitch, right hip roll, left knee, right knee (rad).
    """
    r = reading(reading_)
    y = jnp.asarray(y)
    mu = jnp.asarray(mu)
    if y.shape[-1:] != (12,):
        raise ConfigError(f"y must have shape [..., 12], got {y.shape}")
    if mu.shape[-1:] != (3,):
        raise ConfigError(f"mu must have shape [..., 3], got {mu.shape}")
    pairs, gain_index = _pair_order(r)
    signs = np.array(
        [r.pitch_sign, r.roll_sign, r.pitch_sign, r.roll_sign, 1, 1], np.float32
    )
    diff = y[..., pairs[:, 0]] - y[..., pairs[:, 1]]
    diff = diff * signs.reshape((1,) * (diff.ndim - 1) + (6,))
    gains = mu[..., gain_index]
    # Broadcast explicitly (numpy rules: missing leading axes), rank-promotion safe.
    gains = jnp.expand_dims(gains, tuple(range(max(diff.ndim - gains.ndim, 0))))
    diff = jnp.expand_dims(diff, tuple(range(max(gains.ndim - diff.ndim, 0))))
    return gains * diff


class FootGeometry(NamedTuple):
    """What the crossing rule needs of the legs (m, per side: 0 left, 1 right).

    roll_y[2]: lateral position of the hip roll joint (from the root body);
    sole_y[2]: lateral offset of the sole centre from the ankle roll joint;
    half_width: the sole rectangle's lateral half size; thigh[2] and shank[2]:
    the (x, z) offsets hip pitch -> knee and knee -> ankle pitch; drop: the
    z offsets that do not turn with pitch (roll -> pitch and ankle pitch ->
    ankle roll joints, summed); min_gap: the smallest lateral gap allowed
    between the two soles' rectangles.
    """

    roll_y: np.ndarray
    sole_y: np.ndarray
    half_width: float
    thigh: np.ndarray
    shank: np.ndarray
    drop: float
    min_gap: float


def standing_gap(feet: FootGeometry) -> float:
    """Lateral gap (m) between the soles with every joint at 0."""
    y = np.asarray(feet.roll_y) + np.asarray(feet.sole_y)
    return float(y[0] - y[1] - 2 * feet.half_width)


def with_min_gap(feet: FootGeometry, min_gap: float) -> FootGeometry:
    """``feet`` keeping the soles ``min_gap`` (m) apart; ConfigError unless
    ``0 <= min_gap <`` the standing gap (above it no gait could stand)."""
    standing = standing_gap(feet)
    if not (np.isfinite(min_gap) and 0 <= min_gap < standing):
        raise ConfigError(
            f"foot_clearance must be in [0, {standing:.4f}) m (the standing gap "
            f"between the soles), got {min_gap}"
        )
    return feet._replace(min_gap=np.float32(min_gap))


def leg_drop(feet: FootGeometry, hip_pitch, knee):
    """``L_z``: depth of the ankle roll joint below the hip roll joint (m) with
    the leg unrolled, for pitch about ``-y`` (positive swings forward)."""
    s1, c1 = jnp.sin(hip_pitch), jnp.cos(hip_pitch)
    s2, c2 = jnp.sin(hip_pitch + knee), jnp.cos(hip_pitch + knee)
    z = feet.drop + (feet.thigh[0] * s1 + feet.thigh[1] * c1)
    z = z + (feet.shank[0] * s2 + feet.shank[1] * c2)
    return -z


def sole_y(feet: FootGeometry, side: int, hip_roll, hip_pitch, knee):
    """Lateral position of a level sole's centre from the root body (m)."""
    drop = leg_drop(feet, hip_pitch, knee)
    return feet.roll_y[side] + feet.sole_y[side] + drop * jnp.sin(hip_roll)


def sole_gap(feet: FootGeometry, q):
    """Lateral gap (m) between the two soles' rectangles for targets
    ``q[..., 12]``; negative when they overlap."""
    left = sole_y(feet, 0, q[..., HIP_ROLL], q[..., HIP_PITCH], q[..., KNEE])
    right = sole_y(
        feet, 1, q[..., 6 + HIP_ROLL], q[..., 6 + HIP_PITCH], q[..., 6 + KNEE]
    )
    return (left - feet.half_width) - (right + feet.half_width)


def _open_hips(feet: FootGeometry, l_roll, l_drop, r_roll, r_drop, deficit):
    """Roll angles that close a lateral ``deficit`` (m), half on each leg and
    what one leg cannot take (limit, folded leg) on the other."""
    limit = np.float32(np.sin(HIP_ROLL_LIMIT[1]))
    tiny = 1e-4

    def move(s, drop, dy):
        # y changes by drop * d(sin roll): solve for sin roll, within limits.
        ok = jnp.abs(drop) > tiny
        step = dy / jnp.where(ok, drop, 1.0)
        s_new = jnp.where(ok, jnp.clip(s + step, -limit, limit), s)
        return s_new, drop * (s_new - s)

    half = 0.5 * deficit
    l_sin, l_done = move(jnp.sin(l_roll), l_drop, half)
    r_sin, r_done = move(jnp.sin(r_roll), r_drop, -half)
    # The left sole moves +y, the right -y: each takes the other's shortfall.
    l_sin, _ = move(l_sin, l_drop, half + r_done)
    r_sin, _ = move(r_sin, r_drop, -(half - l_done))
    return jnp.arcsin(l_sin), jnp.arcsin(r_sin)


def _leg(hip_pitch, hip_roll, knee_flexion):
    hip_pitch = jnp.clip(hip_pitch, *HIP_PITCH_LIMIT)
    hip_roll = jnp.clip(hip_roll, *HIP_ROLL_LIMIT)
    knee = jnp.clip(-knee_flexion, *KNEE_LIMIT)
    return hip_pitch, hip_roll, knee


def _joints(hip_pitch, hip_roll, knee):
    ankle_pitch = -(hip_pitch + knee)  # Eq. (5): sole parallel to the ground
    ankle_roll = -hip_roll  # Eq. (6)
    hip_yaw = jnp.zeros_like(hip_pitch)
    return [hip_yaw, hip_roll, hip_pitch, knee, ankle_pitch, ankle_roll]


def leg_targets(
    y, mu, reading_: str | Reading = DEFAULT_READING, feet: FootGeometry | None = None
):
    """Eqs. (4)-(6): neuron outputs to the 12 leg joint targets.

    Args:
      y: neuron outputs ``[..., 12]``.
      mu: gains ``[..., 3]``.
      reading_: a :class:`Reading` or its name.
      feet: with a :class:`FootGeometry`, the hip roll targets are opened so
        that the soles keep ``feet.min_gap`` apart (module docstring); None
        leaves them as Eq. (4) gives them.

    Returns:
      ``q[..., 12]`` in ``LEG_JOINT_NAMES`` order, in the model's joint
      coordinates (rad), limits applied.
    """
    return angle_targets(oscillator_angles(y, mu, reading_), feet)


def angle_targets(theta, feet: FootGeometry | None = None):
    """Eqs. (4)-(6) from the angles on: ``theta[..., 6]`` (``THETA_NAMES``,
    what :func:`oscillator_angles` returns) to the 12 leg joint targets, as
    :func:`leg_targets` (limits, foot-flat ankles, the crossing rule)."""
    l_pitch, l_roll, l_knee = _leg(theta[..., 0], theta[..., 1], theta[..., 4])
    # Mirror for the right leg: its roll joint turns the other way (docstring).
    r_pitch, r_roll, r_knee = _leg(theta[..., 2], -theta[..., 3], theta[..., 5])
    if feet is not None:
        l_drop = leg_drop(feet, l_pitch, l_knee)
        r_drop = leg_drop(feet, r_pitch, r_knee)
        gap = (
            feet.roll_y[0] + feet.sole_y[0] + l_drop * jnp.sin(l_roll)
            - feet.roll_y[1] - feet.sole_y[1] - r_drop * jnp.sin(r_roll)
            - 2.0 * feet.half_width
        )  # fmt: skip
        deficit = feet.min_gap - gap
        l_new, r_new = _open_hips(feet, l_roll, l_drop, r_roll, r_drop, deficit)
        crossing = deficit > 0
        l_roll = jnp.where(crossing, l_new, l_roll)
        r_roll = jnp.where(crossing, r_new, r_roll)
    left = _joints(l_pitch, l_roll, l_knee)
    right = _joints(r_pitch, r_roll, r_knee)
    return jnp.stack(left + right, axis=-1)
