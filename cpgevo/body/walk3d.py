"""The one walk backend of the humanoid: every 3-D walk of cpgevo is stepped
here, in MuJoCo C (float64) or MJX (float32), open-loop or with sensory
feedback (beyond the paper).

Callers: the 3-D evaluator (``fitness3d``), the end-of-run check
(``fitness3d.check_walk``), the screening (``screen``), the benchmarks.
Below this module, ``cpgevo.body.humanoid`` holds the MJX environment (its
``physics`` is the one MJX control cycle, which this module and the balance
learner's ``humanoid.rollout`` both run), the one physics model
(``HumanoidEnv.make_mj_model``: MuJoCo C and MJX step the same model and
sensors), the one fall test (``humanoid.fallen``: tilt, height,
non-finite), the one upright formula (``humanoid.upright``) and the one
start generator (``humanoid.starts``: standing, perturbed, pushed; its
random stream a parameter).

Per control cycle (0.01 s, ``n_substeps`` physics steps, arms at 0) every
walk records :data:`OBS`: the trunk's position and forward speed, its
uprightness, the CoM, both foot boxes' centres and the trunk's heading.

Open loop (the paper's oscillator: its S_i is constant): a genome's servo
targets do not depend on the body, so they are computed first
(:func:`servo_targets`, ``Controller.rollout_genes``) and simulated in one
go: in MuJoCo C one ``mujoco.rollout`` over the batch (:class:`CPhysics`;
from inside jit :func:`observe_c`, a ``jax.pure_callback``; on the host
:func:`c_walk` / :func:`c_first_fall`, float64, stopped at the first fall),
in MJX :func:`observe_mjx`. The evaluator's walks stop at their fall
(``until_fall``: chunks on a ``mujoco.batch.Batch``, the same steps bit for
bit, the fallen walks dropped after each chunk; :meth:`CPhysics.rollout`).
:func:`mjx_walks` walks genomes in the MJX env
itself (``humanoid.rollout``: a fallen robot is put back and the gait goes
on, so every fall is counted).

Closed loop (``cpgevo.body.feedback``): each cycle's tonic input adds ``G @
signals`` of the IMU after the previous cycle, so oscillator and physics
alternate inside one ``lax.scan`` (:func:`closed_loop`)::

    signals = feedback.signals(tilt, gyro, soles)   [B, 5]   (after the last cycle)
    oscillator cycle with tonic + G_b @ signals     -> leg targets q[B, 12]  (JAX)
    one physics cycle of q                          MuJoCo C: a host call; MJX: vmapped
    -> OBS [B, 15], senses (quaternion, gyro, sole bottoms) [B, 9]

MuJoCo C's state crosses JAX between cycles as the raw bits of its float64
integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel, act, the
solver's warm start, controls, ...) viewed as ``uint32``: nothing is rounded,
so stepping cycle by cycle gives ``mujoco.rollout``'s walk bit for bit
(tested). A cycle is one host call, its inputs one ``uint32`` array and its
outputs one (:func:`_c_step`), in which one ``mujoco.batch.Batch`` call
steps the whole batch on C threads (each row loaded into an MjData and saved
back: the bits in JAX stay the walks); the host call per cycle still costs
speed (docs/benchmarks.md).

Disturbances (beyond the paper; :class:`Disturbance`, one per walk): a push
on the trunk during the walk (a constant horizontal force ``impulse /
duration`` in ``xfrc_applied``: in MuJoCo C through ``mujoco.rollout``'s
controls in the open loop, set before each physics step in the closed loop;
in MJX set in the data before each step), model variations on a copy of the
one model (:func:`disturbed_model`: trunk mass and CoM, friction, servo
stiffness and force limit, floor slope as rotated gravity; MuJoCo C takes a
model per walk, MJX the copies' fields batched through ``vmap``,
:func:`mjx_disturbances`), a control latency (:func:`delay_targets`) and IMU
noise (closed loop). ``Disturbance()`` is no disturbance: such a walk takes
the undisturbed code path, bit for bit.

Fresh draws (``physics.redraw_every``): the evaluator's disturbances may
change between evaluations without a new program. Then ``disturbances`` is
a host function ``draw -> K disturbances`` and ``draw`` a traced int32: the
host callbacks (MuJoCo C) look the draw's disturbances up, and MJX gets the
draw's model fields, pushes, latencies and IMU noise as arrays from one
``jax.pure_callback`` (:func:`drawn_arrays`).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import batch as mj_batch
from mujoco import rollout as mj_rollout

from cpgevo.body import feedback, humanoid  # humanoid imports mjx quietly
from cpgevo.cpg import command, genome, oscillator
from cpgevo.cpg.controller import Controller
from cpgevo.errors import ConfigError

mjx = humanoid.mjx

# Observation layout per control step (both physics).
OBS = ("x", "y", "z", "vx", "upright", "com_x", "com_y", "com_z",
       "lx", "ly", "lz", "rx", "ry", "rz", "yaw")  # fmt: skip
YAW = OBS.index("yaw")  # the trunk's heading (rad, humanoid.quat_to_yaw)
N_OBS = len(OBS)
# What the feedback reads after a cycle: the trunk's orientation quaternion
# (w, x, y, z), its gyro (rad/s) and the two soles' bottom heights (m).
N_SENSE = 9
DT = oscillator.CONTROL_PERIOD_S
# Walks that stop at their fall (CPhysics.rollout(until_fall=True)): checked
# every FALL_CHUNK cycles, fallen by FALL_MARGIN beyond the fall test's
# thresholds (uprightness, m of height) so float32 rounding cannot undo it.
FALL_CHUNK = 25
FALL_MARGIN = 1e-3


@dataclasses.dataclass(frozen=True)
class Disturbance:
    """What disturbs one walk (frozen, hashable; ``Disturbance()`` is none).

    Attributes:
      push: impulse (N*s) of a push on the trunk, 0 for none: a constant
        horizontal force ``push / push_duration`` at the trunk's CoM.
      push_angle: its direction (rad) in the floor plane: 0 forward (+x),
        pi/2 to the robot's left (+y), pi back, -pi/2 right.
      push_start: when it begins (s from the start; rounded to a physics step).
      push_duration: how long it lasts (s; rounded to whole physics steps, so
        the impulse is exact).
      mass_scale: the trunk's mass (and inertia) times this.
      com_offset: ``(x, y, z)`` m added to the trunk's CoM.
      friction: sliding friction of every geom (floor and feet; a contact takes
        the larger of its two), ``None`` to keep the model's (1.0).
      stiffness_scale: every position servo's gain kp (and its bias -kp, so
        the servo still aims at its target) times this.
      force_scale: every servo's force limit times this.
      latency: control cycles (0.01 s) by which the servo targets lag; the
        standing targets are held for the first ``latency`` cycles.
      slope: floor slope (rad), > 0 uphill: gravity rotated about the y axis
        (``g = 9.81 (-sin a, 0, -cos a)``), so the world frame is the slope's:
        "up" (z, the fall test's tilt and height) is the slope normal and
        "forward" (x) runs along the slope.
      imu_noise: standard deviation of Gaussian noise added to the tilt (rad)
        and gyro (rad/s) that the feedback reads (closed loop only), from
        ``noise_seed``.
      noise_seed: the IMU noise's NumPy stream.
    """

    push: float = 0.0
    push_angle: float = 0.0
    push_start: float = 0.0
    push_duration: float = 0.1
    mass_scale: float = 1.0
    com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    friction: float | None = None
    stiffness_scale: float = 1.0
    force_scale: float = 1.0
    latency: int = 0
    slope: float = 0.0
    imu_noise: float = 0.0
    noise_seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "com_offset", tuple(float(c) for c in self.com_offset))
        for name in ("push", "push_start", "imu_noise"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(
                    f"disturbance {name} must be finite and >= 0, got {v}"
                )
        for name in ("push_duration", "mass_scale", "stiffness_scale", "force_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"disturbance {name} must be finite and > 0, got {v}")
        if self.friction is not None and not (
            np.isfinite(self.friction) and self.friction > 0
        ):
            raise ConfigError(f"disturbance friction must be > 0, got {self.friction}")
        lat = self.latency
        if not isinstance(lat, int) or isinstance(lat, bool) or not 0 <= lat <= 10:
            raise ConfigError(f"disturbance latency must be 0..10 cycles, got {lat!r}")
        if not (np.isfinite(self.slope) and abs(self.slope) < 0.5):
            raise ConfigError(
                f"disturbance slope must be below 0.5 rad, got {self.slope}"
            )
        if len(self.com_offset) != 3 or not np.all(np.isfinite(self.com_offset)):
            raise ConfigError(
                f"disturbance com_offset must be 3 finite m, got {self.com_offset}"
            )

    def replace(self, **changes) -> Disturbance:
        return dataclasses.replace(self, **changes)

    @property
    def model_key(self) -> tuple:
        """What :func:`disturbed_model` reads: walks with the same key share a
        model copy."""
        return (self.mass_scale, self.com_offset, self.friction,
                self.stiffness_scale, self.force_scale, self.slope)  # fmt: skip

    @property
    def changes_model(self) -> bool:
        return self.model_key != Disturbance().model_key

    @property
    def none(self) -> bool:
        """No disturbance at all (the walk is today's, bit for bit)."""
        return self.replace(noise_seed=0) == Disturbance()


NO_DISTURBANCE = Disturbance()
IMU_STREAM = 0x1A0  # folded into a disturbance's noise_seed for its IMU noise


def disturbed_model(model: mujoco.MjModel, robot, d: Disturbance) -> mujoco.MjModel:
    """A copy of ``model`` with ``d``'s model variations (``model`` itself
    when there are none)."""
    if not d.changes_model:
        return model
    m = copy.copy(model)
    b = int(robot.root_body)
    m.body_mass[b] *= d.mass_scale
    m.body_inertia[b] *= d.mass_scale
    m.body_ipos[b] += np.asarray(d.com_offset)
    if d.friction is not None:
        m.geom_friction[:, 0] = d.friction
    # Position servos: force = kp * (target - q), gain kp and bias -kp.
    m.actuator_gainprm[:, 0] *= d.stiffness_scale
    m.actuator_biasprm[:, 1] *= d.stiffness_scale
    m.actuator_forcerange[:] *= d.force_scale
    g = float(np.linalg.norm(model.opt.gravity))
    m.opt.gravity[:] = (-g * np.sin(d.slope), 0.0, -g * np.cos(d.slope))
    return m


def delay_targets(targets: np.ndarray, latency: int, stand: np.ndarray) -> np.ndarray:
    """Leg targets ``[..., T, 12]`` lagging ``latency`` cycles: ``stand[12]``
    for the first ``latency`` cycles, then ``targets[t - latency]``."""
    if latency == 0:
        return targets
    out = np.empty_like(targets)
    out[..., :latency, :] = stand
    out[..., latency:, :] = targets[..., :-latency, :]
    return out


def push_steps(d: Disturbance, timestep: float) -> tuple[int, int, np.ndarray]:
    """``(first, n, force[3])``: the push acts on physics steps ``first ..
    first + n - 1`` (step k runs from ``k * timestep``) with ``force`` N, so
    its impulse is ``d.push`` exactly."""
    first = int(round(d.push_start / timestep))
    n = max(1, int(round(d.push_duration / timestep)))
    f = d.push / (n * timestep)
    force = np.array([f * np.cos(d.push_angle), f * np.sin(d.push_angle), 0.0])
    return first, n, force


def _as_disturbances(disturbances, b: int):
    """``disturbances`` (None, one, or k dividing ``b``: walk i takes number
    i % k) as a tuple of ``b``, or None when none disturbs."""
    if disturbances is None:
        return None
    if isinstance(disturbances, Disturbance):
        disturbances = (disturbances,)
    # A batch of walks repeated (a sweep's vmap): walk i takes disturbance i % k.
    disturbances = tile_disturbances(tuple(disturbances), b)
    return None if all(d.none for d in disturbances) else disturbances


def tile_disturbances(dists, b: int) -> tuple[Disturbance, ...]:
    """``dists`` (K dividing ``b``) repeated to ``b`` walks, walk i taking
    number i % K; none at all gives ``b`` of :data:`NO_DISTURBANCE`."""
    if dists is None:
        return (NO_DISTURBANCE,) * b
    k = len(dists)
    if k == 0 or b % k:
        raise ConfigError(f"{k} disturbances for {b} walks")
    return tuple(dists) * (b // k)


def draw_of(draw) -> int:
    """The draw number a host callback receives (broadcast over a vmapped
    batch: every element is the same)."""
    return int(np.asarray(draw).reshape(-1)[0])


@functools.lru_cache(maxsize=8)
def env(cfg: humanoid.HumanoidConfig) -> humanoid.HumanoidEnv:
    """The MJX environment of ``cfg``, built once."""
    return humanoid.HumanoidEnv(cfg)


# -- MuJoCo C ------------------------------------------------------------------


def n_threads() -> int:
    """Threads for MuJoCo C rollouts: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class CPhysics:
    """Batched MuJoCo C walks (float64) for host callbacks.

    ``walk(qpos0[B, nq], qvel0[B, nv], targets[B, T, 12]) -> obs[B, T, 15]``
    (float64, :data:`OBS` after each 0.01 s control cycle; ``run``: float32):
    arms at 0, the leg servo targets held for the cycle's ``n_substeps``
    physics steps, one ``mujoco.rollout`` over the batch on a pool of
    :func:`n_threads` threads (:meth:`rollout`, any controls).
    ``start`` / ``step`` are the same physics one cycle at a time (the closed
    loop). Each row is computed independently: a batch's split over devices
    or threads does not change a number.
    """

    def __init__(self, env: humanoid.HumanoidEnv, threads: int | None = None):
        self.env = env
        self.model = env.mj_model
        self.threads = n_threads() if threads is None else threads
        self._datas = [mujoco.MjData(self.model) for _ in range(self.threads)]
        self._pool = None
        self._steppers = {}  # batch size -> _Stepper (the closed loop's batch)
        self._plans = {}  # (disturbances, B) -> step's models and pushes
        self._lock = threading.Lock()
        r, m = env.robot, self.model
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(m, self._spec)
        self._int_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.n_int_state = mujoco.mj_stateSize(m, self._int_spec)
        # Where the controls sit in the integration state: before them come
        # time, qpos, qvel, act and the warm start (mj_getState's order).
        st = mujoco.mjtState
        before = (st.mjSTATE_TIME | st.mjSTATE_QPOS | st.mjSTATE_QVEL
                  | st.mjSTATE_ACT | st.mjSTATE_WARMSTART)  # fmt: skip
        self._ctrl_adr = mujoco.mj_stateSize(m, before)
        base = mujoco.MjData(m)
        mujoco.mj_resetData(m, base)
        self._base = base
        sd = r.mj_model.nsensordata  # the added sensors come after the robot's
        self._foot_adr = np.array([sd, sd + 3])
        self._com_adr = sd + 6
        self._quat_adr = r.quat_adr
        self._gyro_adr = r.gyro_adr
        self._models = {}  # Disturbance.model_key -> the disturbed model copy

    def model_for(self, d: Disturbance) -> mujoco.MjModel:
        """The model a walk with disturbance ``d`` steps (one copy per set of
        model variations, kept)."""
        if not d.changes_model:
            return self.model
        key = d.model_key
        if key not in self._models:
            self._models[key] = disturbed_model(self.model, self.env.robot, d)
        return self._models[key]

    def _push_forces(self, dists, n_phys: int) -> np.ndarray:
        """``xfrc_applied`` ``[B, n_phys, nbody * 6]`` of pushes ``dists``."""
        m = self.model
        out = np.zeros((len(dists), n_phys, m.nbody * 6))
        b = int(self.env.robot.root_body)
        for i, d in enumerate(dists):
            if d.push > 0:
                first, n, force = push_steps(d, m.opt.timestep)
                out[i, first : first + n, 6 * b : 6 * b + 3] = force
        return out

    def initial_state(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """``FULLPHYSICS`` states ``[B, n]`` at rest in ``qpos``, ``qvel``
        (uses the shared scratch data: ``run`` calls it under the lock)."""
        m, d = self.model, self._base
        out = np.empty((len(qpos), self._nstate))
        for i in range(len(qpos)):
            mujoco.mj_resetData(m, d)
            d.qpos[:] = qpos[i]
            d.qvel[:] = qvel[i]
            mujoco.mj_getState(m, d, out[i], self._spec)
        return out

    def _observe(self, qpos, qvel, sens) -> np.ndarray:
        """:data:`OBS` (float32) from ``qpos``, ``qvel`` and sensor data."""
        q = sens[..., self._quat_adr : self._quat_adr + 4]
        upright = humanoid.upright(q)
        fa, ca = self._foot_adr, self._com_adr
        obs = np.concatenate(
            [
                qpos[..., :3],
                qvel[..., :1],
                upright[..., None],
                sens[..., ca : ca + 3],
                sens[..., fa[0] : fa[0] + 3],
                sens[..., fa[1] : fa[1] + 3],
                humanoid.quat_to_yaw(qpos[..., 3:7])[..., None],
            ],
            axis=-1,
        )
        return obs

    def _senses(self, sens) -> np.ndarray:
        qa, ga, fa = self._quat_adr, self._gyro_adr, self._foot_adr
        soles = sens[..., fa + 2] - self.env.robot.foot_half_size[2]
        return np.concatenate(
            [sens[..., qa : qa + 4], sens[..., ga : ga + 3], soles], axis=-1
        ).astype(np.float32)

    def rollout(self, qpos0, qvel0, ctrl, disturbances=None,
                until_fall: bool = False) -> tuple[np.ndarray, ...]:  # fmt: skip
        """``(qpos, qvel, sensordata)`` (float64, ``[B, T, .]``) after each
        control cycle of controls ``ctrl[B, T, nu]`` (each held for the
        cycle's ``n_substeps`` physics steps), from rest in ``qpos0``,
        ``qvel0``: the one ``mujoco.rollout`` call. ``disturbances`` (one
        :class:`Disturbance` per walk, or None) give each walk its model copy
        and its push (``xfrc_applied`` in the controls); their latency is the
        caller's (:meth:`walk`). ``until_fall``: a walk stops once it has
        fallen (:meth:`_rollout_until_fall`): its records up to and
        including the cycle it is first seen fallen are the full walk's bit
        for bit, the later ones repeat that cycle's."""
        b, t = ctrl.shape[:2]
        n_sub, m = self.env.config.n_substeps, self.model
        ctrl = np.repeat(np.asarray(ctrl, np.float64), n_sub, axis=1)
        dists = _as_disturbances(disturbances, b)
        models, spec = m, mujoco.mjtState.mjSTATE_CTRL
        if dists is not None:
            models = [self.model_for(d) for d in dists]
            if any(d.push > 0 for d in dists):
                xfrc = self._push_forces(dists, t * n_sub)
                ctrl = np.concatenate([ctrl, xfrc], axis=-1)
                spec = spec | mujoco.mjtState.mjSTATE_XFRC_APPLIED
        if until_fall:
            return self._rollout_until_fall(qpos0, qvel0, ctrl, dists, spec, t)
        with self._lock:  # one rollout at a time on the pool and its datas
            state0 = self.initial_state(qpos0, qvel0)
            if self._pool is None:
                self._pool = mj_rollout.Rollout(nthread=self.threads)
            state, sens = self._pool.rollout(
                models, self._datas, state0, ctrl, control_spec=int(spec),
                skip_checks=False,
            )  # fmt: skip
        state, sens = state[:, n_sub - 1 :: n_sub], sens[:, n_sub - 1 :: n_sub]
        qpos = state[..., 1 : 1 + m.nq]  # the state starts with the time
        qvel = state[..., 1 + m.nq : 1 + m.nq + m.nv]
        return qpos, qvel, sens

    def _rollout_until_fall(self, qpos0, qvel0, ctrl, dists, spec, t: int):
        """:meth:`rollout` in chunks of :data:`FALL_CHUNK` cycles on a
        ``mujoco.batch.Batch`` (the closed loop's rows, which carry the
        solver's warm start: the same steps as ``mujoco.rollout``'s, bit for
        bit, tested), each chunk walking only the walks still up: after each,
        a walk whose last cycle is fallen (:func:`humanoid.fallen` of its
        float32 observation, by a margin of :data:`FALL_MARGIN`, so that the
        evaluator's own test on those float32 numbers sees the fall there too)
        stops, its remaining records repeating that cycle's. A fitness that
        scores a walk up to its first fall (``fitness3d.score_walk``) is the
        same to the bit, at the cost of the walks still up: evolution walks
        many genomes that fall within a second or two."""
        b, m, n_sub = len(qpos0), self.model, self.env.config.n_substeps
        state0, _ = self.start(qpos0, qvel0)
        qpos = np.zeros((b, t, m.nq))
        qvel = np.zeros((b, t, m.nv))
        sens = np.zeros((b, t, m.nsensordata))
        record = ("qpos", "qvel", "sensordata")
        cfg = self.env.config
        with self._lock:
            st = self._stepper(b)
            st.use_models(self._plan(dists, b)[0])  # the pushes are in ctrl
            st.batch.state[:] = state0
            alive = np.arange(b)
            for c0 in range(0, t, FALL_CHUNK):
                c1 = min(t, c0 + FALL_CHUNK)
                rec = st.batch.rollout(
                    nstep=(c1 - c0) * n_sub, ids=alive, record=record,
                    control=ctrl[alive, c0 * n_sub : c1 * n_sub],
                    control_spec=int(spec),
                )  # fmt: skip
                for out, key in zip((qpos, qvel, sens), record, strict=True):
                    out[alive, c0:c1] = rec[key][:, n_sub - 1 :: n_sub]
                last = self._observe(
                    qpos[alive, c1 - 1], qvel[alive, c1 - 1], sens[alive, c1 - 1]
                ).astype(np.float32)
                finite = np.all(np.isfinite(last), axis=-1)
                down = humanoid.fallen(
                    last[:, 4] + FALL_MARGIN, last[:, 2] + FALL_MARGIN, finite, cfg
                )
                if c1 < t and down.any():
                    gone = alive[down]
                    for out in (qpos, qvel, sens):
                        out[gone, c1:] = out[gone, c1 - 1 : c1]
                    alive = alive[~down]
                if len(alive) == 0:
                    break
        return qpos, qvel, sens

    def walk(self, qpos0, qvel0, targets, disturbances=None,
             until_fall: bool = False) -> np.ndarray:  # fmt: skip
        """Open-loop walks of leg targets ``[B, T, 12]``: ``obs[B, T, 15]``
        (float64); ``disturbances``: one :class:`Disturbance` per walk (or
        one for all), None for none; ``until_fall``: :meth:`rollout`'s."""
        qpos0, qvel0 = np.asarray(qpos0, np.float64), np.asarray(qvel0, np.float64)
        targets = np.asarray(targets, np.float64)
        b, t = targets.shape[:2]
        if b == 0:
            return np.zeros((0, t, N_OBS))
        dists = _as_disturbances(disturbances, b)
        if dists is not None and any(d.latency for d in dists):
            stand = self.env.robot.stand_qpos[self.env.robot.leg_qpos_adr]
            lags = [d.latency for d in dists]
            targets = np.stack(
                [delay_targets(x, n, stand) for x, n in zip(targets, lags, strict=True)]
            )
        ctrl = np.zeros((b, t, self.model.nu))
        ctrl[:, :, self.env.robot.leg_actuator] = targets
        return self._observe(*self.rollout(qpos0, qvel0, ctrl, dists, until_fall))

    def run(self, qpos0, qvel0, targets, disturbances=None,
            until_fall: bool = False) -> np.ndarray:  # fmt: skip
        """:meth:`walk` in float32 (what JAX receives)."""
        obs = self.walk(qpos0, qvel0, targets, disturbances, until_fall)
        return obs.astype(np.float32)

    def __call__(self, qpos0, qvel0, targets):
        """The open-loop host callback: any leading batch dims (a sweep's vmap)."""
        lead = targets.shape[:-2]
        t = targets.shape[-2]
        out = self.run(
            np.reshape(qpos0, (-1, qpos0.shape[-1])),
            np.reshape(qvel0, (-1, qvel0.shape[-1])),
            np.reshape(targets, (-1, t, targets.shape[-1])),
        )
        return out.reshape(lead + (t, N_OBS))

    # -- one cycle at a time (the closed loop) --------------------------------

    def start(self, qpos0, qvel0) -> tuple[np.ndarray, np.ndarray]:
        """``(state[B, n_int_state] float64, senses[B, 9])`` of walks starting
        at rest in ``qpos0``, ``qvel0``: the integration state as ``run``
        starts it (taken before ``mj_forward`` evaluates the sensors, so it is
        exactly the open loop's), and what the feedback reads there."""
        m, d = self.model, self._base
        b = len(qpos0)
        state = np.empty((b, self.n_int_state))
        sens = np.empty((b, m.nsensordata))
        with self._lock:  # self._base is shared
            for i in range(b):
                mujoco.mj_resetData(m, d)
                d.qpos[:] = qpos0[i]
                d.qvel[:] = qvel0[i]
                mujoco.mj_getState(m, d, state[i], self._int_spec)
                mujoco.mj_forward(m, d)
                sens[i] = d.sensordata
        return state, self._senses(sens)

    def step(self, state, q_leg, disturbances=None, skip=None):
        """One control cycle of leg targets ``q_leg[B, 12]`` (arms at 0) from
        integration states ``state[B, n]``: ``(state, obs[B, 15], senses[B, 9])``.

        One ``mujoco.batch.Batch`` call steps the whole batch in C on
        :attr:`threads` threads: it loads each walk's row into an MjData,
        steps, and saves the row back, bit for bit the loop of ``mj_setState``
        / ``mj_step`` / ``mj_getState`` (tested), so the rows in JAX stay the
        walks. ``disturbances`` (one per walk, or None): each walk's model
        copy, and its push set in ``xfrc_applied`` before every physics step
        (the steps of :meth:`rollout`'s push); the latency and IMU noise are
        the caller's (:func:`closed_loop`). ``skip`` (bool ``[B]``, or None):
        walks not stepped: their state comes back as it went in, their
        observation and senses are left to the caller."""
        b = len(state)
        m, n_sub = self.model, self.env.config.n_substeps
        if b == 0:  # no walk (a mujoco.batch holds at least one)
            empty = np.zeros((0, N_OBS + N_SENSE), np.float32)
            return np.zeros((0, self.n_int_state)), empty[:, :N_OBS], empty[:, N_OBS:]
        with self._lock:  # one call at a time on a batch and its rows
            st = self._stepper(b)
            models, pushes = self._plan(disturbances, b)
            st.use_models(models)
            st.batch.state[:] = state
            st.ctrl[:] = 0.0
            st.ctrl[:, self.env.robot.leg_actuator] = q_leg
            ids = None  # every walk (a list of all of them steps slower)
            if skip is not None and np.any(skip):
                ids = np.flatnonzero(~np.asarray(skip))
            if ids is not None and len(ids) == 0:
                pass  # every walk skipped
            elif pushes is None:
                st.batch.step(ids=ids, nstep=n_sub)
            else:
                rows, first, last, force = pushes
                root = int(self.env.robot.root_body)
                for _ in range(n_sub):
                    k = np.round(st.time[rows] / m.opt.timestep)
                    on = (first <= k) & (k < last)
                    st.xfrc[rows, root, :3] = np.where(on[:, None], force, 0.0)
                    st.batch.step(ids=ids, nstep=1)
            state, nq = st.batch.state.copy(), m.nq
            qpos, qvel = state[:, 1 : 1 + nq], state[:, 1 + nq : 1 + nq + m.nv]
            obs = self._observe(qpos, qvel, st.sensordata).astype(np.float32)
            return state, obs, self._senses(st.sensordata)

    def _stepper(self, b: int) -> _Stepper:
        """The batch of ``b`` walks that :meth:`step` runs (one per size,
        kept; the rows are overwritten at every call)."""
        if b not in self._steppers:
            if len(self._steppers) >= 8:
                self._steppers.pop(next(iter(self._steppers)))
            self._steppers[b] = _Stepper(mj_batch.Batch(self.model, b, self.threads))
        return self._steppers[b]

    def _plan(self, disturbances, b: int):
        """``(models, pushes)`` of :meth:`step`'s walks: a model per walk
        (None: all the one model) and the pushed walks ``(rows, first, last,
        force[., 3])`` (None: no push), kept per set of disturbances."""
        if disturbances is None:
            return None, None
        if not isinstance(disturbances, (Disturbance, tuple)):
            disturbances = tuple(disturbances)  # a list: hashable as a key
        key = (disturbances, b)
        if key not in self._plans:
            if len(self._plans) >= 64:
                self._plans.pop(next(iter(self._plans)))
            dists = _as_disturbances(disturbances, b)
            models = pushes = None
            if dists is not None:
                models = tuple(self.model_for(d) for d in dists)
                if all(mi is self.model for mi in models):
                    models = None
                rows = [i for i, d in enumerate(dists) if d.push > 0]
                if rows:
                    dt = self.model.opt.timestep
                    steps = [push_steps(dists[i], dt) for i in rows]
                    first = np.array([p[0] for p in steps])
                    last = first + np.array([p[1] for p in steps])
                    force = np.stack([p[2] for p in steps])
                    pushes = np.array(rows), first, last, force
            self._plans[key] = models, pushes
        return self._plans[key]


@dataclasses.dataclass
class _Stepper:
    """A ``mujoco.batch.Batch`` of :meth:`CPhysics.step` and views of its
    rows and outputs."""

    batch: mj_batch.Batch
    models: tuple | None = None  # what set_models last gave it

    def __post_init__(self):
        bt = self.batch
        self.ctrl, self.time = bt.bind("ctrl"), bt.bind("time")
        self.xfrc, self.sensordata = bt.bind("xfrc_applied"), bt.bind("sensordata")

    def use_models(self, models: tuple | None) -> None:
        """Give the batch a model per walk (None: the one model), unless it
        has them already (``CPhysics._plan`` keeps the tuple per set)."""
        if self.models is not models:
            self.batch.set_models(models)
            self.models = models


@functools.lru_cache(maxsize=8)
def c_physics(cfg: humanoid.HumanoidConfig) -> CPhysics:
    """The :class:`CPhysics` of ``cfg``, built once."""
    return CPhysics(env(cfg))


def c_rollout(env: humanoid.HumanoidEnv, ctrls) -> np.ndarray:
    """The MuJoCo C reference of :func:`mjx_ctrl_rollout`: controls
    ``ctrls[T, nu]`` (arms included) from the ``stand`` keyframe at rest,
    ``qpos[T, nq]`` after each 0.01 s control cycle (float64)."""
    qpos0 = np.asarray(env.robot.stand_qpos, np.float64)[None]
    qvel0 = np.zeros((1, env.mj_model.nv))
    ctrls = np.asarray(ctrls, np.float64)[None]
    return CPhysics(env, threads=1).rollout(qpos0, qvel0, ctrls)[0][0]


def n_steps(seconds: float) -> int:
    """Control cycles of a walk of ``seconds`` (a ``ConfigError`` unless
    positive)."""
    if not (np.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"seconds must be positive, got {seconds}")
    return max(1, int(round(seconds / DT)))


def servo_targets(env: humanoid.HumanoidEnv, genes, steps: int) -> np.ndarray:
    """The leg servo targets ``[N, steps, 12]`` that ``env`` gives its legs
    (``Controller.rollout_genes``: oscillator from rest, the env's joint
    reading and crossing rule), as the 3-D evaluator computes them."""
    return np.asarray(
        _targets_jit(
            jnp.asarray(genes, jnp.float32),
            env.osc_params,
            env.config.reading,
            env.feet,
            steps,
        )  # fmt: skip
    )


def _targets(genes, osc, reading, feet, steps):
    return Controller(osc=osc, reading=reading, feet=feet).rollout_genes(genes, steps)


_targets_jit = jax.jit(_targets, static_argnums=(2, 4))


def first_fall(obs, qpos0, cfg: humanoid.HumanoidConfig) -> dict:
    """Walks ``obs[N, T, 15]`` from ``qpos0[N, nq]`` scored up to their first
    fall (``humanoid.fallen``): ``first_fall_s`` (the end if none),
    ``forward_m`` and ``lateral_m`` (the root at the first fall or the end,
    from the start) and ``fell`` (bool), each ``[N]``. NumPy: float64 walks stay
    float64."""
    obs = np.asarray(obs)
    n, t = obs.shape[:2]
    finite = np.all(np.isfinite(obs), axis=-1)
    fell = humanoid.fallen(obs[..., 4], obs[..., 2], finite, cfg)
    any_fall = fell.any(axis=1)
    first = np.where(any_fall, fell.argmax(axis=1), t - 1)
    rows = np.arange(n)
    return {
        "first_fall_s": np.where(any_fall, (first + 1) * DT, t * DT),
        "forward_m": obs[rows, first, 0] - qpos0[:, 0],
        "lateral_m": np.abs(obs[rows, first, 1] - qpos0[:, 1]),
        "fell": any_fall,
    }


def c_walk(env: humanoid.HumanoidEnv, targets, noise: float = 0.0, seed: int = 0,
           disturbances=None, obs_out: list | None = None,
           until_fall: bool = False):  # fmt: skip
    """MuJoCo C walks (float64) of leg servo targets ``targets[N, T, 12]``
    (arms at 0) from the ``stand`` keyframe plus, with ``noise > 0``, that
    many rad of Gaussian noise on every joint (``humanoid.starts``' per-start
    streams from ``seed``), each with its :class:`Disturbance`
    (``disturbances``: N, one, or None), scored up to the first fall
    (:func:`first_fall`). ``obs_out``: a list that receives the walks' obs.
    ``until_fall``: a walk stops once fallen (:meth:`CPhysics.rollout`; the
    same score: the float32 test with its margin implies this float64 one).
    """
    targets = np.asarray(targets, np.float64)
    qpos0, qvel0 = humanoid.starts(env.robot, len(targets), noise, seed=seed)
    obs = c_physics(env.config).walk(qpos0, qvel0, targets, disturbances, until_fall)
    if obs_out is not None:
        obs_out.append(obs)
    return first_fall(obs, qpos0, env.config)


def c_first_fall(genes, seconds: float, env_config=None, noise: float = 0.0,
                 seed: int = 0, fb=None, disturbances=None,
                 obs_out: list | None = None,
                 until_fall: bool = False) -> dict:  # fmt: skip
    """Genomes ``genes[N, 53]`` walking ``seconds`` in MuJoCo C (float64),
    arms at 0, from the starts of :func:`c_walk`, each with its
    :class:`Disturbance` (``disturbances``: N, one, or None), scored up to the
    first fall (what :func:`first_fall` returns; ``obs_out``, a list,
    receives the walks' obs). ``until_fall``: the walks stop once fallen,
    open loop (:func:`c_walk`) and closed (:func:`closed_loop`; its float32
    observations are the ones this scores, so the fall is the same): the
    same result.

    With feedback ``fb`` (a ``feedback.FeedbackConfig``, every gain set) the
    walks run closed-loop
    (:func:`closed_loop` in MuJoCo C; the starts rounded to float32 as they
    enter JAX)."""
    cfg = humanoid.default_config() if env_config is None else env_config
    e = env(cfg)
    genes = np.atleast_2d(np.asarray(genes, np.float32))
    t = n_steps(seconds)
    if fb is None or not fb.on:
        return c_walk(e, servo_targets(e, genes, t), noise, seed, disturbances,
                      obs_out, until_fall)  # fmt: skip
    r = e.robot
    n = len(genes)
    qpos, qvel = humanoid.starts(r, n, noise, seed=seed)
    G = np.broadcast_to(
        feedback.matrix(fb, r, cfg.reading), (n, 12, len(feedback.SIGNALS))
    )
    W, mu = genome.decode(jnp.asarray(genes))
    osc = e.osc_params
    dists = _as_disturbances(disturbances, n)

    def walk(W, mu, G, q, v):
        return closed_loop("c", cfg, W, mu, G, q, v, t, osc, dists,
                           until_fall=until_fall)  # fmt: skip

    obs = jax.jit(walk)(W, mu, jnp.asarray(G), jnp.asarray(qpos, jnp.float32),
                        jnp.asarray(qvel, jnp.float32))  # fmt: skip
    if obs_out is not None:
        obs_out.append(np.asarray(obs))
    return first_fall(np.asarray(obs), qpos, cfg)


def observe_c(cphys: CPhysics, qpos0, qvel0, targets, disturbances=None,
              draw=None, until_fall: bool = False):  # fmt: skip
    """Open loop in MuJoCo C from inside jit: ``obs[..., T, 15]``.
    ``disturbances``: a tuple of K, walk ``i`` of the flattened batch taking
    ``disturbances[i % K]`` (the evaluator's genome-major rows), or None;
    with a traced ``draw``, a host function ``draw -> tuple of K``.
    ``until_fall``: each walk stops once fallen, its later observations
    repeating the cycle it was seen fallen (:meth:`CPhysics.rollout`)."""
    shape = jax.ShapeDtypeStruct(targets.shape[:-1] + (N_OBS,), jnp.float32)
    if disturbances is None and not until_fall:
        host = cphys
    else:
        host = _OpenLoop(cphys, disturbances, until_fall)
    args = (qpos0, qvel0, targets) + (() if draw is None else (draw,))
    return jax.pure_callback(host, shape, *args, vmap_method="broadcast_all")


class _OpenLoop:
    """The open-loop host callback of :func:`observe_c` with disturbances or
    walks that stop at their fall."""

    def __init__(self, cphys: CPhysics, disturbances, until_fall: bool):
        self.cphys = cphys
        self.until_fall = until_fall
        self.dists = (
            disturbances
            if disturbances is None or callable(disturbances)
            else tuple(disturbances)
        )

    def __call__(self, qpos0, qvel0, targets, draw=None):
        lead, t = targets.shape[:-2], targets.shape[-2]
        targets = np.reshape(targets, (-1, t, targets.shape[-1]))
        dists = self.dists(draw_of(draw)) if draw is not None else self.dists
        if dists is not None:
            dists = tile_disturbances(dists, len(targets))
        out = self.cphys.run(
            np.reshape(qpos0, (-1, qpos0.shape[-1])),
            np.reshape(qvel0, (-1, qvel0.shape[-1])),
            targets,
            dists,
            self.until_fall,
        )
        return out.reshape(lead + (t, N_OBS))


def _as_bits(state: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(state, np.float64).view(np.uint32)


def _from_bits(bits) -> np.ndarray:
    return np.ascontiguousarray(bits, np.uint32).view(np.float64)


def _c_start(cphys: CPhysics, qpos0, qvel0):
    """``(bits[B, 2n] uint32, senses[B, 9])`` from inside jit."""
    b = qpos0.shape[:-1]

    def host(qpos, qvel):
        qpos, qvel = np.asarray(qpos), np.asarray(qvel)  # NumPy: no JAX ops per walk
        lead = qpos.shape[:-1]
        state, senses = cphys.start(
            np.reshape(qpos, (-1, qpos.shape[-1])),
            np.reshape(qvel, (-1, qvel.shape[-1])),
        )
        return (
            _as_bits(state).reshape(lead + (-1,)),
            senses.reshape(lead + (N_SENSE,)),
        )

    shapes = (
        jax.ShapeDtypeStruct(b + (2 * cphys.n_int_state,), jnp.uint32),
        jax.ShapeDtypeStruct(b + (N_SENSE,), jnp.float32),
    )
    return jax.pure_callback(host, shapes, qpos0, qvel0, vmap_method="broadcast_all")


def _c_step(cphys: CPhysics, bits, q_leg, disturbances=None, draw=None, held=None):
    """``(bits, obs[B, 15], senses[B, 9])``: one cycle from inside jit
    (``disturbances`` a tuple, or with a traced ``draw`` a host function
    ``draw -> tuple``, as in :func:`observe_c`). ``held``: ``(down[B],
    obs[B, 15], senses[B, 9])``: the walks ``down`` are not stepped and give
    back that observation and those senses (:func:`_c_until_fall`).

    The cycle's inputs cross to the host as one ``uint32`` array and its
    outputs come back as one (:func:`_pack`; each argument of a
    ``jax.pure_callback`` costs about 40 us a call on this CPU, a cycle at
    16 robots about 500 us of physics): the raw bits, so nothing is
    rounded."""
    n = bits.shape[-1]
    parts = [bits, q_leg]
    if held is not None:
        down, last_obs, last_senses = held
        parts += [down[..., None], last_obs, last_senses]
    cols = np.cumsum([0] + [x.shape[-1] for x in parts])  # each part's columns
    spans = list(zip(cols[1:-1], cols[2:], strict=True))  # those after the bits

    def host(packed, *draw):
        packed = np.asarray(packed)  # NumPy: no JAX ops per cycle
        lead = packed.shape[:-1]
        flat = packed.reshape(-1, packed.shape[-1])
        q, *rest = (np.ascontiguousarray(flat[:, a:z]) for a, z in spans)
        q = q.view(np.float32)
        dists = disturbances if not draw else disturbances(draw_of(draw[0]))
        skip = None
        if rest:
            skip = rest[0][:, 0] != 0
            last_obs, last_senses = rest[1].view(np.float32), rest[2].view(np.float32)
        state, obs, senses = cphys.step(_from_bits(flat[:, :n]), q, dists, skip)
        if skip is not None and skip.any():
            obs[skip], senses[skip] = last_obs[skip], last_senses[skip]
        out = np.concatenate(
            [_as_bits(state), obs.view(np.uint32), senses.view(np.uint32)], axis=-1
        )
        return out.reshape(lead + (-1,))

    out = jax.ShapeDtypeStruct(bits.shape[:-1] + (n + N_OBS + N_SENSE,), jnp.uint32)
    args = (_pack(parts),) + (() if draw is None else (draw,))
    out = jax.pure_callback(host, out, *args, vmap_method="broadcast_all")
    obs = jax.lax.bitcast_convert_type(out[..., n : n + N_OBS], jnp.float32)
    senses = jax.lax.bitcast_convert_type(out[..., n + N_OBS :], jnp.float32)
    return out[..., :n], obs, senses


def _pack(parts):
    """``parts`` (``uint32``, ``float32`` or ``bool`` arrays of the same
    leading shape) side by side as one ``uint32`` array: floats as their raw
    bits, booleans as 0 / 1."""
    def u32(x):
        if x.dtype == jnp.float32:
            return jax.lax.bitcast_convert_type(x, jnp.uint32)
        if x.dtype not in (jnp.uint32, jnp.bool_):
            raise TypeError(f"cannot pack {x.dtype} exactly as uint32")
        return x.astype(jnp.uint32)

    return jnp.concatenate([u32(x) for x in parts], axis=-1)


def _c_loop_physics(cphys: CPhysics, env_cfg, qpos0, qvel0, until_fall: bool,
                    disturbances=None, draw=None):  # fmt: skip
    """``(phys0, senses0, physics)`` of a closed loop in MuJoCo C:
    ``physics(phys, q) -> (phys, obs, senses)`` one cycle (:func:`_c_step`
    with ``disturbances`` and ``draw``), its state the raw bits, or with
    ``until_fall`` the state of :func:`_c_until_fall`."""
    bits0, senses0 = _c_start(cphys, qpos0, qvel0)
    if until_fall:
        phys0, physics = _c_until_fall(
            cphys, env_cfg, bits0, senses0,
            lambda bits, q, held: _c_step(cphys, bits, q, disturbances, draw, held),
        )  # fmt: skip
        return phys0, senses0, physics

    def physics(bits, q):
        return _c_step(cphys, bits, q, disturbances, draw)

    return bits0, senses0, physics


def _c_until_fall(cphys: CPhysics, env_cfg, bits0, senses0, step):
    """The closed loop's MuJoCo C physics when walks stop at their fall:
    ``(phys0, physics)``, whose state carries with the raw bits whether each
    walk is down and its last observation and senses. A walk is down once
    :func:`humanoid.fallen` of its float32 observation (the test
    ``fitness3d.score_walk`` scores with) says so; from the next cycle on it
    is no longer stepped and repeats that observation, so every cycle up to
    its first fall is the full walk's bit for bit. ``step(bits, q, held)``
    is the loop's :func:`_c_step`."""
    b = senses0.shape[0]
    phys0 = (bits0, jnp.zeros((b,), bool), jnp.zeros((b, N_OBS), jnp.float32),
             senses0)  # fmt: skip

    def physics(phys, q):
        bits, down, last_obs, last_senses = phys
        bits, obs, senses = step(bits, q, (down, last_obs, last_senses))
        finite = jnp.all(jnp.isfinite(obs), axis=-1)
        down = down | humanoid.fallen(obs[:, 4], obs[:, 2], finite, env_cfg)
        return (bits, down, obs, senses), obs, senses

    return phys0, physics


# -- MJX --------------------------------------------------------------------------


def _mjx_obs(env: humanoid.HumanoidEnv, d):
    """:data:`OBS` and the senses ``[9]`` of MJX data ``d``."""
    r = env.robot
    feet = jnp.asarray(r.foot_geoms)
    quat = d.sensordata[r.quat_adr : r.quat_adr + 4]
    upright = humanoid.upright(quat)
    obs = jnp.concatenate(
        [
            d.qpos[:3],
            d.qvel[:1],
            upright[None],
            d.subtree_com[r.root_body],
            d.geom_xpos[feet[0]],
            d.geom_xpos[feet[1]],
            humanoid.quat_to_yaw(d.qpos[3:7])[None],
        ]
    )
    gyro = d.sensordata[r.gyro_adr : r.gyro_adr + 3]
    senses = jnp.concatenate([quat, gyro, env.sole_bottoms(d)])
    return obs, senses


def _mjx_start(env: humanoid.HumanoidEnv, qpos0, qvel0):
    return env.stand_data.replace(
        qpos=qpos0.astype(jnp.float32), qvel=qvel0.astype(jnp.float32)
    )


def _mjx_ctrl(env: humanoid.HumanoidEnv, q_leg):
    leg_act = jnp.asarray(env.robot.leg_actuator)
    return jnp.zeros(env.mj_model.nu, jnp.float32).at[leg_act].set(q_leg)


def _mjx_observe_one(env: humanoid.HumanoidEnv, qpos0, qvel0, targets):
    def body(d, q_leg):
        d = env.physics(d, _mjx_ctrl(env, q_leg))
        return d, _mjx_obs(env, d)[0]

    return jax.lax.scan(body, _mjx_start(env, qpos0, qvel0), targets)[1]


def observe_mjx(env: humanoid.HumanoidEnv, qpos0, qvel0, targets, disturbances=None,
                draw=None):  # fmt: skip
    """Open loop in MJX: ``obs[B, T, 15]``; ``disturbances`` as in
    :func:`observe_c` (batched model fields and pushes, :func:`mjx_disturbances`;
    with a traced ``draw``, :func:`drawn_arrays`)."""
    b = targets.shape[0]
    if draw is not None:
        fields, push, lat, _ = drawn_arrays(env, disturbances, draw, b)
    else:
        dists = _as_disturbances(disturbances, b)
        if dists is None:
            one = functools.partial(_mjx_observe_one, env)
            return jax.vmap(one)(qpos0, qvel0, targets)
        fields, push, lat = mjx_disturbances(env, dists)
    targets = _delay_jax(env, targets, lat)

    def one(qpos0, qvel0, targets, fields, push):
        m = env.mjx_model.tree_replace(fields)

        def body(d, q_leg):
            d = env.physics(d, _mjx_ctrl(env, q_leg), m, push)
            return d, _mjx_obs(env, d)[0]

        return jax.lax.scan(body, _mjx_start(env, qpos0, qvel0), targets)[1]

    return jax.vmap(one)(qpos0, qvel0, targets, fields, push)


# The mjx.Model fields that a Disturbance's model variations change.
MODEL_FIELDS = ("body_mass", "body_inertia", "body_ipos", "geom_friction",
                "actuator_gainprm", "actuator_biasprm", "actuator_forcerange",
                "opt.gravity")  # fmt: skip


def mjx_disturbances(env: humanoid.HumanoidEnv, dists):
    """Disturbances ``dists`` (B) as MJX arrays: ``(fields, push, latency)``:
    the model fields of :data:`MODEL_FIELDS` ``[B, ...]`` (float32, from
    :func:`disturbed_model`'s copies: the numbers MuJoCo C steps), the push
    ``(t0[B], t1[B], force[B, 3])`` (the physics steps of :func:`push_steps`,
    bounds half a step early so float32 time does not miss one) and the
    latencies ``[B]`` (int)."""
    fields, push, lat = disturbance_arrays(env, dists)
    fields = {f: jnp.asarray(v) for f, v in fields.items()}
    return fields, tuple(jnp.asarray(x) for x in push), lat


def disturbance_arrays(env: humanoid.HumanoidEnv, dists):
    """:func:`mjx_disturbances` as NumPy arrays (float32; latencies int32)."""
    models = {}
    rows = []
    for d in dists:
        if d.model_key not in models:
            models[d.model_key] = disturbed_model(env.mj_model, env.robot, d)
        m = models[d.model_key]
        rows.append([np.asarray(m.opt.gravity) if f == "opt.gravity"
                     else np.asarray(getattr(m, f)) for f in MODEL_FIELDS])  # fmt: skip
    fields = {f: np.stack([r[i] for r in rows]).astype(np.float32)
              for i, f in enumerate(MODEL_FIELDS)}  # fmt: skip
    dt = env.mj_model.opt.timestep
    t0, t1, force = [], [], []
    for d in dists:
        first, n, f = push_steps(d, dt)
        on = d.push > 0
        t0.append((first - 0.5) * dt if on else -1.0)
        t1.append((first + n - 0.5) * dt if on else -1.0)
        force.append(f if on else np.zeros(3))
    push = tuple(np.asarray(x, np.float32) for x in (t0, t1, force))
    lat = np.array([d.latency for d in dists], np.int32)
    return fields, push, lat


def imu_noise(dists, n_steps: int) -> np.ndarray:
    """The IMU noise ``[T, B, 5]`` (tilt [2], gyro [3]; float32) of walks
    ``dists``, each from its own ``noise_seed``."""
    noise = np.zeros((n_steps, len(dists), 5), np.float32)
    for i, d in enumerate(dists):
        if d.imu_noise > 0:
            rng = np.random.default_rng([IMU_STREAM, d.noise_seed])
            noise[:, i] = d.imu_noise * rng.standard_normal((n_steps, 5))
    return noise


def drawn_arrays(env: humanoid.HumanoidEnv, dists_of, draw, b: int,
                 n_steps: int = 0):  # fmt: skip
    """From inside jit, the arrays of draw ``draw`` (traced int32) of the host
    function ``dists_of: draw -> K disturbances``, for ``b`` walks (walk i
    taking number i % K): ``(fields, push, latency[B] int32, noise[T, B, 5])``
    as :func:`mjx_disturbances` and :func:`imu_noise` give them, from one
    ``jax.pure_callback``."""

    def host(draw):
        dists = tile_disturbances(dists_of(draw_of(draw)), b)
        fields, push, lat = disturbance_arrays(env, dists)
        out = fields, push, lat, imu_noise(dists, n_steps)
        lead = np.shape(draw)  # a vmapped draw: the same arrays for each
        return jax.tree.map(lambda x: np.broadcast_to(x, lead + x.shape).copy(), out)

    with jax.ensure_compile_time_eval():
        example = host(np.zeros((), np.int32))
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), example)
    return jax.pure_callback(host, shapes, draw, vmap_method="broadcast_all")


def _delay_jax(env: humanoid.HumanoidEnv, targets, lat: np.ndarray):
    """:func:`delay_targets` of ``targets[B, T, 12]``, row b by ``lat[b]``
    (NumPy, or traced: then always applied)."""
    if isinstance(lat, np.ndarray) and not lat.any():
        return targets
    r = env.robot
    stand = jnp.asarray(r.stand_qpos[r.leg_qpos_adr], targets.dtype)
    idx = jnp.arange(targets.shape[1])[None] - jnp.asarray(lat)[:, None]  # [B, T]
    late = jnp.take_along_axis(targets, jnp.maximum(idx, 0)[..., None], axis=1)
    return jnp.where(idx[..., None] >= 0, late, stand)


def mjx_ctrl_rollout(env: humanoid.HumanoidEnv):
    """Jitted ``(data, ctrls[T, nu]) -> qpos[T, nq]``: MJX physics alone (no
    oscillator, no fall test), ``qpos`` after each 0.01 s control cycle; the
    MJX twin of :func:`c_rollout`."""

    def run(data, ctrls):
        def body(d, u):
            d = env.physics(d, u)
            return d, d.qpos

        return jax.lax.scan(body, data, ctrls)[1]

    return jax.jit(run)


def mjx_walks(seconds: float, env_config: humanoid.HumanoidConfig | None = None,
              keyed: bool = False):  # fmt: skip
    """A jitted ``f(genes[B, 53]) -> metrics`` of B robots walking ``seconds``
    in the MJX env (``humanoid.rollout``), and the simulated seconds.

    Arms held at 0; the env resets a fallen robot and the gait goes on, so
    ``falls`` counts every fall. Metrics per robot: ``falls``,
    ``first_fall_s`` (``seconds`` if none), ``mean_time_to_fall_s`` (time of
    the last fall / falls; ``seconds`` if none), ``distance_m`` (root x
    travelled, summed over resets), ``forward_m`` (root x at the first fall,
    or at the end, minus the start), ``lateral_m`` (|y| there).

    ``keyed``: ``f(genes, keys)`` with a reset key per robot (for
    ``env_config.init_noise > 0``); otherwise every robot resets with key 0.
    """
    e = humanoid.HumanoidEnv(env_config)
    n = n_steps(seconds)

    def one(genes, key):
        s0 = e.reset(key, genes)
        p0 = s0.data.qpos[:3]
        m = humanoid.rollout(e, s0, n)[2]
        return {
            "falls": m["falls"],
            "first_fall_s": m["first_fall_s"],
            "mean_time_to_fall_s": m["mean_time_to_fall_s"],
            "distance_m": m["distance"],
            "forward_m": m["pos_up"][0] - p0[0],
            "lateral_m": jnp.abs(m["pos_up"][1] - p0[1]),
        }

    if keyed:
        return jax.jit(jax.vmap(one)), float(n * DT)

    def unkeyed(genes):
        return jax.vmap(lambda g: one(g, jax.random.key(0)))(genes)

    return jax.jit(unkeyed), float(n * DT)


def evaluate_padded(f, genes: np.ndarray, batch: int) -> dict:
    """Run ``f`` (:func:`mjx_walks`) over ``genes[M, 53]`` in batches of
    exactly ``batch`` (the last padded with copies), so one compiled shape
    serves every call."""
    genes = np.asarray(genes, np.float32)
    parts = []
    for i in range(0, len(genes), batch):
        g = genes[i : i + batch]
        pad = batch - len(g)
        if pad:
            g = np.concatenate([g, np.repeat(g[-1:], pad, 0)])
        r = jax.device_get(f(jnp.asarray(g)))
        parts.append({k: np.asarray(v)[: batch - pad] for k, v in r.items()})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def robustness(genes, seconds: float, n: int, noise: float, seed: int = 0,
               fb=None) -> dict:  # fmt: skip
    """One genome from ``n`` perturbed starts in MJX (:func:`mjx_walks`):
    ``init_noise = noise`` rad on every joint at each reset (the env's own
    option, keys split from ``seed``), arms at 0, with sensory feedback
    ``fb`` (a ``feedback.FeedbackConfig``, none if None). Returns the
    per-robot metrics and their summary."""
    cfg = humanoid.default_config().replace(init_noise=float(noise))
    if fb is not None:
        cfg = cfg.replace(feedback=fb)
    f, s = mjx_walks(seconds, cfg, keyed=True)
    g = jnp.tile(jnp.asarray(genes, jnp.float32), (n, 1))
    keys = jax.random.split(jax.random.key(seed), n)
    m = {k: np.asarray(v) for k, v in jax.device_get(f(g, keys)).items()}
    return {
        "seconds": s,
        "init_noise_rad": float(noise),
        "robots": n,
        "no_fall": int(np.sum(m["falls"] == 0)),
        "first_fall_s_median": float(np.median(m["first_fall_s"])),
        "first_fall_s_min": float(np.min(m["first_fall_s"])),
        "forward_m_mean": float(np.mean(m["forward_m"])),
        "forward_m_min": float(np.min(m["forward_m"])),
        "forward_m_max": float(np.max(m["forward_m"])),
        "per_robot": {k: v.tolist() for k, v in m.items()},
    }


# -- the closed loop ------------------------------------------------------------


def feedback_step(osc, reading: str, feet, W, mu, G, s, senses, eps=None, K=None,
                  cmd=None, v_ref: float = command.V_REF):  # fmt: skip
    """One control cycle of the oscillator with feedback: ``(state, q[12])``.

    The tonic input adds ``G[12, 5] @ feedback.signals`` of the trunk's tilt
    and gyro and the soles' heights (``senses[9]``, read after the previous
    cycle), ``eps[5]`` of IMU noise added to the tilt and gyro read. With
    command gains ``K[4]`` the cycle follows command ``cmd[2]``
    (``command.step``, about the neutral speed ``v_ref``)."""
    tilt, gyro = humanoid.quat_to_tilt(senses[:4]), senses[4:7]
    if eps is not None:
        tilt, gyro = tilt + eps[:2], gyro + eps[2:]
    u = G @ feedback.signals(tilt, gyro, senses[7:9])
    if K is not None:
        legs = Controller(osc=osc, reading=reading, feet=feet)
        return command.step(legs, W, mu, K, s, cmd, v_ref, tonic=osc.tonic + u)
    legs = Controller(osc=osc.replace(tonic=osc.tonic + u), reading=reading, feet=feet)
    s, _, q = legs.step(W, mu, s)
    return s, q


def _cycles(cycle, W, mu, G, s, senses, eps=None, K=None, cmd=None):
    """:func:`feedback_step` (``cycle``, its constants bound) over the batch."""
    return jax.vmap(cycle)(W, mu, G, s, senses, eps, K, cmd)


def closed_loop(impl: str, env_cfg: humanoid.HumanoidConfig, W, mu, G, qpos0, qvel0,
                n_steps: int, osc: oscillator.OscillatorParams,
                disturbances: tuple[Disturbance, ...] | None = None,
                draw=None, max_latency: int = 0, K=None,
                commands=None, v_ref: float = command.V_REF,
                until_fall: bool = False):  # fmt: skip
    """Walks with sensory feedback: ``obs[B, T, 15]`` (module docstring).

    Args:
      impl: ``"c"`` (MuJoCo C, a host call per cycle), else MJX (``"mjx"``).
      env_cfg: the humanoid settings (model, physics options, joint reading,
        crossing rule); its own ``feedback`` is not used: ``G`` is.
      W, mu: ``[B, 12, 12]``, ``[B, 3]``: each walk's decoded genome.
      G: ``[B, 12, 5]`` feedback matrices (``feedback.matrices``); zeros give
        the open loop's walk.
      qpos0, qvel0: ``[B, nq]``, ``[B, nv]`` start states at rest.
      n_steps: T, control cycles (static).
      osc: the oscillator's constants.
      disturbances: one :class:`Disturbance` per walk (static), None for
        none. The targets lag ``latency`` cycles (the standing
        targets first), the tilt and gyro read carry ``imu_noise`` (drawn per
        walk from its ``noise_seed``: ``[T, 5]``, before the run).
      draw: a traced int32 draw number: ``disturbances`` is then a host
        function ``draw -> K disturbances`` (walk i taking number i % K),
        looked up when the walks run (:func:`drawn_arrays`), whose latencies
        are at most ``max_latency`` cycles.
      K, commands: steering (``cpgevo.body.steer``): command gains ``[B, 4]``
        and each walk's commands ``[B, T, 2]``; None: no commands.
      v_ref: the neutral speed command of ``commands`` (static).
      until_fall: MuJoCo C stops stepping a walk once it has fallen, its
        later observations repeating the fall's (:func:`_c_until_fall`: the
        same walk up to its first fall, bit for bit); MJX walks on.
    """
    steer = {} if K is None else {"K": K, "commands": commands, "v_ref": v_ref}
    with jax.ensure_compile_time_eval():  # built once, outside any trace
        e = env(env_cfg)
        cphys = c_physics(env_cfg) if impl == "c" else None
    b = W.shape[0]
    if draw is not None:

        def dists_of(d, fn=disturbances):
            return tile_disturbances(fn(d), b)

        return _disturbed_loop(impl, e, cphys, env_cfg, W, mu, G, qpos0, qvel0,
                               n_steps, osc, dists_of, draw, max_latency,
                               until_fall=until_fall, **steer)  # fmt: skip
    dists = _as_disturbances(disturbances, b)
    if dists is not None:
        return _disturbed_loop(impl, e, cphys, env_cfg, W, mu, G, qpos0, qvel0,
                               n_steps, osc, dists, until_fall=until_fall,
                               **steer)  # fmt: skip

    cycle = functools.partial(feedback_step, osc, env_cfg.reading, e.feet, v_ref=v_ref)

    osc0 = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), oscillator.default_state()
    )
    if impl == "c":
        phys0, senses0, physics = _c_loop_physics(
            cphys, env_cfg, qpos0, qvel0, until_fall
        )
    else:

        def start_one(qp, qv):
            with jax.numpy_rank_promotion("allow"):
                d = mjx.forward(e.mjx_model, _mjx_start(e, qp, qv))
            return d, _mjx_obs(e, d)[1]

        phys0, senses0 = jax.vmap(start_one)(qpos0, qvel0)

        def physics_one(d, q):
            d = e.physics(d, _mjx_ctrl(e, q))
            obs, senses = _mjx_obs(e, d)
            return d, obs, senses

        physics = jax.vmap(physics_one)

    def body(carry, cmd):
        phys, s, senses = carry
        s, q = _cycles(cycle, W, mu, G, s, senses, None, K, cmd)
        phys, obs, senses = physics(phys, q)
        return (phys, s, senses), obs

    xs = None if K is None else jnp.swapaxes(commands, 0, 1)
    obs = jax.lax.scan(body, (phys0, osc0, senses0), xs, length=n_steps)[1]
    return jnp.swapaxes(obs, 0, 1)


def _disturbed_loop(impl: str, e: humanoid.HumanoidEnv, cphys, env_cfg, W, mu, G,
                    qpos0, qvel0, n_steps: int, osc, dists, draw=None,
                    max_latency: int = 0, K=None, commands=None,
                    v_ref: float = command.V_REF,
                    until_fall: bool = False):  # fmt: skip
    """:func:`closed_loop` with a :class:`Disturbance` per walk (``dists``
    a tuple of B, or with a traced ``draw`` a host function of it)."""
    b = W.shape[0]
    stand = jnp.asarray(e.robot.stand_qpos[e.robot.leg_qpos_adr], jnp.float32)
    if draw is None:
        lat = np.array([d.latency for d in dists])
        noise = imu_noise(dists, n_steps)  # tilt [2], gyro [3]
        depth = int(lat.max())
    else:
        fields, push, lat, noise = drawn_arrays(e, dists, draw, b, n_steps)
        depth = max_latency

    cycle = functools.partial(feedback_step, osc, env_cfg.reading, e.feet, v_ref=v_ref)

    osc0 = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), oscillator.default_state()
    )
    if impl == "c":
        phys0, senses0, physics = _c_loop_physics(
            cphys, env_cfg, qpos0, qvel0, until_fall, dists, draw
        )
    else:
        if draw is None:
            fields, push, _ = mjx_disturbances(e, dists)

        def start_one(qp, qv):
            with jax.numpy_rank_promotion("allow"):
                d = mjx.forward(e.mjx_model, _mjx_start(e, qp, qv))
            return d, _mjx_obs(e, d)[1]

        phys0, senses0 = jax.vmap(start_one)(qpos0, qvel0)

        def physics_one(d, q, fields, push):
            d = e.physics(d, _mjx_ctrl(e, q), e.mjx_model.tree_replace(fields), push)
            obs, senses = _mjx_obs(e, d)
            return d, obs, senses

        def physics(phys, q):
            return jax.vmap(physics_one)(phys, q, fields, push)

    # The targets of the last max(latency) cycles, newest first.
    queue0 = jnp.broadcast_to(stand, (b, depth + 1, 12))
    rows, lat = jnp.arange(b), jnp.asarray(lat)

    def body(carry, xs):
        phys, s, senses, queue = carry
        eps, cmd = xs
        s, q = _cycles(cycle, W, mu, G, s, senses, eps, K, cmd)
        queue = jnp.concatenate([q[:, None], queue[:, :-1]], axis=1)
        phys, obs, senses = physics(phys, queue[rows, lat])
        return (phys, s, senses, queue), obs

    carry0 = (phys0, osc0, senses0, queue0)
    cmds = None if K is None else jnp.swapaxes(commands, 0, 1)
    obs = jax.lax.scan(body, carry0, (jnp.asarray(noise), cmds))[1]
    return jnp.swapaxes(obs, 0, 1)
