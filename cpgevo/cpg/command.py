"""Steering commands into the oscillator and the joint gains (beyond the paper).

The paper's gait has one speed and one direction. Here a command
``c = (v, w)``, a forward speed ``v`` (m/s) and a yaw rate ``w`` (rad/s, > 0
turns left, about +z), changes one control cycle of the controller through
four gains ``K[4]`` (:data:`GENE_NAMES`), evolved as genes after the 53 and
after any evolved feedback gains (``[physics] commands``,
``cpgevo.body.steer``)::

    dv = v - v_ref                      (v_ref: the command the gait is evolved at)
    oscillator step dt * clip(1 + K[1] dv, RATE_RANGE)      the rhythm's pace
    theta = Eq. (4)'s six angles (gait.oscillator_angles)
    hip pitch and knee angles * clip(1 + K[0] dv, STRIDE_RANGE)   stride length
    left hip pitch * (1 - K[2] w), right hip pitch * (1 + K[2] w)  stride asymmetry
    -> Eqs. (4)-(6) targets (gait.angle_targets: limits, foot-flat ankles,
       the crossing rule)
    both hip yaws = clip(K[3] w * that leg's hip pitch, HIP_YAW_LIMIT)

Why these knobs (docs/decisions.md, "Steering"): the Matsuoka rhythm's
period scales with its integration step (``dt`` is oscillator time per
step), so ``K[1]`` changes the cadence without changing the network; the
stride's amplitude is the Eq. (4) gains' (``mu``), so ``K[0]`` lengthens it;
a longer stride of the right leg than the left turns the walk left, and a
hip yaw that follows a leg's swing (the leg flexed forward turns its toes
left for ``w > 0``) turns the foot it lands on toward the turn. The speed
gains are ``>= 0``, their signs fixed here; the stride asymmetry's sign is
evolved (:data:`GENE_MIN`), and the hip yaw's is ``>= 0`` in a search unless
``physics.command_yaw_min`` lets it go negative: which way the yaw turns a
gait depends on when in its cycle the leg is flexed forward (measured: a
gait that a positive gain turns right, docs/results.md, "Steering a fast
gait"). A genome decodes to any gain in ``[GAIN_MIN, GENE_MAX]``. With
the neutral command ``(v_ref, 0)`` every factor is exactly 1 and the yaws
exactly 0, and :func:`step` gives ``Controller.step``'s targets bit for bit
(tested).

Needs only jax and numpy, like the rest of ``cpgevo.cpg``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cpgevo.cpg import gait, oscillator
from cpgevo.errors import ConfigError

GENE_NAMES = ("stride_per_speed", "rate_per_speed", "stride_per_turn", "yaw_per_turn")
N_GENES = len(GENE_NAMES)
# Bounds of the evolved gains: per m/s for the speed gains, per rad/s for the
# turn gains. With the default ranges (dv <= 0.1 m/s, |w| <= 0.3 rad/s) they
# reach a stride of 2x, a pace of 1.5x, a 60 % stride asymmetry and a hip yaw
# of 1.8x the hip pitch (clipped at HIP_YAW_LIMIT). The stride asymmetry's
# sign is left to evolution: measured on the default robot (the walking
# fixture gait, MuJoCo C, 8 s), a longer right stride turned the walk right,
# not left, by 4 degrees at K[2] w = 0.45, where the hip yaw alone turned it
# 41 degrees left at K[3] w = 0.45 (docs/decisions.md, "Steering").
GENE_MIN = (0.0, 0.0, -2.0, 0.0)
GENE_MAX = (10.0, 5.0, 2.0, 6.0)
# What a genome's gains decode to (:func:`gains`): the search's bounds, but a
# hip yaw gain down to -GENE_MAX's (a search's own lower bound is
# ``physics.command_yaw_min``, 0 by default, so a run searches inside it).
GAIN_MIN = GENE_MIN[:3] + (-GENE_MAX[3],)
# Where a steering run's genomes seeded from a run without command gains
# (--init-from) start: measured on make run's seed-0 gait (MuJoCo C, 10 s
# from standing, docs/results.md, "Steering"): the pace alone (K[1] = 3)
# took it from its own 0.059 m/s to 0.100 and 0.125 at commands 0.15 and 0.2,
# where any stride gain >= 4 felled it at 0.15-0.2; the hip yaw at 4.5 with
# the stride asymmetry at 1 tracked -0.3..0.3 rad/s within 0.003 rad/s. The
# gait at the neutral command is the same whatever the gains.
GENE_START = (0.0, 3.0, 1.0, 4.5)
STRIDE_RANGE = (0.25, 3.0)
RATE_RANGE = (0.25, 3.0)
HIP_YAW_LIMIT = (-0.5, 0.5)  # rad
V_REF = 0.1  # m/s: the paper's desired speed d_v


def check(v, w, v_range=None, w_range=None) -> None:
    """A command (numbers or arrays): finite, and inside the ranges it was
    evolved over when given. Raises ``ConfigError`` in one line."""
    for name, x, rng, unit in (
        ("speed", v, v_range, "m/s"),
        ("turn", w, w_range, "rad/s"),
    ):
        x = np.asarray(x, np.float64)
        if not np.all(np.isfinite(x)):
            raise ConfigError(f"{name} command must be finite, got {_show(x)}")
        if rng is not None and (x.min() < rng[0] - 1e-9 or x.max() > rng[1] + 1e-9):
            raise ConfigError(
                f"{name} command {_show(x)} {unit} is outside the range the gait "
                f"was evolved over, [{rng[0]:g}, {rng[1]:g}] {unit}"
            )


def _show(x: np.ndarray) -> str:
    bad = x[~np.isfinite(x)] if not np.all(np.isfinite(x)) else x[np.argmax(np.abs(x))]
    return f"{np.ravel(bad)[0]:g}" if np.size(bad) else "[]"


def gains(genes) -> jnp.ndarray:
    """The command gains ``K[..., 4]`` of the last :data:`N_GENES` genes of a
    genome, clipped to ``[GAIN_MIN, GENE_MAX]``."""
    k = jnp.asarray(genes)[..., -N_GENES:]
    low, high = (jnp.broadcast_to(jnp.asarray(b, k.dtype), k.shape)
                 for b in (GAIN_MIN, GENE_MAX))  # fmt: skip
    return jnp.clip(k, low, high)


def factors(K, cmd, v_ref: float = V_REF):
    """``(rate, stride, turn)``: the oscillator's pace, the stride scale and
    the turn term ``K[2] w`` of gains ``K[4]`` and command ``cmd[2]``."""
    dv = cmd[0] - jnp.float32(v_ref)
    rate = jnp.clip(1.0 + K[1] * dv, *RATE_RANGE)
    stride = jnp.clip(1.0 + K[0] * dv, *STRIDE_RANGE)
    return rate, stride, K[2] * cmd[1]


def step(controller, W, mu, K, s, cmd, v_ref: float = V_REF, tonic=None):
    """One 0.01 s control cycle under command ``cmd[2] = (v, w)``:
    ``(osc_state, q[12])`` (module docstring). ``controller`` is a
    ``cpgevo.cpg.controller.Controller``; ``tonic``, when given, replaces its
    oscillator's tonic input (the feedback's ``tonic + G @ signals``)."""
    rate, stride, turn = factors(K, cmd, v_ref)
    osc = controller.osc
    osc = osc.replace(dt=osc.dt * rate, **({} if tonic is None else {"tonic": tonic}))
    s, y = oscillator.step_control(W, osc, s)
    theta = gait.oscillator_angles(y, mu, controller.reading)
    # l pitch, l roll, r pitch, r roll, l knee, r knee
    scale = jnp.stack([stride * (1.0 - turn), 1.0, stride * (1.0 + turn), 1.0,
                       stride, stride])  # fmt: skip
    theta = theta * scale.astype(theta.dtype)
    q = gait.angle_targets(theta, controller.feet)
    yaw_l = jnp.clip(K[3] * cmd[1] * q[gait.HIP_PITCH], *HIP_YAW_LIMIT)
    yaw_r = jnp.clip(K[3] * cmd[1] * q[6 + gait.HIP_PITCH], *HIP_YAW_LIMIT)
    q = q.at[gait.HIP_YAW].set(yaw_l).at[6 + gait.HIP_YAW].set(yaw_r)
    return s, q
