"""The 3-D humanoid environment on MJX (the paper's Sections IV and V.B).

The evolved oscillator drives the legs, the arms take an action, MJX does the
physics::

    oscillator (Eqs. 1-3, 0.01 s control cycle)  ->  y[12]
    gait.leg_targets (Eqs. 4-6)                   ->  12 leg servo targets
    arm_action[4] (e.g. the balance net, Eqs. 15-16) -> 4 shoulder targets
    n_substeps MJX steps in lax.scan               ->  new physics state
    IMU framequat -> tilt (pitch, roll); gyro      ->  metrics, fall test

:class:`HumanoidEnv` holds the compiled ``mjx.Model`` and exposes the pure
functions ``reset(key, genes) -> HumanoidState`` and ``step(state,
arm_action) -> HumanoidState``; both jit, vmap (over robots, genes included)
and run inside a caller's ``lax.scan``. A fall (trunk tilt or height past the
thresholds of :class:`HumanoidConfig`) is counted and the robot is put back
standing, branch-free (``jnp.where`` over the pytree); a learner held outside
the state is untouched by it.

Below the walk backend (``cpgevo.body.walk3d``, which imports this module), so
shared by every 3-D caller: the one physics model (:meth:`HumanoidEnv.make_mj_model`,
MuJoCo C's and MJX's), the one fall test (:func:`fallen`: tilt, height,
non-finite), the one upright formula (:func:`upright`) and the one start
generator (:func:`starts`: standing, perturbed, pushed; its random stream a
parameter). :meth:`HumanoidEnv.physics` is the one MJX control cycle; the
balance learner's rollout (:func:`rollout`) stays here because its policy
acts on the env state every cycle and a fall resets the robot inside the
trace (the backend's walks hold the arms at 0 and end at the first fall;
``walk3d.mjx_walks`` reuses :func:`rollout` for the screening's counts).

Physics settings (docs/humanoid.md has the measurements): only the feet touch
the floor (8 contact slots), 5 ms steps, the CG solver with a sparse mass
matrix. That combination is the one MJX configuration whose compiled code
calls no LAPACK kernel: with the dense mass matrix or the Newton solver, MJX
calls ``jax.scipy.linalg.cho_factor``, which XLA:CPU runs as a batched
``lapack_spotrf_ffi`` under ``vmap`` — the call seen deadlocking a 2-thread
pool. :class:`HumanoidConfig` offers nothing else.

Tilt (docs/conventions.md, balance.py): pitch > 0 is a forward lean (about
+y), roll > 0 a lean to the robot's right (about +x), from the trunk IMU's
frame quaternion as intrinsic z-y-x angles (yaw does not enter).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):
    # Without its optional warp backend (not used here) MJX prints "Failed to
    # import warp" on stdout, which is cpgevo's output (`--print-config`'s
    # TOML); stderr is for one-line errors. The line is dropped.
    from mujoco import mjx

from cpgevo.body import feedback
from cpgevo.cpg import gait, genome, oscillator
from cpgevo.cpg.controller import Controller
from cpgevo.errors import ConfigError
from cpgevo.model.robot import MIN_SOLE_GAP, Robot, foot_geometry, load_robot

SOLVERS = ("cg",)


@dataclasses.dataclass(frozen=True)
class HumanoidConfig:
    """Static settings of the 3-D environment (hashable, JSON-able).

    Attributes:
      model_path: MJCF file, ``None`` for ``cpgevo/model/assets/humanoid.xml``.
      joint_map: its joint map (``cpgevo.model.jointmap``), ``None`` for the
        model's own ``<model>.joints.toml`` or the identity map.
      timestep: physics step in s; ``0.01 / timestep`` must be an integer
        (the number of substeps per 0.01 s control cycle, Table II). None:
        the model's own ``<option timestep>`` (:meth:`resolved`).
      solver: constraint solver; only ``"cg"`` (module docstring).
      iterations: solver iterations per physics step; None: the model's own.
      ls_iterations: line-search iterations per solver iteration; None: the
        model's own.
      fall_tilt: a fall when the trunk's z axis leans more than this from
        vertical (rad).
      fall_height: a fall when the root body origin (hip height, 0.279 m when
        standing) drops below this (m).
      reset_on_fall: put the robot back standing after a fall (the fall is
        counted either way).
      reading: the joint reading (``gait.READINGS``), as in the walker.
      foot_clearance: the crossing rule's smallest gap between the soles (m),
        as in the walker (``gait.leg_targets``).
      init_noise: standard deviation (rad) of Gaussian noise added to the
        joint angles at each reset, drawn from the state's key; 0 for a
        deterministic start. Above 0, every step also computes the fresh
        standing pose (one ``mjx.forward``) for the branch-free fall reset.
      feedback: sensory feedback into the oscillator's tonic input
        (``cpgevo.body.feedback``, beyond the paper); none by default.
    """

    model_path: str | None = None
    joint_map: str | None = None
    timestep: float | None = None
    solver: str = "cg"
    iterations: int | None = None
    ls_iterations: int | None = None
    fall_tilt: float = 0.8
    fall_height: float = 0.15
    reset_on_fall: bool = True
    init_noise: float = 0.0
    reading: str = gait.DEFAULT_READING
    foot_clearance: float = MIN_SOLE_GAP
    feedback: feedback.FeedbackConfig = feedback.FeedbackConfig()

    def __post_init__(self):
        if self.timestep is not None:
            _check_timestep(self.timestep, "timestep")
        if self.solver not in SOLVERS:
            raise ConfigError(
                f"solver must be one of {SOLVERS} (the LAPACK-free MJX path, "
                f"docs/humanoid.md), got {self.solver!r}"
            )
        for name in ("iterations", "ls_iterations"):
            value = getattr(self, name)
            if value is None:
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if not 0 < self.fall_tilt < np.pi:
            raise ConfigError(f"fall_tilt must be in (0, pi) rad, got {self.fall_tilt}")
        if not self.fall_height >= 0:
            raise ConfigError(f"fall_height must be >= 0 m, got {self.fall_height}")
        if not self.init_noise >= 0:
            raise ConfigError(f"init_noise must be >= 0, got {self.init_noise}")
        gait.reading(self.reading)

    @property
    def n_substeps(self) -> int:
        return round(oscillator.CONTROL_PERIOD_S / self.resolved().timestep)

    def replace(self, **changes) -> HumanoidConfig:
        return dataclasses.replace(self, **changes)

    def resolved(self, robot: Robot | None = None) -> HumanoidConfig:
        """These settings with each physics option left to the model (None)
        set from the model's own ``<option>`` (``robot``, default: the
        configured model). Raises ``ConfigError`` in one line when the
        model's timestep does not divide the control period."""
        missing = [n for n in MODEL_OPTIONS if getattr(self, n) is None]
        if not missing:
            return self
        robot = load_robot(self.model_path, self.joint_map) if robot is None else robot
        own = model_options(robot)
        if self.timestep is None:
            _check_timestep(own["timestep"], "the model's own <option timestep>")
        return self.replace(**{n: own[n] for n in missing})

    def options_record(self, robot: Robot | None = None) -> dict:
        """Which physics options the walks use and where each comes from:
        ``{name: {"value", "from"}}``, ``from`` one of ``"run"`` (set in the
        run's config), ``"model"`` (the model's own ``<option>``) or
        ``"project"`` (what every walk here uses: the CG solver, the sparse
        Jacobian and Euler integration of the LAPACK-free MJX path, so MuJoCo
        C and MJX step the same model), with the model's own value when it
        differs (``"model_value"``). What ``config.json`` records."""
        robot = load_robot(self.model_path, self.joint_map) if robot is None else robot
        own = model_options(robot)
        out = {}
        for name in MODEL_OPTIONS:
            given = getattr(self, name)
            out[name] = {"value": own[name] if given is None else given,
                         "from": "model" if given is None else "run"}  # fmt: skip
        for name, value in PROJECT_OPTIONS.items():
            entry = {"value": value, "from": "project"}
            if own[name] != value:
                entry["model_value"] = own[name]
            out[name] = entry
        return out


