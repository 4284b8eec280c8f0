"""Steering the 3-D walk with speed and yaw-rate commands (beyond the paper).

How a command enters one control cycle is ``cpgevo.cpg.command``'s (four
gains, genes after the 53 and any evolved feedback gains). This module is
the 3-D side: the command schedules of a steering run's walks
(:func:`schedules`), how a walk's tracking is measured and scored
(:func:`tracking`, used by ``fitness3d.score_walk``), the servo targets of
a genome under a known schedule (:func:`rollout`: open loop, like the
paper's gait, so MuJoCo C walks them in one ``mujoco.rollout``), and
:class:`Steerer`, the host-side walk in MuJoCo C whose commands are chosen
cycle by cycle (``cpgevo steer``: fixed commands, a time table, a heading
to hold, waypoints to follow).

A schedule splits a walk of S s into ``physics.command_segments`` equal
segments, each with one command ``(v, w)``: segment 0 the neutral command
``(physics.command_v_ref, 0)`` (the robot starts from standing on the gait it was
seeded with), the others uniform in ``speed_range`` x ``turn_range`` from one
NumPy stream ``[COMMAND_STREAM, seed(, draw)]``, so every genome of a draw
walks the same schedules (common random numbers, like the starts).

Tracking, per segment, after its first ``command_settle`` s: the measured
yaw rate is the trunk's heading change (``walk3d.OBS``'s ``yaw``, unwrapped)
over the scored window, the measured speed the CoM's path along the heading
(each cycle's displacement projected on that cycle's heading, summed) over
the window's length: on a curve this is the arc, not the chord. A walk's
tracking error is the mean over segments of::

    (min(|dv| / SPEED_TOL, ERROR_CAP) + min(|dw| / TURN_TOL, ERROR_CAP)) / 2

a segment not finished before the fall counting ``ERROR_CAP`` (the worst).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.body import feedback, humanoid, walk3d
from cpgevo.body.physics import PhysicsConfig
from cpgevo.cpg import command, genome, oscillator
from cpgevo.cpg.controller import Controller
from cpgevo.errors import ConfigError

DT = oscillator.CONTROL_PERIOD_S
SPEED_TOL = 0.1  # m/s: the unit of a speed error in the score
TURN_TOL = 0.3  # rad/s: the unit of a yaw-rate error in the score
# Each normalised error is capped here, and a segment the robot falls in (or
# after) scores it: far enough above standing still (a mean speed error of
# about 1.2 units over the default ranges) that a gait walking at any fixed
# speed scores better than one that stands (a cap of 1 did not: measured, a
# steering run from a walking gait converged to standing in 10 generations).
ERROR_CAP = 2.0
COMMAND_STREAM = 0xC0DE


# -- schedules ----------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def schedules(physics: PhysicsConfig, seed: int, draw: int = 0) -> np.ndarray:
    """The K walks' commands ``[K, T, 2]`` (float32; v m/s, w rad/s) of a
    run's draw (module docstring)."""
    k, t, n = physics.starts, physics.n_steps, physics.command_segments
    extra = [draw] * (draw > 0)
    rng = np.random.default_rng([COMMAND_STREAM, seed] + extra)
    u = rng.random((k, n, 2))
    (v0, v1), (w0, w1) = physics.speed_range, physics.turn_range
    seg = np.stack([v0 + (v1 - v0) * u[..., 0], w0 + (w1 - w0) * u[..., 1]], -1)
    seg[:, 0] = (physics.command_v_ref, 0.0)
    return np.repeat(seg, _segment_length(physics), axis=1)[:, :t].astype(np.float32)


