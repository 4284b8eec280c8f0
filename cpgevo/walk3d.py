"""3-D walks of genomes on the humanoid: MuJoCo C (float64) or MJX (float32),
open-loop or with sensory feedback (beyond the paper).

What ``fitness3d`` scores, ``fitness3d.check_walk`` checks and the benchmarks
time. Per control cycle (0.01 s, ``n_substeps`` physics steps, arms at 0)
every walk records :data:`OBS`: the trunk's position and forward speed, its
uprightness, the CoM and both foot boxes' centres.

Open loop (the paper's oscillator: its S_i is constant): a genome's servo
targets do not depend on the body, so they are computed first
(``Controller.rollout_genes``) and simulated in one go: ``observe_c`` (one
``jax.pure_callback`` running ``mujoco.rollout`` over the batch) or
``observe_mjx``.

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

from cpgevo import feedback, humanoid, oscillator
from cpgevo.controller import Controller

# Observation layout per control step (both physics).
OBS = ("x", "y", "z", "vx", "upright", "com_x", "com_y", "com_z",
       "lx", "ly", "lz", "rx", "ry", "rz")  # fmt: skip
N_OBS = len(OBS)
# What the feedback reads after a cycle: the trunk's orientation quaternion
# (w, x, y, z), its gyro (rad/s) and the two soles' bottom heights (m).
N_SENSE = 9


@functools.lru_cache(maxsize=8)
def env(cfg: humanoid.HumanoidConfig) -> humanoid.HumanoidEnv:
    """The MJX environment of ``cfg``, built once."""
    return humanoid.HumanoidEnv(cfg)


# -- MuJoCo C ------------------------------------------------------------------


def c_model(env: humanoid.HumanoidEnv) -> mujoco.MjModel:
    """The env's physics model (``make_mj_model``) with three sensors added
    for the fitness: the two foot boxes' positions and the trunk subtree's
    CoM. Sensors do not change the physics."""
    r = env.robot
    spec = mujoco.MjSpec.from_file(str(r.path))
    m0 = r.mj_model
    for gid in r.foot_geoms:
        s = spec.add_sensor()
        s.type = mujoco.mjtSensor.mjSENS_FRAMEPOS
        s.objtype = mujoco.mjtObj.mjOBJ_GEOM
        s.objname = mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_GEOM, int(gid))
    s = spec.add_sensor()
    s.type = mujoco.mjtSensor.mjSENS_SUBTREECOM
    s.objtype = mujoco.mjtObj.mjOBJ_BODY
    s.objname = mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_BODY, int(r.root_body))
    m = spec.compile()
    ref = env.mj_model
    for name in ("timestep", "solver", "iterations", "ls_iterations", "jacobian",
                 "integrator"):  # fmt: skip
        setattr(m.opt, name, getattr(ref.opt, name))
    return m


def n_threads() -> int:
    """Threads for MuJoCo C rollouts: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class CPhysics:
    """Batched MuJoCo C walks (float64) for host callbacks.

    ``run(qpos0[B, nq], qvel0[B, nv], targets[B, T, 12]) -> obs[B, T, 14]``
    (float32, :data:`OBS` after each 0.01 s control cycle): arms at 0, the
    leg servo targets held for the cycle's ``n_substeps`` physics steps, one
    ``mujoco.rollout`` over the batch on a pool of :func:`n_threads` threads.
    ``start`` / ``step`` are the same physics one cycle at a time (the closed
    loop). Each row is computed independently: a batch's split over devices
    or threads does not change a number.
    """

    def __init__(self, env: humanoid.HumanoidEnv, threads: int | None = None):
        self.env = env
        self.model = c_model(env)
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
        upright = 1.0 - 2.0 * (q[..., 1] ** 2 + q[..., 2] ** 2)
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
        return obs.astype(np.float32)

    def _senses(self, sens) -> np.ndarray:
        qa, ga, fa = self._quat_adr, self._gyro_adr, self._foot_adr
        soles = sens[..., fa + 2] - self.env.robot.foot_half_size[2]
        return np.concatenate(
            [sens[..., qa : qa + 4], sens[..., ga : ga + 3], soles], axis=-1
        ).astype(np.float32)

    def run(self, qpos0, qvel0, targets) -> np.ndarray:
        qpos0, qvel0 = np.asarray(qpos0, np.float64), np.asarray(qvel0, np.float64)
        targets = np.asarray(targets, np.float64)
        b, t = targets.shape[:2]
        if b == 0:
            return np.zeros((0, t, N_OBS), np.float32)
        r, n_sub = self.env.robot, self.env.config.n_substeps
        ctrl = np.zeros((b, t, self.model.nu))
        ctrl[:, :, r.leg_actuator] = targets
        ctrl = np.repeat(ctrl, n_sub, axis=1)
        with self._lock:  # one rollout at a time on the pool and its datas
            state0 = self.initial_state(qpos0, qvel0)
            if self._pool is None:
                self._pool = mj_rollout.Rollout(nthread=self.threads)
            state, sens = self._pool.rollout(
                self.model, self._datas, state0, ctrl, skip_checks=False
            )
        state, sens = state[:, n_sub - 1 :: n_sub], sens[:, n_sub - 1 :: n_sub]
        nq = self.model.nq
        qpos = state[..., 1 : 1 + nq]  # the state starts with the time
        qvel = state[..., 1 + nq : 1 + nq + self.model.nv]
        return self._observe(qpos, qvel, sens)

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
        return state, self._observe(qpos, qvel, sens), self._senses(sens)


@functools.lru_cache(maxsize=8)
def c_physics(cfg: humanoid.HumanoidConfig) -> CPhysics:
    """The :class:`CPhysics` of ``cfg``, built once."""
    return CPhysics(env(cfg))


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
    upright = 1.0 - 2.0 * (quat[1] ** 2 + quat[2] ** 2)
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
    return env._stand_data.replace(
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


# -- the closed loop ------------------------------------------------------------


def closed_loop(impl: str, env_cfg: humanoid.HumanoidConfig, W, mu, G, qpos0, qvel0,
                n_steps: int, osc: oscillator.OscillatorParams):  # fmt: skip
    """Walks with sensory feedback: ``obs[B, T, 14]`` (module docstring).

    Args:
      impl: ``"c"`` (MuJoCo C, a host call per cycle) or ``"jax"`` (MJX).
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