MODEL_OPTIONS = ("timestep", "iterations", "ls_iterations")
# Set on every model: the LAPACK-free MJX path (module docstring).
PROJECT_OPTIONS = {"solver": "cg", "jacobian": "sparse", "integrator": "euler"}
_SOLVER_NAMES = {0: "pgs", 1: "cg", 2: "newton"}
_JACOBIAN_NAMES = {0: "dense", 1: "sparse", 2: "auto"}
_INTEGRATOR_NAMES = {0: "euler", 1: "rk4", 2: "implicit", 3: "implicitfast"}


def model_options(robot: Robot) -> dict:
    """The physics options of ``robot``'s own MJCF (``<option>``, MuJoCo's
    defaults where it sets none)."""
    opt = robot.mj_model.opt
    return {
        "timestep": float(opt.timestep),
        "iterations": int(opt.iterations),
        "ls_iterations": int(opt.ls_iterations),
        "solver": _SOLVER_NAMES.get(int(opt.solver), str(opt.solver)),
        "jacobian": _JACOBIAN_NAMES.get(int(opt.jacobian), str(opt.jacobian)),
        "integrator": _INTEGRATOR_NAMES.get(int(opt.integrator), str(opt.integrator)),
    }


def _check_timestep(timestep, what: str) -> None:
    ok = isinstance(timestep, int | float) and not isinstance(timestep, bool)
    ratio = oscillator.CONTROL_PERIOD_S / timestep if ok and timestep > 0 else 0
    if not (ok and timestep > 0 and abs(ratio - round(ratio)) < 1e-9 and ratio >= 1):
        raise ConfigError(
            f"{what} must divide the 0.01 s control period, got {timestep} s "
            "(set [fitness] timestep, e.g. 0.005)"
        )


