"""Sensory feedback into the oscillator's tonic input (beyond the paper).

The paper's tonic input S_i is a constant; its future work is sensory
feedback. Here the trunk IMU's tilt and rate feed chosen neuron pairs::

    S_i(t) = tonic + sum over terms (signal, joint, gain) of
             +-gain * c_joint * signal(t - 0.01 s)   on joint's pair (a: +, b: -)

* ``signal``: ``roll``, ``pitch`` (rad, ``humanoid.quat_to_tilt``: roll > 0
  leans right, pitch > 0 forward) or ``roll_rate``, ``pitch_rate`` (rad/s,
  the gyro's x and y), measured over the last control cycle.
* ``joint``: ``hip_roll`` (roll signals) or ``hip_pitch`` (pitch signals):
  the reading's neuron pair of that joint in both legs. Feeding a pair
  ``+u`` / ``-u`` shifts its Eq. (4) angle ``mu (y_a - y_b)`` toward ``+u``.
* ``gain`` >= 0 (tonic units per rad or rad/s). Its sign is not the user's:
  ``c_joint`` is the *corrective* sign, computed from the robot's legs
  (:func:`corrective_signs`): the direction of the joint-space shift (through
  Eqs. 4-6, foot-flat ankles included) that moves the CoM back over the feet
  against the lean (a lean right moves the CoM left of the soles' centre, a
  forward lean moves it back).

The planar walker has no dynamics: its trunk never tilts, so every feedback
signal is zero there and the planar fitness is unchanged by feedback. A
:class:`FeedbackConfig` is part of ``humanoid.HumanoidConfig`` (hashable).
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from cpgevo import gait
from cpgevo.errors import ConfigError

SIGNALS = ("roll", "roll_rate", "pitch", "pitch_rate")
JOINTS = ("hip_roll", "hip_pitch")
PLANE = {"roll": "hip_roll", "roll_rate": "hip_roll",
         "pitch": "hip_pitch", "pitch_rate": "hip_pitch"}  # fmt: skip
# Largest signals the oscillator is checked against (validate): a fall.
SIGNAL_BOUND = {"roll": 1.0, "pitch": 1.0, "roll_rate": 10.0, "pitch_rate": 10.0}


@dataclasses.dataclass(frozen=True)
class FeedbackConfig:
    """Feedback terms ``((signal, joint, gain), ...)``; empty = none (the
    paper)."""

    terms: tuple[tuple[str, str, float], ...] = ()

    def __post_init__(self):
        for term in self.terms:
            if not (isinstance(term, tuple) and len(term) == 3):
                raise ConfigError(
                    f"feedback term must be (signal, joint, gain): {term!r}"
                )
            signal, joint, gain = term
            if signal not in SIGNALS:
                raise ConfigError(
                    f"feedback: unknown signal {signal!r}; choose from "
                    f"{', '.join(SIGNALS)}"
                )
            if joint not in JOINTS:
                raise ConfigError(
                    f"feedback: unknown joint {joint!r}; choose from "
                    f"{', '.join(JOINTS)}"
                )
            if PLANE[signal] != joint:
                raise ConfigError(
                    f"feedback: {signal} feeds {PLANE[signal]}, not {joint} "
                    "(each plane's signals drive that plane's hip)"
                )
            if not (isinstance(gain, int | float) and np.isfinite(gain) and gain >= 0):
                raise ConfigError(
                    f"feedback: gain of {signal}:{joint} must be a finite number "
                    f">= 0 (the sign is the corrective one), got {gain!r}"
                )

    @property
    def on(self) -> bool:
        return any(g > 0 for _, _, g in self.terms)

    def describe(self) -> str:
        if not self.terms:
            return "none"
        return ",".join(f"{s}:{j}:{g:g}" for s, j, g in self.terms)


def parse(spec: str | None) -> FeedbackConfig:
    """``"roll:hip_roll:0.5,pitch_rate:hip_pitch:0.1"`` -> FeedbackConfig
    (None, "" or "none": no feedback)."""
    if spec is None or spec.strip() in ("", "none"):
        return FeedbackConfig()
    terms = []
    for item in spec.split(","):
        parts = item.strip().split(":")
        if len(parts) != 3:
            raise ConfigError(
                f"feedback: {item.strip()!r} is not SIGNAL:JOINT:GAIN "
                "(e.g. roll:hip_roll:0.5)"
            )
        try:
            gain = float(parts[2])
        except ValueError:
            raise ConfigError(f"feedback: gain {parts[2]!r} is not a number") from None
        terms.append((parts[0], parts[1], gain))
    return FeedbackConfig(tuple(terms))


def _pairs(reading: gait.Reading) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per joint, the (left, right) neuron pairs and their theta->joint signs."""
    pitch_l, roll_l = gait.PAIRS[reading.pitch_pair], gait.PAIRS[1 - reading.pitch_pair]
    pitch_r = gait.PAIRS[2 + reading.pitch_pair]
    roll_r = gait.PAIRS[3 - reading.pitch_pair]
    # leg_targets: pitch joints = +theta for both legs; roll joints = +theta
    # (left) and -theta (right); times the reading's signs.
    return {
        "hip_pitch": ((pitch_l, reading.pitch_sign), (pitch_r, reading.pitch_sign)),
        "hip_roll": ((roll_l, reading.roll_sign), (roll_r, -reading.roll_sign)),
    }


