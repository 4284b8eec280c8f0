"""The robot: joints, limits, geometry and masses, read from ``cpgevo/model/assets/``.

The single source of truth for both simulations: the planar walker
(``walker2d``) takes its leg chains, link masses and foot size from here, and
the 3-D environment (``humanoid``) takes the compiled MuJoCo model and the
qpos / qvel / actuator addresses. Nothing here is typed twice: every number is
read from the MJCF with the ``mujoco`` package (``body_pos``, ``jnt_axis``,
``body_mass``, ``body_ipos``, ``geom_size``, ...). This is the only module that
reads ``assets/``: package data, found with :mod:`importlib.resources`, so a
wheel, an editable install and a source checkout read the same file.

Conventions (docs/conventions.md): world ``x`` forward, ``y`` left, ``z`` up;
the 12 leg joints in the order of :data:`LEG_JOINT_NAMES` with the axes of
:data:`LEG_JOINT_AXES`; the paper's joint limits (Section II: hip pitch in
[-pi/2, pi/2], hip roll in [-pi/4, pi/4], knee in [-pi/2, 0]) must lie inside
the model's ranges, and the ankle ranges must hold the foot-flat angles of
Eqs. (5)-(6) (``ankle_pitch = -(hip_pitch + knee)``, ``ankle_roll =
-hip_roll``). :func:`load_robot` checks all of this and raises
:class:`~cpgevo.errors.InputFileError` on a model that breaks it.

Frames. Every body of the model is axis-aligned with the world at qpos = 0 and
every hinge sits at its body's origin, so a leg is the list of offsets
``leg_offsets[side, k]`` (from the previous joint, or from the root body origin
for ``k = 0``) and unit axes ``leg_axes[side, k]``; side 0 is left, 1 right.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import functools
import importlib.resources
from functools import partial
from pathlib import Path

import mujoco
import numpy as np

from cpgevo.cpg.gait import ARM_JOINT_NAMES, LEG_JOINT_NAMES, FootGeometry, with_min_gap
from cpgevo.errors import InputFileError, MissingPathError
from cpgevo.model import jointmap
from cpgevo.model.jointmap import JointMap

_EXTRACTED = contextlib.ExitStack()  # assets of a zipped install, extracted once
atexit.register(_EXTRACTED.close)


def asset_path(name: str) -> Path:
    """The file ``name`` of the package's ``assets/`` folder, as a real path.

    MuJoCo opens files by path; a package imported from a zip archive has none,
    so there the file is extracted for the life of the process.
    """
    ref = importlib.resources.files("cpgevo.model").joinpath("assets", name)
    if isinstance(ref, Path):
        return ref.resolve()
    return Path(_EXTRACTED.enter_context(importlib.resources.as_file(ref)))


DEFAULT_PATH = asset_path("humanoid.xml")

# docs/conventions.md: the axes of the joints named in gait.py, one leg's
# (both legs use the same ones), then the arms' (defined with the joint map).
LEG_JOINT_AXES = jointmap.LEG_JOINT_AXES
ARM_JOINT_AXES = jointmap.ARM_JOINT_AXES

_HALF_PI, _QUARTER_PI = np.pi / 2, np.pi / 4
# Section II limits per leg joint (hip yaw is always 0, Eq. 6's theta_6); the
# ankles must hold the foot-flat angles over those limits.
_REQUIRED_LEG_RANGE = (
    (0.0, 0.0),
    (-_QUARTER_PI, _QUARTER_PI),
    (-_HALF_PI, _HALF_PI),
    (-_HALF_PI, 0.0),
    (-_HALF_PI, np.pi),  # -(hip_pitch + knee)
    (-_QUARTER_PI, _QUARTER_PI),  # -hip_roll
)
_RANGE_TOL = 1e-6


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """The robot model and everything the simulations read from it.

    Hashable by identity (``eq=False``), so it can be a static jit argument.
    Arrays are numpy, lengths in m, masses in kg, angles in rad. "Side" 0 is
    the left leg, 1 the right; ``k`` indexes a leg's 6 joints in the order of
    :data:`LEG_JOINT_NAMES` (yaw, roll, pitch, knee, ankle pitch, ankle roll).

    Attributes:
      path: the MJCF file read.
      mj_model: the compiled ``mujoco.MjModel`` (treat as read-only).
      leg_joint_names, arm_joint_names: the 12 and 4 joint names.
      leg_qpos_adr, leg_qvel_adr, leg_actuator: ``[12]`` int addresses in
        qpos, qvel and the actuator (ctrl) index of each leg joint.
      arm_qpos_adr, arm_qvel_adr, arm_actuator: the same, ``[4]``.
      leg_range: ``[12, 2]`` joint limits (lower, upper).
      arm_range: ``[4, 2]``.
      leg_offsets: ``[2, 6, 3]`` translation from the previous joint (from the
        root body origin for ``k = 0``) to joint ``k``, world-aligned at q = 0.
      leg_axes: ``[2, 6, 3]`` unit axis of joint ``k``, world frame at q = 0.
      sole_offset: ``[2, 3]`` from the last (ankle roll) joint to the centre of
        the sole's bottom face.
      foot_half_size: ``[3]`` half extents of the foot box (x, y, z).
      link_mass: ``[2, 6]`` mass of the body that joint ``k`` moves.
      link_com: ``[2, 6, 3]`` that body's centre of mass relative to joint
        ``k``'s position, world-aligned at q = 0.
      trunk_mass: mass of everything not in the legs (trunk, head, arms).
      trunk_com: ``[3]`` its centre of mass relative to the root body origin,
        with the arms at zero angles.
      total_mass: the whole robot.
      standing_height: root body origin above the floor at q = 0 with the
        soles on the floor.
      root_body: body id of the free-floating root (the trunk).
      foot_geoms: ``[2]`` geom ids of the left and right foot boxes.
      floor_geom: geom id of the floor plane.
      imu_site: site id of the inertial sensor.
      gyro_adr, accel_adr, quat_adr: ``sensordata`` start addresses of the
        IMU's gyro (3, rad/s), accelerometer (3, m/s^2) and frame
        quaternion (4, w x y z).
      stand_qpos: ``[nq]`` qpos of the ``stand`` keyframe.
      joint_map: the :class:`~cpgevo.model.jointmap.JointMap` that made the
        model canonical (the identity map for a model that already is).
    """

    path: Path
    mj_model: mujoco.MjModel
    leg_joint_names: tuple[str, ...]
    arm_joint_names: tuple[str, ...]
    leg_qpos_adr: np.ndarray
    leg_qvel_adr: np.ndarray
    leg_actuator: np.ndarray
    arm_qpos_adr: np.ndarray
    arm_qvel_adr: np.ndarray
    arm_actuator: np.ndarray
    leg_range: np.ndarray
    arm_range: np.ndarray
    leg_offsets: np.ndarray
    leg_axes: np.ndarray
    sole_offset: np.ndarray
    foot_half_size: np.ndarray
    link_mass: np.ndarray
    link_com: np.ndarray
    trunk_mass: float
    trunk_com: np.ndarray
    total_mass: float
    standing_height: float
    root_body: int
    foot_geoms: np.ndarray
    floor_geom: int
    imu_site: int
    gyro_adr: int
    accel_adr: int
    quat_adr: int
    stand_qpos: np.ndarray
    joint_map: JointMap = JointMap()

    def spec(self) -> mujoco.MjSpec:
        """A fresh ``mujoco.MjSpec`` of the (canonical) model, to extend."""
        return jointmap.canonical_spec(self.path, self.joint_map)

    @property
    def label(self) -> str:
        """The model file and its map, as run records name the robot."""
        jm = self.joint_map.path
        return f"{self.path}" + (f" (joint map {jm})" if jm is not None else "")


def _bad(path: Path, what: str) -> InputFileError:
    return InputFileError(f"robot model {path}: {what}")


def _compile(path: Path, jmap: JointMap) -> mujoco.MjModel:
    if not path.is_file():
        raise MissingPathError(f"robot model not found: {path}")
    if not jmap.identity:
        return jointmap.canonical_spec(path, jmap).compile()
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:  # mujoco reports parse and compile errors so
        first = str(err).strip().splitlines()[0] if str(err).strip() else "?"
        raise _bad(path, f"cannot be compiled: {first}") from None


def _joint(m: mujoco.MjModel, path: Path, name: str, axis: tuple) -> int:
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    if jid < 0:
        raise _bad(path, f"joint {name!r} is missing (docs/conventions.md)")
    if m.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
        raise _bad(path, f"joint {name!r} is not a hinge")
    if not np.allclose(m.jnt_axis[jid], axis, atol=1e-9):
        raise _bad(path, f"joint {name!r} has axis {m.jnt_axis[jid]}, not {axis}")
    body = m.jnt_bodyid[jid]
    if m.body_jntnum[body] != 1:
        raise _bad(path, f"body of joint {name!r} must hold exactly one joint")
    if not np.allclose(m.jnt_pos[jid], 0.0):
        raise _bad(path, f"joint {name!r} must sit at its body's origin")
    if not m.jnt_limited[jid]:
        raise _bad(path, f"joint {name!r} has no range")
    return jid


def _actuator(m: mujoco.MjModel, path: Path, jid: int, name: str) -> int:
    hits = np.flatnonzero(
        (m.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT)
        & (m.actuator_trnid[:, 0] == jid)
    )
    if hits.size != 1:
        raise _bad(path, f"joint {name!r} needs exactly one actuator")
    act = int(hits[0])
    # A <position> servo: force = kp (ctrl - q) with biasprm = (0, -kp, -kv).
    kp = m.actuator_gainprm[act, 0]
    if kp <= 0 or not np.isclose(m.actuator_biasprm[act, 1], -kp):
        raise _bad(path, f"actuator of {name!r} is not a position servo")
    if not np.allclose(m.actuator_ctrlrange[act], m.jnt_range[jid]):
        raise _bad(path, f"actuator of {name!r}: ctrlrange differs from the range")
    return act


def _sensor(m: mujoco.MjModel, path: Path, kind, site: int) -> int:
    hits = np.flatnonzero(
        (m.sensor_type == kind)
        & (m.sensor_objtype == mujoco.mjtObj.mjOBJ_SITE)
        & (m.sensor_objid == site)
    )
    if hits.size != 1:
        raise _bad(path, f"the imu site needs exactly one {kind.name} sensor")
    return int(m.sensor_adr[hits[0]])


def _foot(m: mujoco.MjModel, path: Path, body: int, name: str | None = None) -> int:
    geoms = [
        g
        for g in range(m.ngeom)
        if m.geom_bodyid[g] == body and (m.geom_contype[g] or m.geom_conaffinity[g])
        and (name is None or m.geom(g).name == name)
    ]
    if len(geoms) != 1 or m.geom_type[geoms[0]] != mujoco.mjtGeom.mjGEOM_BOX:
        raise _bad(path, "each ankle roll body needs exactly one colliding box")
    if not np.allclose(m.geom_quat[geoms[0]], (1, 0, 0, 0)):
        raise _bad(path, "foot boxes must be axis-aligned")
    return geoms[0]


def _check_collisions(m: mujoco.MjModel, path: Path, feet, floor: int,
                      only_feet: bool = True) -> None:  # fmt: skip
    """Only foot-floor pairs may collide (MJX cost grows with contact pairs),
    unless the joint map keeps the model's own contacts (``only_feet`` false:
    then the feet must still collide with the floor)."""
    for a in range(m.ngeom):
        for b in range(a + 1, m.ngeom):
            if m.geom_bodyid[a] == m.geom_bodyid[b]:
                continue
            collide = (m.geom_contype[a] & m.geom_conaffinity[b]) or (
                m.geom_contype[b] & m.geom_conaffinity[a]
            )
            allowed = {a, b} in ({feet[0], floor}, {feet[1], floor})
            if collide and not allowed and only_feet:
                ga, gb = m.geom(a).name or a, m.geom(b).name or b
                raise _bad(path, f"geoms {ga} and {gb} collide; only feet-floor may")
            if allowed and not collide:
                raise _bad(path, "a foot does not collide with the floor")


def _extract(m: mujoco.MjModel, path: Path, jmap: JointMap | None = None) -> Robot:
    jmap = JointMap() if jmap is None else jmap
    if m.nq < 7 or m.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE:
        raise _bad(path, "the first joint must be the root's free joint")
    root = int(m.jnt_bodyid[0])
    if not np.allclose(m.body_quat[1:], (1, 0, 0, 0)):
        raise _bad(path, "body frames must be world-aligned at qpos = 0 (no quats)")

    leg = [
        _joint(m, path, n, a)
        for n, a in zip(LEG_JOINT_NAMES, LEG_JOINT_AXES * 2, strict=True)
    ]
    arm = [
        _joint(m, path, n, a)
        for n, a in zip(ARM_JOINT_NAMES, ARM_JOINT_AXES, strict=True)
    ]
    leg_body = np.array([m.jnt_bodyid[j] for j in leg]).reshape(2, 6)
    for side in range(2):
        parent = root
        for k in range(6):
            if m.body_parentid[leg_body[side, k]] != parent:
                raise _bad(
                    path,
                    f"leg joint {LEG_JOINT_NAMES[6 * side + k]!r} "
                    "is not the child of the previous leg joint",
                )
            parent = leg_body[side, k]
    # The chain must hold the whole leg: no bodies hang off it.
    for side in range(2):
        top = leg_body[side, 0]
        if not np.isclose(m.body_subtreemass[top], m.body_mass[leg_body[side]].sum()):
            raise _bad(path, "a leg has bodies outside its 6-joint chain")

    leg_range = m.jnt_range[leg].copy()
    for i, name in enumerate(LEG_JOINT_NAMES):
        lo, hi = _REQUIRED_LEG_RANGE[i % 6]
        if leg_range[i, 0] > lo + _RANGE_TOL or leg_range[i, 1] < hi - _RANGE_TOL:
            raise _bad(
                path,
                f"range of {name!r} {leg_range[i]} does not contain "
                f"[{lo:.4f}, {hi:.4f}] (Section II, Eqs. 5-6)",
            )

    floor = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE]
    if len(floor) != 1 or m.geom_bodyid[floor[0]] != 0:
        raise _bad(path, "the model needs exactly one floor plane in the worldbody")
    only_feet = jmap.collisions == "feet"
    names = jointmap.SOLE_NAMES if jmap.sole_half_size is not None else jmap.foot_geoms
    feet = [
        _foot(m, path, leg_body[side, 5], None if names is None else names[side])
        for side in range(2)
    ]
    _check_collisions(m, path, feet, floor[0], only_feet)
    half = m.geom_size[feet]
    if not np.allclose(half[0], half[1]):
        raise _bad(path, "the two foot boxes differ in size")
    sole = m.geom_pos[feet] - half * np.array([0.0, 0.0, 1.0])

    offsets = m.body_pos[leg_body].copy()
    heights = -(offsets[:, :, 2].sum(axis=1) + sole[:, 2])
    if not np.isclose(heights[0], heights[1]):
        raise _bad(path, "the two legs differ in length")

    imu = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "imu")
    if imu < 0 or m.site_bodyid[imu] != root:
        raise _bad(path, "the trunk needs a site named 'imu'")
    sens = mujoco.mjtSensor

    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "stand")
    if key < 0:
        raise _bad(path, "keyframe 'stand' is missing")

    # Everything outside the legs, with the root at the origin and q = 0.
    data = mujoco.MjData(m)
    data.qpos[:] = m.qpos0
    data.qpos[:7] = (0, 0, 0, 1, 0, 0, 0)
    mujoco.mj_kinematics(m, data)
    in_leg = np.zeros(m.nbody, bool)
    in_leg[leg_body.ravel()] = True
    rest = ~in_leg
    rest[0] = False  # the world
    trunk_mass = float(m.body_mass[rest].sum())
    trunk_com = (m.body_mass[rest, None] * data.xipos[rest]).sum(0) / trunk_mass
    trunk_com = trunk_com - data.xpos[root]

    def ids(joints, table):
        return np.array([table[j] for j in joints], dtype=np.int32)

    return Robot(
        path=path,
        mj_model=m,
        leg_joint_names=LEG_JOINT_NAMES,
        arm_joint_names=ARM_JOINT_NAMES,
        leg_qpos_adr=ids(leg, m.jnt_qposadr),
        leg_qvel_adr=ids(leg, m.jnt_dofadr),
        leg_actuator=np.array(
            [
                _actuator(m, path, j, n)
                for j, n in zip(leg, LEG_JOINT_NAMES, strict=True)
            ],
            np.int32,
        ),
        arm_qpos_adr=ids(arm, m.jnt_qposadr),
        arm_qvel_adr=ids(arm, m.jnt_dofadr),
        arm_actuator=np.array(
            [
                _actuator(m, path, j, n)
                for j, n in zip(arm, ARM_JOINT_NAMES, strict=True)
            ],
            np.int32,
        ),
        leg_range=leg_range,
        arm_range=m.jnt_range[arm].copy(),
        leg_offsets=offsets,
        leg_axes=m.jnt_axis[leg].reshape(2, 6, 3).copy(),
        sole_offset=sole,
        foot_half_size=half[0].copy(),
        link_mass=m.body_mass[leg_body].copy(),
        link_com=m.body_ipos[leg_body].copy(),
        trunk_mass=trunk_mass,
        trunk_com=trunk_com,
        total_mass=float(mujoco.mj_getTotalmass(m)),
        standing_height=float(heights[0]),
        root_body=root,
        foot_geoms=np.array(feet, np.int32),
        floor_geom=int(floor[0]),
        imu_site=int(imu),
        gyro_adr=_sensor(m, path, sens.mjSENS_GYRO, imu),
        accel_adr=_sensor(m, path, sens.mjSENS_ACCELEROMETER, imu),
        quat_adr=_sensor(m, path, sens.mjSENS_FRAMEQUAT, imu),
        stand_qpos=m.key_qpos[key].copy(),
        joint_map=jmap,
    )


@functools.lru_cache(maxsize=8)
def _load_cached(path: Path, jmap: JointMap) -> Robot:
    robot = _extract(_compile(path, jmap), path, jmap)
    foot_geometry(robot, 0.0)  # the crossing rule's assumptions, checked here
    return robot


def joint_map_for(path: str | Path | None = None,
                  joint_map: str | Path | None = None) -> JointMap:  # fmt: skip
    """The map a model is read with: ``joint_map`` if given, else the model's
    own ``<model>.joints.toml`` beside it, else the identity map."""
    path = DEFAULT_PATH if not path else Path(path).expanduser().resolve()
    if joint_map:
        return jointmap.read(joint_map)
    own = jointmap.map_path_for(path)
    return jointmap.read(own) if own.is_file() else JointMap()


def load_robot(path: str | Path | None = None,
               joint_map: str | Path | None = None) -> Robot:  # fmt: skip
    """Reads, validates and caches the robot model.

    Args:
      path: an MJCF file; ``None`` (or ``""``) for :data:`DEFAULT_PATH`
        (``cpgevo/model/assets/humanoid.xml``).
      joint_map: its joint map (``cpgevo.model.jointmap``, docs/robots.md);
        ``None`` (or ``""``) for the model's own ``<model>.joints.toml``, or
        the identity map where there is none.

    Returns:
      The :class:`Robot`; the same object for the same resolved path and map.

    Raises:
      MissingPathError: the file or the map does not exist.
      InputFileError: the file does not compile, the map does not fit it, or
        the mapped model breaks docs/conventions.md (one line).
    """
    resolved = DEFAULT_PATH if not path else Path(path).expanduser().resolve()
    return _load_cached(resolved, joint_map_for(resolved, joint_map))


# The smallest lateral gap between the soles' rectangles that the crossing rule
# keeps (docs/decisions.md, "Feet never cross"): 5 mm, about the 3-D servos'
# lateral tracking error of a foot in the walking rollouts.
MIN_SOLE_GAP = 0.005


def foot_geometry(robot: Robot, min_gap: float = MIN_SOLE_GAP):
    """The legs' frontal-plane numbers for ``gait.leg_targets``'s crossing rule.

    Raises:
      ConfigError: ``min_gap`` is negative or not below the standing gap.
      InputFileError: a leg link below the hip roll joint has a lateral
        offset, or the legs differ (the closed-form rule assumes neither;
        docs/conventions.md).
    """
    off = np.asarray(robot.leg_offsets, np.float64)
    if np.any(np.abs(off[:, 2:, 1]) > 1e-9):
        raise _bad(robot.path, "leg links below the hip roll have a lateral offset")
    if not np.allclose(off[0, 1:, [0, 2]], off[1, 1:, [0, 2]]):
        raise _bad(robot.path, "the two legs' links differ")
    roll_y = off[:, 0, 1] + off[:, 1, 1]
    sole_y = np.asarray(robot.sole_offset, np.float64)[:, 1]
    f32 = partial(np.asarray, dtype=np.float32)
    feet = FootGeometry(
        roll_y=f32(roll_y),
        sole_y=f32(sole_y),
        half_width=np.float32(robot.foot_half_size[1]),
        thigh=f32(off[0, 3, [0, 2]]),
        shank=f32(off[0, 4, [0, 2]]),
        drop=np.float32(off[0, 2, 2] + off[0, 5, 2]),
        min_gap=np.float32(0.0),
    )
    return with_min_gap(feet, min_gap)