def default_config() -> HumanoidConfig:
    """The settings used for the paper's 3-D experiment (docs/humanoid.md)."""
    return HumanoidConfig()


@partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "data",
        "osc",
        "W",
        "mu",
        "key",
        "time",
        "time_since_reset",
        "steps",
        "falls",
        "metrics",
    ],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class HumanoidState:
    """One robot's state; batch it with ``jax.vmap``.

    Attributes:
      data: the ``mjx.Data`` (float32).
      osc: the oscillator state (x, v).
      W: ``[12, 12]`` oscillator weights (destination rows), from the genes.
      mu: ``[3]`` joint gains (hip pitch, hip roll, knee).
      key: PRNG key for the reset noise.
      time: control time since :meth:`HumanoidEnv.reset`, s.
      time_since_reset: s since the last reset (a fall restarts it).
      steps: control cycles since :meth:`HumanoidEnv.reset`.
      falls: falls counted so far.
      metrics: flat dict of the last control cycle (before any fall reset):
        ``tilt`` [2] (pitch, roll, rad), ``gyro`` [3] (rad/s, trunk frame),
        ``torso_pos`` [3] (m), ``torso_vel`` [3] (m/s, world), ``height``,
        ``fell`` (bool).
    """

    data: mjx.Data
    osc: oscillator.OscillatorState
    W: jax.Array
    mu: jax.Array
    key: jax.Array
    time: jax.Array
    time_since_reset: jax.Array
    steps: jax.Array
    falls: jax.Array
    metrics: dict

    def replace(self, **changes) -> HumanoidState:
        return dataclasses.replace(self, **changes)


def quat_to_tilt(quat: jax.Array) -> jax.Array:
    """Pitch and roll (rad) of a unit quaternion ``[..., 4]`` (w, x, y, z).

    Intrinsic z-y-x (yaw, pitch, roll) angles: pitch about +y (> 0 leans
    forward), roll about +x (> 0 leans to the robot's right). Returns
    ``[..., 2]``.
    """
    w, x, y, z = (quat[..., i] for i in range(4))
    sin_pitch = jnp.clip(2.0 * (w * y - z * x), -1.0, 1.0)
    pitch = jnp.arcsin(sin_pitch)
    roll = jnp.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return jnp.stack([pitch, roll], axis=-1)


def quat_to_yaw(quat):
    """Yaw (rad, about +z, > 0 turned left, in (-pi, pi]) of a unit
    quaternion ``[..., 4]`` (w, x, y, z): the z of :func:`quat_to_tilt`'s
    intrinsic z-y-x angles. Works on NumPy and JAX arrays."""
    w, x, y, z = (quat[..., i] for i in range(4))
    xp = jnp if isinstance(quat, jax.Array) else np
    return xp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def upright(quat):
    """Uprightness of a trunk with unit quaternion ``quat[..., 4]`` (w, x, y,
    z): the cosine of the angle between its z axis and the world's. The one
    formula of cpgevo; NumPy or JAX arrays."""
    x, y = quat[..., 1], quat[..., 2]
    return 1.0 - 2.0 * (x * x + y * y)


def fallen(upright, height, finite, config: HumanoidConfig):
    """The one fall test (every 3-D caller uses it): the trunk leans more than
    ``config.fall_tilt`` from vertical (``upright`` is :func:`upright`), the
    root is below ``config.fall_height`` (``height``, m), or the simulation
    blew up (``finite`` false). NumPy (float64: MuJoCo C's own numbers) or
    JAX arrays."""
    too_tilted = upright < np.cos(config.fall_tilt)
    return too_tilted | (height < config.fall_height) | ~finite


