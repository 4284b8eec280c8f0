"""Sensory feedback into the oscillator's tonic input (beyond the paper).

The paper's tonic input S_i is a constant; its future work is sensory
feedback. Here the trunk IMU's tilt and rate feed chosen neuron pairs::

    S_i(t) = tonic + sum over terms (signal, joint, gain) of
             +-gain * c_joint * signal(t - 0.01 s)   on joint's pair (a: +, b: -)

* ``signal``: ``roll``, ``pitch`` (rad, ``humanoid.quat_to_tilt``: roll > 0
  leans right, pitch > 0 forward) or ``roll_rate``, ``pitch_rate`` (rad/s,
  the gyro's x and y), measured over the last control cycle.
  ``contact`` is the phase-dependent input of the feet: +1 while only the
  left sole touches the floor (its bottom within :data:`CONTACT_HEIGHT`),
  -1 while only the right one does, 0 in double support or flight.
* ``joint``: ``hip_roll`` (roll signals) or ``hip_pitch`` (pitch and contact
  signals): the reading's neuron pair of that joint in both legs. Feeding a
  pair ``+u`` / ``-u`` shifts its Eq. (4) angle ``mu (y_a - y_b)`` toward
  ``+u``. Tilt terms shift both legs the same way; the contact term the two
  legs opposite ways: the loaded leg's hip toward extension (its sole moves
  back under the body, pushing it forward), the other's toward flexion (the
  swing), so touch-down entrains the hips' phase (Taga's contact feedback).
* ``gain`` >= 0 (tonic units per rad or rad/s), or ``evolve``: a gene of
  the 3-D evolution (``[physics] feedback``, ``cpgevo.body.walk3d``), in
  ``[0, physics.feedback_gain_max]``, appended to the 53 in the spec's order
  (None in :class:`FeedbackConfig`). Its sign is not the user's:
  ``c_joint`` is the *corrective* sign, computed from the robot's legs
  (:func:`corrective_signs`): the direction of the joint-space shift (through
  Eqs. 4-6, foot-flat ankles included) that moves the CoM back over the feet
  against the lean (a lean right moves the CoM left of the soles' centre, a
  forward lean moves it back); for ``contact``, the shift that moves a sole
  backward relative to the trunk.

The planar walker has no dynamics: its trunk never tilts and its feet are
placed, not loaded, so feedback is not applied there (its signals are taken
as zero) and the planar fitness is unchanged by feedback. A
:class:`FeedbackConfig` is part of ``humanoid.HumanoidConfig`` (hashable).
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import gait, genome
from cpgevo.errors import ConfigError
from cpgevo.measure import kinematics

SIGNALS = ("roll", "roll_rate", "pitch", "pitch_rate", "contact")
JOINTS = ("hip_roll", "hip_pitch")
PLANE = {"roll": "hip_roll", "roll_rate": "hip_roll", "pitch": "hip_pitch",
         "pitch_rate": "hip_pitch", "contact": "hip_pitch"}  # fmt: skip
# Largest signals the oscillator is checked against (validate): a fall.
SIGNAL_BOUND = {"roll": 1.0, "pitch": 1.0, "roll_rate": 10.0, "pitch_rate": 10.0,
                "contact": 1.0}  # fmt: skip
CONTACT_HEIGHT = 0.005  # m: a sole's bottom this close to the floor touches it


@dataclasses.dataclass(frozen=True)
class FeedbackConfig:
    """Feedback terms ``((signal, joint, gain), ...)``; empty = none (the
    paper). A gain of None is evolved (a gene, :attr:`evolved`)."""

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
            if gain is None:
                continue
            if not (isinstance(gain, int | float) and np.isfinite(gain) and gain >= 0):
                raise ConfigError(
                    f"feedback: gain of {signal}:{joint} must be a finite number "
                    f">= 0 (the sign is the corrective one), got {gain!r}"
                )

    @property
    def on(self) -> bool:
        return any(g is None or g > 0 for _, _, g in self.terms)

    @property
    def evolved(self) -> tuple[int, ...]:
        """Indices of the terms whose gains are genes, in gene order."""
        return tuple(i for i, (_, _, g) in enumerate(self.terms) if g is None)

    def with_gains(self, gains) -> FeedbackConfig:
        """The config with the evolved gains set to ``gains`` (gene order)."""
        gains = [float(g) for g in np.asarray(gains, np.float64).reshape(-1)]
        if len(gains) != len(self.evolved):
            raise ConfigError(
                f"feedback {self.describe()}: {len(self.evolved)} evolved gains, "
                f"got {len(gains)}"
            )
        terms = list(self.terms)
        for i, g in zip(self.evolved, gains, strict=True):
            terms[i] = (terms[i][0], terms[i][1], max(g, 0.0))
        return FeedbackConfig(tuple(terms))

    def describe(self) -> str:
        """The spec, parseable: 9 significant digits keep an evolved float32
        gain exact through best.json (``format(g, "g")``'s 6 did not, and a
        walk in 3-D can turn on the last digit)."""
        if not self.terms:
            return "none"
        return ",".join(
            f"{s}:{j}:{'evolve' if g is None else format(g, '.9g')}"
            for s, j, g in self.terms
        )


def parse(spec: str | None, evolve: bool = False) -> FeedbackConfig:
    """``"roll:hip_roll:0.5,pitch_rate:hip_pitch:0.1"`` -> FeedbackConfig
    (None, "" or "none": no feedback). With ``evolve`` a gain may be
    ``evolve`` (a gene of the 3-D evolution)."""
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
        if parts[2].strip() == "evolve":
            if not evolve:
                raise ConfigError(
                    f"feedback: {item.strip()!r}: evolved gains are genes of a 3-D "
                    "evolution ([physics] feedback); give a number here"
                )
            terms.append((parts[0], parts[1], None))
            continue
        try:
            gain = float(parts[2])
        except ValueError:
            raise ConfigError(
                f"feedback: gain {parts[2]!r} is not a number"
                + (" or 'evolve'" if evolve else "")
            ) from None
        terms.append((parts[0], parts[1], gain))
    return FeedbackConfig(tuple(terms))


def split(genes, config: FeedbackConfig) -> tuple[np.ndarray, FeedbackConfig]:
    """A genome ``[53 + E]`` of a run with ``config`` -> its 53 gait genes and
    the feedback with the evolved gains set (genes 53..)."""
    genes = np.asarray(genes, np.float32).reshape(-1)
    n = genome.N_GENES + len(config.evolved)
    if genes.shape[0] != n:
        raise ConfigError(
            f"feedback {config.describe()}: a genome has {n} genes, "
            f"got {genes.shape[0]}"
        )
    return genes[: genome.N_GENES], config.with_gains(genes[genome.N_GENES :])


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
    measured on the legs' kinematics (``measure.kinematics.leg_kinematics``) through
    Eqs. (4)-(6) at the standing pose; and under ``"contact"`` the sign of
    the left hip-pitch shift that moves the left sole backward."""
    geom = kinematics.geometry(robot)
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
        k0 = kinematics.leg_kinematics(geom, q0)
        k1 = kinematics.leg_kinematics(geom, q1)
        rel0 = np.asarray(k0.com - k0.sole.mean(axis=0))
        rel1 = np.asarray(k1.com - k1.sole.mean(axis=0))
        d = rel1 - rel0
        if joint == "hip_roll":  # lean right (top to -y): CoM to +y
            out[joint] = 1.0 if d[1] > 0 else -1.0
        else:  # lean forward (top to +x): CoM to -x
            out[joint] = 1.0 if d[0] < 0 else -1.0
            # The left sole relative to the trunk under the same shift.
            back = (k1.sole[0, 0] - k1.com[0]) - (k0.sole[0, 0] - k0.com[0])
            out["contact"] = 1.0 if float(back) < 0 else -1.0
    return out