@functools.lru_cache(maxsize=8)
def corrective_signs(robot, reading_name: str) -> dict[str, float]:
    """For each joint, the sign ``c`` such that a joint-space shift ``c * s``
    on both legs for a positive lean ``s`` moves the CoM against the lean,
    measured on the legs' kinematics (``walker2d.leg_kinematics``) through
    Eqs. (4)-(6) at the standing pose."""
    from cpgevo import walker2d

    geom = walker2d.geometry(robot)
    reading = gait.reading(reading_name)
    mu = jnp.ones(3, jnp.float32)
    y0 = jnp.zeros(12, jnp.float32)
    eps = 0.02
    out = {}
    for joint, ((pl, sl), (pr, sr)) in _pairs(reading).items():
        y = np.zeros(12, np.float32)
        # +eps on the joint in both legs: y_a - y_b = sign * eps.
        y[pl[0 if sl > 0 else 1]] += eps
        y[pr[0 if sr > 0 else 1]] += eps
        q0 = gait.leg_targets(y0, mu, reading)
        q1 = gait.leg_targets(jnp.asarray(y), mu, reading)
        k0, k1 = walker2d.leg_kinematics(geom, q0), walker2d.leg_kinematics(geom, q1)
        rel0 = np.asarray(k0.com - k0.sole.mean(axis=0))
        rel1 = np.asarray(k1.com - k1.sole.mean(axis=0))
        d = rel1 - rel0
        if joint == "hip_roll":  # lean right (top to -y): CoM to +y
            out[joint] = 1.0 if d[1] > 0 else -1.0
        else:  # lean forward (top to +x): CoM to -x
            out[joint] = 1.0 if d[0] < 0 else -1.0
    return out


def matrix(config: FeedbackConfig, robot, reading_name: str) -> np.ndarray:
    """``G[12, 4]``: tonic input = ``G @ signals`` with signals in
    :data:`SIGNALS` order."""
    g = np.zeros((12, len(SIGNALS)), np.float32)
    if not config.terms:
        return g
    signs = corrective_signs(robot, reading_name)
    pairs = _pairs(gait.reading(reading_name))
    for signal, joint, gain in config.terms:
        col = SIGNALS.index(signal)
        for pair, side_sign in pairs[joint]:
            k = gain * signs[joint] * side_sign
            g[pair[0], col] += k
            g[pair[1], col] -= k
    return g


def signals(tilt, gyro):
    """The signal vector ``[4]`` (``SIGNALS`` order) from the IMU's tilt
    ``[2]`` (pitch, roll) and gyro ``[3]``."""
    return jnp.stack([tilt[1], gyro[0], tilt[0], gyro[1]])


def check_finite(config: FeedbackConfig, W, robot, reading_name: str, osc) -> None:
    """ConfigError when the oscillator with this feedback, driven by the
    largest signals of a fall held for 10 s (each sign), becomes non-finite."""
    if not config.on:
        return
    from cpgevo import oscillator

    g = jnp.asarray(matrix(config, robot, reading_name))
    for sign in (1.0, -1.0):
        s = sign * jnp.asarray([SIGNAL_BOUND[n] for n in SIGNALS], jnp.float32)
        p = osc.replace(tonic=osc.tonic + g @ s)
        ys, _ = oscillator.simulate(W, p, 1000)
        if not np.all(np.isfinite(np.asarray(ys))):
            raise ConfigError(
                f"feedback {config.describe()}: the oscillator becomes non-finite "
                "under the signals of a fall; lower the gains"
            )