START_STREAM = 0x3D57A27  # folded into a run's seed for its K starts


def start_joints(robot: Robot) -> np.ndarray:
    """qpos addresses that a perturbed start moves: every leg and arm joint."""
    return np.concatenate([robot.leg_qpos_adr, robot.arm_qpos_adr])


def starts(robot: Robot, n: int, joint_noise: float = 0.0, push: float = 0.0,
           seed: int = 0, stream: str = "per_start", draw: int = 0):  # fmt: skip
    """The one generator of start states at rest: ``qpos[n, nq]``,
    ``qvel[n, nv]`` (float64), the ``stand`` keyframe plus ``joint_noise``
    rad of Gaussian noise on every leg and arm joint and ``push`` m/s of
    Gaussian horizontal trunk velocity.

    ``stream`` picks the random numbers:

    * ``"run"`` (the 3-D evaluator's K starts): one NumPy stream
      ``[START_STREAM, seed]`` draws the joint noise ``[n, joints]`` then the
      pushes ``[n, 2]``; start 0 is the plain ``stand`` keyframe. Draw
      ``draw > 0`` of a run (``physics.redraw_every``) takes the stream
      ``[START_STREAM, seed, draw]``.
    * ``"per_start"`` (the end-of-run check, the screening): start ``i`` from
      its own stream ``[seed, i]`` (joint noise, then its push), so a start
      does not depend on how many are drawn.

    The MJX env's reset noise (``HumanoidConfig.init_noise``) moves the same
    joints (:func:`start_joints`) with a JAX key, inside the trace.
    """
    joints = start_joints(robot)
    nv = robot.mj_model.nv
    qpos = np.tile(np.asarray(robot.stand_qpos, np.float64), (n, 1))
    qvel = np.zeros((n, nv))
    if stream == "run":
        rng = np.random.default_rng([START_STREAM, seed] + [draw] * (draw > 0))
        noise = rng.standard_normal((n, len(joints)))
        pushes = rng.standard_normal((n, 2))
        noise[0], pushes[0] = 0.0, 0.0
        qpos[:, joints] += joint_noise * noise
        qvel[:, :2] = push * pushes
    elif stream == "per_start":
        for i in range(n) if joint_noise > 0 or push > 0 else ():
            rng = np.random.default_rng([seed, i])
            if joint_noise > 0:
                qpos[i, joints] += joint_noise * rng.standard_normal(len(joints))
            if push > 0:
                qvel[i, :2] = push * rng.standard_normal(2)
    else:
        raise ConfigError(f"stream must be 'run' or 'per_start', got {stream!r}")
    return qpos, qvel


def _local():
    """This process's first device: ``mjx.put_model`` / ``put_data`` default
    to ``jax.devices()[0]``, which under ``jax.distributed`` is process 0's
    (an array this process cannot read)."""
    return jax.local_devices()[0]


def _uncommitted(tree):
    """``tree`` with its arrays copied to uncommitted device arrays.

    ``mjx.put_model`` / ``put_data`` commit every array to a device. A reset
    from uncommitted keys then mixed committed leaves (the standing data, or
    with ``init_noise`` what ``mjx.forward`` computes from the model) with
    uncommitted ones, while a jitted rollout returns all of them committed:
    its second call, fed the state it returned, compiled again. Uncommitted
    in, uncommitted out keeps one signature (jit does not commit its outputs
    for closed-over constants).
    """
    return jax.tree.map(
        lambda x: jnp.asarray(np.asarray(x)) if isinstance(x, jax.Array) else x, tree
    )