def matrix(config: FeedbackConfig, robot, reading_name: str) -> np.ndarray:
    """``G[12, 5]``: tonic input = ``G @ signals`` with signals in
    :data:`SIGNALS` order (every gain set: :meth:`FeedbackConfig.with_gains`)."""
    if config.evolved:
        raise ConfigError(f"feedback {config.describe()}: evolved gains are not set")
    fixed, _ = matrices(config, robot, reading_name)
    return fixed


def matrices(config: FeedbackConfig, robot, reading_name: str):
    """``(fixed[12, 5], units[E, 12, 5])``: the matrix of the fixed terms and
    one per evolved term at gain 1, so that a genome's ``G = fixed +
    sum_e gene_e * units[e]``."""
    fixed = np.zeros((12, len(SIGNALS)), np.float32)
    units = np.zeros((len(config.evolved), 12, len(SIGNALS)), np.float32)
    if not config.terms:
        return fixed, units
    signs = corrective_signs(robot, reading_name)
    pairs = _pairs(gait.reading(reading_name))
    evolved = config.evolved
    for i, (signal, joint, gain) in enumerate(config.terms):
        g = units[evolved.index(i)] if gain is None else fixed
        gain = 1.0 if gain is None else gain
        col = SIGNALS.index(signal)
        for leg, (pair, side_sign) in enumerate(pairs[joint]):
            if signal == "contact":  # opposite ways on the two legs
                k = gain * signs["contact"] * side_sign * (1.0 if leg == 0 else -1.0)
            else:
                k = gain * signs[joint] * side_sign
            g[pair[0], col] += k
            g[pair[1], col] -= k
    return fixed, units


def signals(tilt, gyro, sole_bottoms):
    """The signal vector ``[5]`` (``SIGNALS`` order) from the IMU's tilt
    ``[2]`` (pitch, roll) and gyro ``[3]``, and the heights ``[2]`` (m, left,
    right) of the soles' bottoms above the floor."""
    touch = (sole_bottoms < CONTACT_HEIGHT).astype(jnp.float32)
    return jnp.stack([tilt[1], gyro[0], tilt[0], gyro[1], touch[0] - touch[1]])


def check_finite(config: FeedbackConfig, W, robot, reading_name: str, osc) -> None:
    """ConfigError when the oscillator with this feedback, driven by the
    largest signals of a fall held for 10 s (each sign), becomes non-finite."""
    if not config.on:
        return
    from cpgevo.cpg import oscillator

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
