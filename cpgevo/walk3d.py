"""The one walk backend of the humanoid: every 3-D walk of cpgevo is stepped
here, in MuJoCo C (float64) or MJX (float32), open-loop or with sensory
feedback (beyond the paper).

Callers: the 3-D evaluator (``fitness3d``), the end-of-run check
(``fitness3d.check_walk``), the screening (``screen``), the benchmarks.
Below this module, ``cpgevo.humanoid`` holds the MJX environment (its
``physics`` is the one MJX control cycle, which this module and the balance
learner's ``humanoid.rollout`` both run), the one physics model
(``HumanoidEnv.make_mj_model``: MuJoCo C and MJX step the same model and
sensors), the one fall test (``humanoid.fallen``: tilt, height,
non-finite), the one upright formula (``humanoid.upright``) and the one
start generator (``humanoid.starts``: standing, perturbed, pushed; its
random stream a parameter).

Per control cycle (0.01 s, ``n_substeps`` physics steps, arms at 0) every
walk records :data:`OBS`: the trunk's position and forward speed, its
uprightness, the CoM and both foot boxes' centres.

Open loop (the paper's oscillator: its S_i is constant): a genome's servo
targets do not depend on the body, so they are computed first
(:func:`servo_targets`, ``Controller.rollout_genes``) and simulated in one
go: in MuJoCo C one ``mujoco.rollout`` over the batch (:class:`CPhysics`;
from inside jit :func:`observe_c`, a ``jax.pure_callback``; on the host
:func:`c_walk` / :func:`c_first_fall`, float64, stopped at the first fall),
in MJX :func:`observe_mjx`. :func:`mjx_walks` walks genomes in the MJX env
itself (``humanoid.rollout``: a fallen robot is put back and the gait goes
on, so every fall is counted).

Closed loop (``cpgevo.feedback``): each cycle's tonic input adds ``G @
signals`` of the IMU after the previous cycle, so oscillator and physics
alternate inside one ``lax.scan`` (:func:`closed_loop`)::

    signals = feedback.signals(tilt, gyro, soles)   [B, 5]   (after the last cycle)
    oscillator cycle with tonic + G_b @ signals     -> leg targets q[B, 12]  (JAX)
    one physics cycle of q                          MuJoCo C: a host call; MJX: vmapped
    -> OBS [B, 14], senses (quaternion, gyro, sole bottoms) [B, 9]

MuJoCo C's state crosses JAX between cycles as the raw bits of its float64
integration state (``mjSTATE_INTEGRATION``: time, qpos, qvel, act, the
solver's warm start, controls, ...) viewed as ``uint32``: nothing is rounded,
so stepping cycle by cycle gives ``mujoco.rollout``'s walk bit for bit
(tested). One host call per cycle costs speed (docs/benchmarks.md).
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco import rollout as mj_rollout

from cpgevo import feedback, genome, humanoid, oscillator
from cpgevo.controller import Controller
from cpgevo.errors import ConfigError

# Observation layout per control step (both physics).
OBS = ("x", "y", "z", "vx", "upright", "com_x", "com_y", "com_z",
       "lx", "ly", "lz", "rx", "ry", "rz")  # fmt: skip
N_OBS = len(OBS)
# What the feedback reads after a cycle: the trunk's orientation quaternion
# (w, x, y, z), its gyro (rad/s) and the two soles' bottom heights (m).
N_SENSE = 9
DT = oscillator.CONTROL_PERIOD_S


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

    ``walk(qpos0[B, nq], qvel0[B, nv], targets[B, T, 12]) -> obs[B, T, 14]``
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
        self._steppers = None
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

    def rollout(self, qpos0, qvel0, ctrl) -> tuple[np.ndarray, ...]:
        """``(qpos, qvel, sensordata)`` (float64, ``[B, T, .]``) after each
        control cycle of controls ``ctrl[B, T, nu]`` (each held for the
        cycle's ``n_substeps`` physics steps), from rest in ``qpos0``,
        ``qvel0``: the one ``mujoco.rollout`` call."""
        b, t = ctrl.shape[:2]
        n_sub, m = self.env.config.n_substeps, self.model
        ctrl = np.repeat(np.asarray(ctrl, np.float64), n_sub, axis=1)
        with self._lock:  # one rollout at a time on the pool and its datas
            state0 = self.initial_state(qpos0, qvel0)
            if self._pool is None:
                self._pool = mj_rollout.Rollout(nthread=self.threads)
            state, sens = self._pool.rollout(
                m, self._datas, state0, ctrl, skip_checks=False
            )
        state, sens = state[:, n_sub - 1 :: n_sub], sens[:, n_sub - 1 :: n_sub]
        qpos = state[..., 1 : 1 + m.nq]  # the state starts with the time
        qvel = state[..., 1 + m.nq : 1 + m.nq + m.nv]
        return qpos, qvel, sens

    def walk(self, qpos0, qvel0, targets) -> np.ndarray:
        """Open-loop walks of leg targets ``[B, T, 12]``: ``obs[B, T, 14]``
        (float64)."""
        qpos0, qvel0 = np.asarray(qpos0, np.float64), np.asarray(qvel0, np.float64)
        targets = np.asarray(targets, np.float64)
        b, t = targets.shape[:2]
        if b == 0:
            return np.zeros((0, t, N_OBS))
        ctrl = np.zeros((b, t, self.model.nu))
        ctrl[:, :, self.env.robot.leg_actuator] = targets
        return self._observe(*self.rollout(qpos0, qvel0, ctrl))

    def run(self, qpos0, qvel0, targets) -> np.ndarray:
        """:meth:`walk` in float32 (what JAX receives)."""
        return self.walk(qpos0, qvel0, targets).astype(np.float32)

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

    def step(self, state, q_leg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control cycle of leg targets ``q_leg[B, 12]`` (arms at 0) from
        integration states ``state[B, n]``: ``(state, obs[B, 14], senses[B, 9])``.
        The batch is split over :attr:`threads` threads (MuJoCo releases
        Python's lock while it steps)."""
        state = np.array(state, np.float64)  # a copy: the caller's stays
        b = len(state)
        m, n_sub = self.model, self.env.config.n_substeps
        ctrl = np.zeros((b, m.nu))
        ctrl[:, self.env.robot.leg_actuator] = q_leg
        state[:, self._ctrl_adr : self._ctrl_adr + m.nu] = ctrl
        sens = np.empty((b, m.nsensordata))
        spec = self._int_spec

        def work(j):
            d = self._datas[j]
            for i in range(j, b, self.threads):
                mujoco.mj_setState(m, d, state[i], spec)
                mujoco.mj_step(m, d, n_sub)
                mujoco.mj_getState(m, d, state[i], spec)
                sens[i] = d.sensordata

        with self._lock:
            if self._steppers is None:
                self._steppers = ThreadPoolExecutor(self.threads)
            list(self._steppers.map(work, range(min(self.threads, b))))
        nq = m.nq
        qpos, qvel = state[:, 1 : 1 + nq], state[:, 1 + nq : 1 + nq + m.nv]
        obs = self._observe(qpos, qvel, sens).astype(np.float32)
        return state, obs, self._senses(sens)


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
    """Walks ``obs[N, T, 14]`` from ``qpos0[N, nq]`` scored up to their first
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


def c_walk(env: humanoid.HumanoidEnv, targets, noise: float = 0.0, seed: int = 0):
    """MuJoCo C walks (float64) of leg servo targets ``targets[N, T, 12]``
    (arms at 0) from the ``stand`` keyframe plus, with ``noise > 0``, that
    many rad of Gaussian noise on every joint (``humanoid.starts``' per-start
    streams from ``seed``), scored up to the first fall (:func:`first_fall`).
    """
    targets = np.asarray(targets, np.float64)
    qpos0, qvel0 = humanoid.starts(env.robot, len(targets), noise, seed=seed)
    obs = c_physics(env.config).walk(qpos0, qvel0, targets)
    return first_fall(obs, qpos0, env.config)


def c_first_fall(genes, seconds: float, env_config=None, noise: float = 0.0,
                 seed: int = 0, fb=None) -> dict:  # fmt: skip
    """Genomes ``genes[N, 53]`` walking ``seconds`` in MuJoCo C (float64),
    arms at 0, from the starts of :func:`c_walk`, scored up to the first fall
    (what :func:`first_fall` returns).

    With feedback ``fb`` (a ``feedback.FeedbackConfig``, every gain set) the
    walks run closed-loop
    (:func:`closed_loop` in MuJoCo C; the starts rounded to float32 as they
    enter JAX)."""
    cfg = humanoid.default_config() if env_config is None else env_config
    e = env(cfg)
    genes = np.atleast_2d(np.asarray(genes, np.float32))
    t = n_steps(seconds)
    if fb is None or not fb.on:
        return c_walk(e, servo_targets(e, genes, t), noise, seed)
    r = e.robot
    n = len(genes)
    qpos, qvel = humanoid.starts(r, n, noise, seed=seed)
    G = np.broadcast_to(
        feedback.matrix(fb, r, cfg.reading), (n, 12, len(feedback.SIGNALS))
    )
    W, mu = genome.decode(jnp.asarray(genes))
    osc = e.osc_params
    run = jax.jit(lambda W, mu, G, q, v: closed_loop("c", cfg, W, mu, G, q, v, t, osc))
    obs = run(W, mu, jnp.asarray(G), jnp.asarray(qpos, jnp.float32),
              jnp.asarray(qvel, jnp.float32))  # fmt: skip
    return first_fall(np.asarray(obs), qpos, cfg)


def observe_c(cphys: CPhysics, qpos0, qvel0, targets):
    """Open loop in MuJoCo C from inside jit: ``obs[..., T, 14]``."""
    shape = jax.ShapeDtypeStruct(targets.shape[:-1] + (N_OBS,), jnp.float32)
    return jax.pure_callback(
        cphys, shape, qpos0, qvel0, targets, vmap_method="broadcast_all"
    )


def _as_bits(state: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(state, np.float64).view(np.uint32)


def _from_bits(bits) -> np.ndarray:
    return np.ascontiguousarray(bits, np.uint32).view(np.float64)


def _c_start(cphys: CPhysics, qpos0, qvel0):
    """``(bits[B, 2n] uint32, senses[B, 9])`` from inside jit."""
    b = qpos0.shape[:-1]

    def host(qpos, qvel):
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


def _c_step(cphys: CPhysics, bits, q_leg):
    """``(bits, obs[B, 14], senses[B, 9])``: one cycle from inside jit."""
    b = bits.shape[:-1]

    def host(bits, q):
        lead = bits.shape[:-1]
        state, obs, senses = cphys.step(
            _from_bits(np.reshape(bits, (-1, bits.shape[-1]))),
            np.reshape(q, (-1, q.shape[-1])),
        )
        return (
            _as_bits(state).reshape(lead + (-1,)),
            obs.reshape(lead + (N_OBS,)),
            senses.reshape(lead + (N_SENSE,)),
        )

    shapes = (
        jax.ShapeDtypeStruct(bits.shape, jnp.uint32),
        jax.ShapeDtypeStruct(b + (N_OBS,), jnp.float32),
        jax.ShapeDtypeStruct(b + (N_SENSE,), jnp.float32),
    )
    return jax.pure_callback(host, shapes, bits, q_leg, vmap_method="broadcast_all")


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


def observe_mjx(env: humanoid.HumanoidEnv, qpos0, qvel0, targets):
    """Open loop in MJX: ``obs[B, T, 14]``."""
    return jax.vmap(functools.partial(_mjx_observe_one, env))(qpos0, qvel0, targets)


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


def closed_loop(impl: str, env_cfg: humanoid.HumanoidConfig, W, mu, G, qpos0, qvel0,
                n_steps: int, osc: oscillator.OscillatorParams):  # fmt: skip
    """Walks with sensory feedback: ``obs[B, T, 14]`` (module docstring).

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
    """
    with jax.ensure_compile_time_eval():  # built once, outside any trace
        e = env(env_cfg)
        cphys = c_physics(env_cfg) if impl == "c" else None
    b = W.shape[0]

    def cycle(W, mu, G, s, senses):
        tilt = humanoid.quat_to_tilt(senses[:4])
        u = G @ feedback.signals(tilt, senses[4:7], senses[7:9])
        legs = Controller(osc=osc.replace(tonic=osc.tonic + u),
                          reading=env_cfg.reading, feet=e.feet)  # fmt: skip
        s, _, q = legs.step(W, mu, s)
        return s, q

    osc0 = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), oscillator.default_state()
    )
    if impl == "c":
        phys0, senses0 = _c_start(cphys, qpos0, qvel0)

        def physics(bits, q):
            return _c_step(cphys, bits, q)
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

    def body(carry, _):
        phys, s, senses = carry
        s, q = jax.vmap(cycle)(W, mu, G, s, senses)
        phys, obs, senses = physics(phys, q)
        return (phys, s, senses), obs

    obs = jax.lax.scan(body, (phys0, osc0, senses0), None, length=n_steps)[1]
    return jnp.swapaxes(obs, 0, 1)