class HumanoidEnv:
    """The compiled MJX model and the pure ``reset`` / ``step`` functions.

    Args:
      config: :class:`HumanoidConfig`; ``default_config()`` if None.
      osc_params: oscillator constants; ``oscillator.default_params()`` if None.
      robot: a loaded :class:`~cpgevo.model.robot.Robot`; read from
        ``config.model_path`` if None.
    """

    def __init__(
        self,
        config: HumanoidConfig | None = None,
        osc_params: oscillator.OscillatorParams | None = None,
        robot: Robot | None = None,
    ):
        self.config = default_config() if config is None else config
        self.osc_params = (
            oscillator.default_params() if osc_params is None else osc_params
        )
        if robot is None:
            robot = load_robot(self.config.model_path, self.config.joint_map)
        self.robot = robot
        # Every physics option set: the model's own where the config leaves it.
        self.config = self.config.resolved(robot)
        self.mj_model = self.make_mj_model(self.config, self.robot)
        self.mjx_model = _uncommitted(
            mjx.put_model(self.mj_model, impl="jax", device=_local())
        )
        self.feet = foot_geometry(self.robot, self.config.foot_clearance)
        fb = self.config.feedback
        self._feedback = (
            jnp.asarray(feedback.matrix(fb, self.robot, self.config.reading))
            if fb.on
            else None
        )
        r = self.robot
        self._leg_lo = jnp.asarray(r.leg_range[:, 0], jnp.float32)
        self._leg_hi = jnp.asarray(r.leg_range[:, 1], jnp.float32)
        self._leg_act = jnp.asarray(r.leg_actuator)
        self._arm_act = jnp.asarray(r.arm_actuator)
        self._arm_lo = jnp.asarray(r.arm_range[:, 0], jnp.float32)
        self._arm_hi = jnp.asarray(r.arm_range[:, 1], jnp.float32)
        self._joint_qpos = jnp.asarray(start_joints(r))
        # The standing data, computed once (positions, sensors) and reused by
        # every reset (public: the backend starts its MJX walks from it).
        data = mujoco.MjData(self.mj_model)
        data.qpos[:] = r.stand_qpos
        data.ctrl[r.leg_actuator] = r.stand_qpos[r.leg_qpos_adr]
        data.ctrl[r.arm_actuator] = r.stand_qpos[r.arm_qpos_adr]
        mujoco.mj_forward(self.mj_model, data)
        self.stand_data = _uncommitted(
            mjx.put_data(self.mj_model, data, impl="jax", device=_local())
        )

    @staticmethod
    def make_mj_model(config: HumanoidConfig, robot: Robot) -> mujoco.MjModel:
        """The one physics model of the humanoid, for MuJoCo C and MJX alike:
        the robot's MJCF with ``config``'s physics options and three sensors
        added for the 3-D fitness (``cpgevo.body.walk3d``): the two foot boxes'
        positions and the trunk subtree's CoM, after the robot's own sensors
        (whose addresses stay). Sensors do not change the physics."""
        spec = robot.spec()
        m0 = robot.mj_model
        for gid in robot.foot_geoms:
            s = spec.add_sensor()
            s.type = mujoco.mjtSensor.mjSENS_FRAMEPOS
            s.objtype = mujoco.mjtObj.mjOBJ_GEOM
            s.objname = mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_GEOM, int(gid))
        s = spec.add_sensor()
        s.type = mujoco.mjtSensor.mjSENS_SUBTREECOM
        s.objtype = mujoco.mjtObj.mjOBJ_BODY
        s.objname = mujoco.mj_id2name(
            m0, mujoco.mjtObj.mjOBJ_BODY, int(robot.root_body)
        )
        m = spec.compile()
        config = config.resolved(robot)
        m.opt.timestep = config.timestep
        m.opt.solver = {"cg": mujoco.mjtSolver.mjSOL_CG}[config.solver]
        m.opt.iterations = config.iterations
        m.opt.ls_iterations = config.ls_iterations
        m.opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
        m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        return m

    # -- reset ------------------------------------------------------------

    def _standing(self, key: jax.Array) -> mjx.Data:
        data = self.stand_data
        if self.config.init_noise > 0:
            noise = self.config.init_noise * jax.random.normal(
                key, (self._joint_qpos.shape[0],), jnp.float32
            )
            qpos = data.qpos.at[self._joint_qpos].add(noise)
            with jax.numpy_rank_promotion("allow"):
                data = mjx.forward(self.mjx_model, data.replace(qpos=qpos))
        return data

    def reset(self, key: jax.Array, genes: jax.Array | None = None) -> HumanoidState:
        """A robot standing still on the floor, with the gait of ``genes``.

        Args:
          key: PRNG key (reset noise, if ``config.init_noise > 0``).
          genes: ``[53]`` genome; the paper's Table IV solution if None.

        Returns:
          The :class:`HumanoidState`; vmap over ``key`` and ``genes`` for a
          batch of robots.
        """
        genes = genome.paper_genome() if genes is None else genes
        W, mu = genome.decode(jnp.asarray(genes, jnp.float32))
        key, key_reset = jax.random.split(key)
        data = self._standing(key_reset)
        zero = jnp.zeros((), jnp.float32)
        state = HumanoidState(
            data=data,
            osc=oscillator.default_state(),
            W=W,
            mu=mu,
            key=key,
            time=zero,
            time_since_reset=zero,
            steps=jnp.zeros((), jnp.int32),
            falls=jnp.zeros((), jnp.int32),
            metrics={},
        )
        return state.replace(metrics=self._metrics(data, jnp.zeros((), bool)))

    # -- step -------------------------------------------------------------

    def sensors(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """The IMU's tilt ``[2]`` (pitch, roll, rad) and gyro ``[3]`` (rad/s)."""
        r = self.robot
        quat = data.sensordata[r.quat_adr : r.quat_adr + 4]
        gyro = data.sensordata[r.gyro_adr : r.gyro_adr + 3]
        return quat_to_tilt(quat), gyro

    def sole_bottoms(self, data: mjx.Data) -> jax.Array:
        """Heights ``[2]`` (m; left, right) of the soles' bottoms (the foot
        boxes' centres less their half height) above the floor."""
        r = self.robot
        z = data.geom_xpos[jnp.asarray(r.foot_geoms), 2]
        return z - jnp.float32(r.foot_half_size[2])

    def fallen(self, data: mjx.Data) -> jax.Array:
        """:func:`fallen` of MJX data ``data``."""
        r = self.robot
        quat = data.sensordata[r.quat_adr : r.quat_adr + 4]
        finite = jnp.all(jnp.isfinite(data.qpos))  # a blown-up simulation
        return fallen(upright(quat), data.qpos[2], finite, self.config)

    def _metrics(self, data: mjx.Data, fell: jax.Array) -> dict:
        tilt, gyro = self.sensors(data)
        return {
            "tilt": tilt,
            "gyro": gyro,
            "torso_pos": data.qpos[:3],
            "torso_vel": data.qvel[:3],
            "height": data.qpos[2],
            "fell": fell,
        }

    def targets(self, state: HumanoidState, arm_action: jax.Array):
        """One control cycle of the oscillator and the servo targets.

        ``arm_action`` is ``[4]`` shoulder targets, or ``[16]``: those and 12
        leg offsets (rad, ``LEG_JOINT_NAMES`` order) added to the gait's
        targets (the balance learner's reach, ``balance.BalanceConfig``). With
        ``config.feedback`` the oscillator's tonic input gets the feedback of
        the IMU's current reading (``cpgevo.body.feedback``).

        Returns:
          ``(osc_state, ctrl[nu])``: leg targets from Eqs. (4)-(6) (plus any
          offsets, within the joint ranges), arm targets clipped to the
          shoulder ranges.
        """
        osc_params = self.osc_params
        if self._feedback is not None:
            tilt, gyro = self.sensors(state.data)
            u = self._feedback @ feedback.signals(
                tilt, gyro, self.sole_bottoms(state.data)
            )
            osc_params = osc_params.replace(tonic=osc_params.tonic + u)
        legs = Controller(osc=osc_params, reading=self.config.reading,
                          feet=self.feet)  # fmt: skip
        osc, _, q_leg = legs.step(state.W, state.mu, state.osc)
        action = jnp.asarray(arm_action, jnp.float32)
        if action.shape == (16,):
            q_leg = jnp.clip(q_leg + action[4:], self._leg_lo, self._leg_hi)
            action = action[:4]
        arms = jnp.clip(action, self._arm_lo, self._arm_hi)
        ctrl = jnp.zeros(self.mj_model.nu, jnp.float32)
        ctrl = ctrl.at[self._leg_act].set(q_leg).at[self._arm_act].set(arms)
        return osc, ctrl

    def physics(self, data: mjx.Data, ctrl: jax.Array, model: mjx.Model | None = None,
                push=None) -> mjx.Data:  # fmt: skip
        """``n_substeps`` MJX steps holding ``ctrl`` (one 0.01 s cycle).

        ``model``: another ``mjx.Model`` of the same structure (a disturbed
        copy, ``walk3d``), this env's if None. ``push``: ``(t0, t1,
        force[3])``, a force on the trunk's CoM (``xfrc_applied``) for the
        physics steps that begin in ``[t0, t1)`` (s), none if None."""
        m = self.mjx_model if model is None else model
        root = int(self.robot.root_body)

        def substep(d, _):
            if push is not None:
                t0, t1, force = push
                on = (d.time >= t0) & (d.time < t1)
                xfrc = d.xfrc_applied.at[root, :3].set(jnp.where(on, force, 0.0))
                d = d.replace(xfrc_applied=xfrc)
            # MJX relies on NumPy rank promotion internally; the tests (and
            # users) may set jax_numpy_rank_promotion="raise".
            with jax.numpy_rank_promotion("allow"):
                return mjx.step(m, d), None

        data = data.replace(ctrl=ctrl)
        data, _ = jax.lax.scan(substep, data, None, length=self.config.n_substeps)
        return data

    def step(self, state: HumanoidState, arm_action: jax.Array) -> HumanoidState:
        """Advance one 0.01 s control cycle.

        Args:
          state: the robot's state.
          arm_action: ``[4]`` shoulder targets in rad, in ``ARM_JOINT_NAMES``
            order (l pitch, l roll, r pitch, r roll), clipped to their ranges.

        Returns:
          The next state. ``metrics`` describe the cycle just simulated; when
          it ended in a fall, ``falls`` is incremented and (with
          ``reset_on_fall``) the robot, its oscillator and
          ``time_since_reset`` start again standing.
        """
        if jnp.shape(arm_action) not in ((4,), (16,)):
            raise ConfigError(
                "arm_action must have shape [4] (arms) or [16] (arms and leg "
                f"offsets), got {jnp.shape(arm_action)}"
            )
        osc, ctrl = self.targets(state, arm_action)
        data = self.physics(state.data, ctrl)
        fell = self.fallen(data)
        dt = jnp.float32(oscillator.CONTROL_PERIOD_S)
        stepped = state.replace(
            data=data,
            osc=osc,
            time=state.time + dt,
            time_since_reset=state.time_since_reset + dt,
            steps=state.steps + 1,
            falls=state.falls + fell.astype(jnp.int32),
            metrics=self._metrics(data, fell),
        )
        if not self.config.reset_on_fall:
            return stepped
        key, key_reset = jax.random.split(state.key)
        fresh = stepped.replace(
            data=self._standing(key_reset),
            osc=oscillator.default_state(),
            time_since_reset=jnp.zeros((), jnp.float32),
        )
        # Branch-free: both candidates exist, the flag picks leaf by leaf.
        new = jax.tree.map(lambda a, b: jnp.where(fell, a, b), fresh, stepped)
        return new.replace(key=key)


# -- rollouts --------------------------------------------------------------

PolicyFn = Callable[[object, HumanoidState], tuple[object, jax.Array]]


def zero_policy(carry, state: HumanoidState):
    """Arms held at 0 (hanging down)."""
    del state
    return carry, jnp.zeros(4, jnp.float32)


def rollout(
    env: HumanoidEnv,
    state: HumanoidState,
    n_steps: int,
    policy_fn: PolicyFn | None = None,
    carry=None,
    trace: bool = False,
):
    """Run ``n_steps`` control cycles of one robot, reducing metrics in the scan.

    Args:
      env: the environment.
      state: the start state.
      n_steps: number of 0.01 s control cycles (static).
      policy_fn: ``(carry, state) -> (carry, arm_action[4])``, called before
        each step on the current state (e.g. the balance learner, its
        ``TrainState`` being the carry); arms at 0 if None.
      carry: the policy's initial carry.
      trace: also return per-step traces (static).

    Returns:
      ``(state, carry, summary, traces)``. ``summary``: ``falls`` (in this
      rollout), ``tilt_mean`` / ``tilt_abs_mean`` / ``tilt_rms`` /
      ``tilt_max`` [2] (pitch, roll; max of the absolute value),
      ``gyro_rms`` [3], ``distance`` (root x travelled, summed over resets),
      ``torso_pos`` [3] (final), ``first_fall_s`` (``state.time`` at the
      first fall, ``n_steps`` cycles if none), ``mean_time_to_fall_s`` (time
      of the last fall / falls; ``n_steps`` cycles if none), ``pos_up`` [3]
      (root position at the first fall, or at the end). ``traces`` (None
      unless ``trace``): per step
      ``tilt`` [n, 2], ``gyro`` [n, 3], ``torso_pos`` [n, 3], ``fell`` [n],
      ``qpos`` [n, nq], ``ctrl`` [n, nu], ``time`` [n].

    Vectorise over robots with ``jax.vmap`` (see :func:`make_rollout`).
    """
    if not isinstance(n_steps, int | np.integer) or n_steps < 1:
        raise ConfigError(f"n_steps must be a positive integer, got {n_steps!r}")
    policy_fn = zero_policy if policy_fn is None else policy_fn
    t_end = jnp.float32(n_steps * oscillator.CONTROL_PERIOD_S)
    zeros2 = jnp.zeros(2, jnp.float32)
    acc0 = {
        "falls": jnp.zeros((), jnp.int32),
        "tilt_sum": zeros2,
        "tilt_abs_sum": zeros2,
        "tilt_sq_sum": zeros2,
        "tilt_max": zeros2,
        "gyro_sq_sum": jnp.zeros(3, jnp.float32),
        "distance": jnp.zeros((), jnp.float32),
        "first_fall_s": t_end,
        "last_fall_s": jnp.zeros((), jnp.float32),
        "pos_up": state.data.qpos[:3],
    }

    def body(loop, _):
        state, carry, acc = loop
        carry, action = policy_fn(carry, state)
        x_before = state.data.qpos[0]
        new = env.step(state, action)
        m = new.metrics
        tilt = m["tilt"]
        fell = m["fell"]
        up = acc["falls"] == 0
        acc = {
            "first_fall_s": jnp.where(fell & up, new.time, acc["first_fall_s"]),
            "last_fall_s": jnp.where(fell, new.time, acc["last_fall_s"]),
            # Where the robot was before its first fall (the falling cycle
            # itself included: its metrics precede the reset).
            "pos_up": jnp.where(up, m["torso_pos"], acc["pos_up"]),
            "falls": acc["falls"] + m["fell"].astype(jnp.int32),
            "tilt_sum": acc["tilt_sum"] + tilt,
            "tilt_abs_sum": acc["tilt_abs_sum"] + jnp.abs(tilt),
            "tilt_sq_sum": acc["tilt_sq_sum"] + tilt**2,
            "tilt_max": jnp.maximum(acc["tilt_max"], jnp.abs(tilt)),
            "gyro_sq_sum": acc["gyro_sq_sum"] + m["gyro"] ** 2,
            # Progress of this cycle, measured before any fall reset.
            "distance": acc["distance"] + (m["torso_pos"][0] - x_before),
        }
        out = None
        if trace:
            out = {
                "tilt": tilt,
                "gyro": m["gyro"],
                "torso_pos": m["torso_pos"],
                "fell": m["fell"],
                "qpos": new.data.qpos,
                "ctrl": new.data.ctrl,
                "time": new.time,
            }
        return (new, carry, acc), out

    (state, carry, acc), traces = jax.lax.scan(
        body, (state, carry, acc0), None, length=n_steps
    )
    n = jnp.float32(n_steps)
    summary = {
        "falls": acc["falls"],
        "tilt_mean": acc["tilt_sum"] / n,
        "tilt_abs_mean": acc["tilt_abs_sum"] / n,
        "tilt_rms": jnp.sqrt(acc["tilt_sq_sum"] / n),
        "tilt_max": acc["tilt_max"],
        "gyro_rms": jnp.sqrt(acc["gyro_sq_sum"] / n),
        "distance": acc["distance"],
        "torso_pos": state.data.qpos[:3],
        "first_fall_s": acc["first_fall_s"],
        "mean_time_to_fall_s": jnp.where(
            acc["falls"] > 0, acc["last_fall_s"] / jnp.maximum(acc["falls"], 1), t_end
        ),
        "pos_up": acc["pos_up"],
    }
    return state, carry, summary, traces


def make_rollout(
    env: HumanoidEnv,
    n_steps: int,
    policy_fn: PolicyFn | None = None,
    trace: bool = False,
    batch_size: int | None = None,
):
    """A jitted rollout vmapped over robots: ``f(states, carries) -> ...``.

    ``states`` (and ``carries``, which may be None) carry a leading batch axis,
    e.g. from ``jax.vmap(env.reset)(keys, genes)``. Returns what
    :func:`rollout` returns, batched.

    ``batch_size``: if set, run the robots in groups of this size one after
    the other (a ``lax.map`` over vmapped groups; the batch must split
    evenly), which keeps the working set small; None vmaps the whole batch at
    once (docs/humanoid.md).
    """
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")

    def one(state, carry):
        return rollout(env, state, n_steps, policy_fn, carry, trace)

    if batch_size is None:
        return jax.jit(jax.vmap(one))

    def grouped(states, carries):
        # By hand rather than lax.map(batch_size=...), whose reshape fails on
        # the zero-size leaves of mjx.Data (jax 0.10.2).
        n = jax.tree.leaves(states)[0].shape[0]
        if n % batch_size:
            raise ConfigError(f"{n} robots do not split into groups of {batch_size}")
        groups = n // batch_size

        def split(x):
            return x.reshape((groups, batch_size) + x.shape[1:])

        def merge(x):
            return x.reshape((n,) + x.shape[2:])

        xs = jax.tree.map(split, (states, carries))
        out = jax.lax.map(lambda sc: jax.vmap(one)(*sc), xs)
        return jax.tree.map(merge, out)

    return jax.jit(grouped)