def _segment_length(physics: PhysicsConfig) -> int:
    return -(-physics.n_steps // physics.command_segments)  # ceil


def windows(physics: PhysicsConfig) -> list[tuple[int, int]]:
    """The scored ``(first, last)`` control-cycle indices of each segment."""
    length, t = _segment_length(physics), physics.n_steps
    settle = int(round(physics.command_settle / DT))
    out = []
    for j in range(physics.command_segments):
        a, b = j * length + settle, min((j + 1) * length, t) - 1
        out.append((min(a, b - 1), b))
    return out


def drawn_schedules(physics: PhysicsConfig, seed: int, draw):
    """:func:`schedules` of a traced ``draw`` (from a host callback)."""
    shape = jax.ShapeDtypeStruct((physics.starts, physics.n_steps, 2), jnp.float32)

    def host(d):
        s = schedules(physics, seed, walk3d.draw_of(d))
        return np.broadcast_to(s, np.shape(d) + s.shape).copy()

    return jax.pure_callback(host, shape, draw, vmap_method="broadcast_all")


# -- measuring ----------------------------------------------------------------


def wrap(angle):
    """An angle (rad, JAX or NumPy, any shape) wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def unwrap(yaw):
    """A heading trace ``[..., T]`` without its 2 pi jumps (JAX or NumPy)."""
    xp = jnp if isinstance(yaw, jax.Array) else np
    d = wrap(xp.diff(yaw, axis=-1))
    zero = xp.zeros_like(yaw[..., :1])
    return yaw[..., :1] + xp.concatenate([zero, xp.cumsum(d, axis=-1)], axis=-1)


def measure(obs, win: tuple[int, int], yaw=None):
    """``(speed m/s, yaw rate rad/s)`` of ``obs[T, 15]`` over cycles ``win``
    (module docstring), JAX or NumPy; ``yaw``: the walk's
    ``unwrap(obs[:, YAW])`` when the caller has it (several windows)."""
    xp = jnp if isinstance(obs, jax.Array) else np
    a, b = win
    yaw = unwrap(obs[:, walk3d.YAW]) if yaw is None else yaw
    dur = (b - a) * DT
    rate = (yaw[b] - yaw[a]) / dur
    h = 0.5 * (yaw[a:b] + yaw[a + 1 : b + 1])  # each step's heading
    d = obs[a + 1 : b + 1, 5:7] - obs[a:b, 5:7]
    return xp.sum(d[:, 0] * xp.cos(h) + d[:, 1] * xp.sin(h)) / dur, rate


def tracking(obs, cmd, first, physics: PhysicsConfig):
    """A walk's tracking: ``(error, speed_error, turn_error)``: the score in
    [0, ERROR_CAP] (module docstring) and the mean absolute speed (m/s) and yaw-rate
    (rad/s) errors over the segments finished before cycle ``first`` (the
    fall; 0 when it falls in the first segment, whose score is then the cap)."""
    errs, ev, ew, ok = [], [], [], []
    yaw = unwrap(obs[:, walk3d.YAW])
    for win in windows(physics):
        v, w = measure(obs, win, yaw)
        dv, dw = jnp.abs(v - cmd[win[1], 0]), jnp.abs(w - cmd[win[1], 1])
        done = jnp.asarray(win[1] < first)
        cap = ERROR_CAP
        e = 0.5 * (jnp.minimum(dv / SPEED_TOL, cap) + jnp.minimum(dw / TURN_TOL, cap))
        errs.append(jnp.where(done, e, cap))
        ev.append(jnp.where(done, dv, 0.0))
        ew.append(jnp.where(done, dw, 0.0))
        ok.append(done.astype(jnp.float32))
    n_ok = jnp.maximum(sum(ok), 1.0)
    return jnp.mean(jnp.stack(errs)), sum(ev) / n_ok, sum(ew) / n_ok


# -- commanded walks --------------------------------------------------------------


def rollout(controller: Controller, W, mu, K, cmds, v_ref: float = command.V_REF):
    """Servo targets ``q[T, 12]`` of one genome under commands ``cmds[T, 2]``
    (``command.step`` each cycle from the oscillator's start state, about
    the neutral speed ``v_ref``)."""

    def body(s, c):
        return command.step(controller, W, mu, K, s, c, v_ref)

    return jax.lax.scan(body, oscillator.default_state(), cmds)[1]


def rollout_genes(controller: Controller, genes, cmds, v_ref: float = command.V_REF):
    """Targets ``[N, K, T, 12]`` of ``genes[N, 53 + 4]`` (gait, then command
    gains), each under every schedule ``cmds[K, T, 2]`` (``lax.map`` over the
    genomes and the schedules, as ``Controller.rollout_genes``: a vmap lets
    XLA vectorise differently, 1 ulp from the gait's own targets at the
    neutral command; tested bit for bit)."""

    def one(g):
        W, mu = genome.decode(g[: genome.N_GENES])
        K = command.gains(g)
        return jax.lax.map(lambda c: rollout(controller, W, mu, K, c, v_ref), cmds)

    return jax.lax.map(one, genes)


def split(genes, physics: PhysicsConfig):
    """A steering run's genome ``[53 + E + 4]`` -> ``(genes[53 + E], K[4])``;
    a genome of a run without commands -> ``(genes, None)``."""
    genes = np.asarray(genes, np.float32).reshape(-1)
    if not physics.commands:
        return genes, None
    return genes[: -command.N_GENES], np.asarray(command.gains(genes))


# -- steering in MuJoCo C, cycle by cycle ---------------------------------------------


@dataclasses.dataclass
class Steerer:
    """``B`` robots walking a gait in MuJoCo C (float64) whose commands are
    chosen each control cycle: :meth:`step` takes ``cmd[B, 2]`` (v m/s, w
    rad/s) and returns the cycle's observations ``obs[B, 15]``
    (``walk3d.OBS``). The oscillator (with the gait's feedback, if any) runs
    in JAX, float32, one jitted call per cycle; what a user's own controller
    calls between cycles.

    Attributes:
      genes: the gait's 53 genes.
      K: its command gains ``[4]`` (zeros: commands do nothing).
      fb: its feedback (``feedback.FeedbackConfig`` with every gain set), or None.
      cfg: the humanoid settings (robot, physics options, reading).
      qpos0, qvel0: the starts ``[B, nq]``, ``[B, nv]`` (``humanoid.starts``),
        rounded to float32 as every walk of the evaluator starts.
      disturbances: one ``walk3d.Disturbance`` per robot (pushes, model
        variations; its latency and IMU noise are not applied here), or None.
      v_ref: the neutral speed command (m/s; ``physics.command_v_ref``).
    """

    genes: np.ndarray
    K: np.ndarray
    fb: feedback.FeedbackConfig | None
    cfg: humanoid.HumanoidConfig
    qpos0: np.ndarray
    qvel0: np.ndarray
    disturbances: tuple | None = None
    v_ref: float = command.V_REF

    def __post_init__(self):
        e = walk3d.env(self.cfg)
        self.cphys = walk3d.c_physics(self.cfg)
        r = e.robot
        gait = np.asarray(self.genes, np.float32)[: genome.N_GENES]
        W, mu = genome.decode(jnp.asarray(gait))
        fb = (
            self.fb if self.fb is not None and self.fb.on else feedback.FeedbackConfig()
        )
        G = jnp.asarray(feedback.matrix(fb, r, self.cfg.reading))
        K = jnp.asarray(np.asarray(self.K, np.float32))
        osc, reading, feet, v_ref = e.osc_params, self.cfg.reading, e.feet, self.v_ref

        @jax.jit
        def cycle(s, senses, cmd):
            def one(s, se, c):
                return walk3d.feedback_step(
                    osc, reading, feet, W, mu, G, s, se, K=K, cmd=c, v_ref=v_ref
                )

            return jax.vmap(one)(s, senses, cmd)

        self._cycle = cycle
        q0 = np.asarray(self.qpos0, np.float32).astype(np.float64)
        v0 = np.asarray(self.qvel0, np.float32).astype(np.float64)
        self.n = len(q0)
        self._state, senses = self.cphys.start(q0, v0)
        self._senses = jnp.asarray(senses)
        self._osc = jax.tree.map(
            lambda x: jnp.broadcast_to(x, (self.n,) + jnp.shape(x)),
            oscillator.default_state(),
        )
        self.nq = r.mj_model.nq
        self.t = 0

    def step(self, cmd) -> np.ndarray:
        """One 0.01 s cycle with commands ``cmd[B, 2]``: ``obs[B, 15]``."""
        cmd = jnp.asarray(np.broadcast_to(cmd, (self.n, 2)), jnp.float32)
        self._osc, q = self._cycle(self._osc, self._senses, cmd)
        self._state, obs, senses = self.cphys.step(
            self._state, np.asarray(q), self.disturbances
        )
        self._senses = jnp.asarray(senses)
        self.t += 1
        return obs

    @property
    def qpos(self) -> np.ndarray:
        """The robots' ``qpos[B, nq]`` now (float64)."""
        return self._state[:, 1 : 1 + self.nq].copy()

    def fallen(self, obs) -> np.ndarray:
        """``[B]`` bool: the robots fallen in ``obs[B, 15]``."""
        return np.asarray(
            humanoid.fallen(
                obs[:, 4], obs[:, 2], np.all(np.isfinite(obs), -1), self.cfg
            )
        )


def heading_command(target: float, heading: float, gain: float, w_max: float) -> float:
    """The proportional heading controller: yaw rate ``gain * error`` (the
    error wrapped to [-pi, pi), > 0 when the target is to the left), capped
    at ``w_max``."""
    err = wrap(target - heading)
    return float(np.clip(gain * err, -w_max, w_max))


# Yaw-rate tracking (``cpgevo steer``'s fixed and table plans): the heading
# reference runs at most this far (rad) from the measured heading, so a robot
# held back (a push, a stumble) does not wind up a turn it must then catch up.
TRACK_LIMIT = 0.5


def track_rate(w, ref, heading, gain: float, w_max: float, limit: float = TRACK_LIMIT):
    """Yaw-rate tracking through the heading, one cycle, for ``B`` robots:
    the reference heading ``ref[B]`` (rad, unwrapped) advances by the
    commanded rate ``w[B]`` times the cycle and is held within ``limit`` of
    the measured ``heading[B]`` (unwrapped, ``walk3d.OBS``'s ``yaw``); the
    yaw rate sent to the gait is the command plus ``gain`` per rad of the
    reference's lead, capped at ``w_max``. Where the cap holds the sent rate
    and the reference's advance would push it further, the reference stays
    (no wind-up: a robot that cannot turn faster, as one still starting to
    walk, is not asked to catch up later). Returns ``(sent[B], ref[B])``.

    Feedforward plus a proportional heading loop: in a steady turn the
    window's mean rate is the command's whatever the gait's own rate per
    command (the heading follows the reference, the lag between them
    constant), and at ``w = 0`` the heading holds instead of drifting with
    the gait's own yaw."""
    w, heading = np.asarray(w, np.float64), np.asarray(heading, np.float64)
    ref = np.asarray(ref, np.float64)
    ahead = ref + w * DT
    raw = w + gain * (ahead - heading)
    wind = ((raw > w_max) & (w > 0)) | ((raw < -w_max) & (w < 0))
    ref = heading + np.clip(np.where(wind, ref, ahead) - heading, -limit, limit)
    return np.clip(w + gain * (ref - heading), -w_max, w_max), ref


SPEED_WINDOW_S = 1.0  # s: the speed estimate's sliding window (about a stride)
SPEED_KP, SPEED_KI = 0.5, 0.5  # m/s per m/s of error, and per m/s*s
# The loop lets go of a gait that does not answer: capped this long under one
# command while the measured speed moved less than SPEED_GIVE_UP_GAIN the way
# the loop pushes (a 1 s window's speed wobbles by about 0.01 m/s).
SPEED_GIVE_UP_S = 2.0  # s (two speed windows)
SPEED_GIVE_UP_GAIN = 0.02  # m/s
SPEED_SETTLE_S = 2.0  # s from the walk's start before a cap counts


@dataclasses.dataclass
class SpeedTracker:
    """Speed tracking for ``B`` robots: a PI loop on the speed along the
    heading over the last ``SPEED_WINDOW_S`` (the CoM's path, as
    :func:`measure`), the sent command capped at ``v_range`` and the
    integral held while it is (no wind-up). :meth:`step` takes the
    commands ``v[B]`` and the cycle's ``obs[B, 15]``.

    A gait whose speed does not answer its command is let go: once the sent
    command has been capped for ``give_up_s`` in all under one command (from
    ``SPEED_SETTLE_S`` into the walk on) while the measured speed has risen
    (capped low: fallen) by less than ``give_up_gain`` since the first cap,
    the loop sends the command itself (feedforward only, the integral
    cleared) until the command changes or, with ``take_back``, until the
    measured speed crosses the command (the error changes sign: a gait slow
    to speed up from standing that then overshoots, measured, is taken back
    and slowed); ``released[B]`` says which robots it has let go now.
    ``give_up_s = inf`` never lets go (the loop before 2026-12-21),
    ``take_back = False`` never takes back (the loop of 2026-12-21)."""

    v_range: tuple[float, float]
    n: int
    kp: float = SPEED_KP
    ki: float = SPEED_KI
    give_up_s: float = SPEED_GIVE_UP_S
    give_up_gain: float = SPEED_GIVE_UP_GAIN
    take_back: bool = True

    def __post_init__(self):
        self._width = int(round(SPEED_WINDOW_S / DT))
        self._d = np.zeros((self._width, self.n))
        self._k = 0
        self._last = None
        self._integ = np.zeros(self.n)
        self._v = np.full(self.n, np.nan)  # the last step's command
        self._capped = np.zeros(self.n, int)  # cycles capped under it
        self._v_cap = np.zeros(self.n)  # measured speed at its first cap
        self._sign = np.zeros(self.n)  # the error's sign when let go
        self.released = np.zeros(self.n, bool)

    def step(self, v, obs) -> np.ndarray:
        v = np.asarray(v, np.float64)
        if self._last is not None:
            h = 0.5 * (obs[:, walk3d.YAW] + self._last[:, walk3d.YAW])
            h = h + np.where(  # the shorter way between two wrapped headings
                np.abs(obs[:, walk3d.YAW] - self._last[:, walk3d.YAW]) > np.pi, np.pi, 0
            )
            d = obs[:, 5:7].astype(np.float64) - self._last[:, 5:7]
            self._d[self._k % self._width] = d[:, 0] * np.cos(h) + d[:, 1] * np.sin(h)
            self._k += 1
        self._last = np.asarray(obs, np.float64)
        n = min(self._k, self._width)
        if n == 0:
            return v
        measured = self._d.sum(0) / (n * DT)
        err = v - measured
        integ = self._integ + err * DT
        raw = v + self.kp * err + self.ki * integ
        lo, hi = self.v_range
        # Integrate unless the command is capped and the error pushes further.
        wind = ((raw > hi) & (err > 0)) | ((raw < lo) & (err < 0))
        self._integ = np.where(wind, self._integ, integ)
        # Each command starts afresh: its first cap notes the measured speed,
        # and the loop lets go once it has been capped give_up_s in all
        # without the speed having moved give_up_gain from there.
        new = v != self._v
        self._v = v.copy()  # the caller may reuse its array
        back = self.released & (err * self._sign < 0) & self.take_back
        self.released &= ~new & ~back
        self._capped = np.where(new | back, 0, self._capped)
        # Not while the walk starts (a robot still speeding up from standing
        # would seem to answer the cap).
        wind_counted = wind & (self._k * DT >= SPEED_SETTLE_S - 1e-9)
        start = wind_counted & (self._capped == 0)
        self._v_cap = np.where(start, measured, self._v_cap)
        self._capped = self._capped + (wind_counted & ~self.released)
        moved = (measured - self._v_cap) * np.sign(err)
        let_go = (self._capped * DT >= self.give_up_s - 1e-9) & (
            moved < self.give_up_gain
        )
        self._sign = np.where(let_go & ~self.released, np.sign(err), self._sign)
        self.released |= let_go
        self._integ = np.where(self.released, 0.0, self._integ)
        out = np.clip(v + self.kp * err + self.ki * self._integ, lo, hi)
        return np.where(self.released, v, out)


def check_commands(v, w, physics: PhysicsConfig | None) -> None:
    """Commands finite and, for a steering run, inside its evolved ranges."""
    if physics is None or not physics.commands:
        command.check(v, w)
        return
    command.check(v, w, physics.speed_range, physics.turn_range)


def require_commands(physics: PhysicsConfig, run_dir) -> None:
    if not physics.commands:
        raise ConfigError(
            f"{run_dir} was not evolved with commands ([physics] commands = true): "
            "its gait has one speed and one direction"
        )
