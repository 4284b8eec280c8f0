"""Joint maps: a user's MJCF biped read as the canonical robot (beyond the paper).

cpgevo reads one kind of robot (docs/conventions.md): the 12 leg joints and 4
arm joints of :data:`~cpgevo.cpg.gait.LEG_JOINT_NAMES` /
:data:`~cpgevo.cpg.gait.ARM_JOINT_NAMES`, both legs on the same axes, every
hinge at its body's origin, one colliding box per foot, an ``imu`` site with a
gyro, an accelerometer and a frame quaternion, a ``stand`` keyframe. Public
models of kid-size bipeds follow none of that. A joint map (a small TOML, by
default ``<model>.joints.toml`` beside the model; docs/robots.md) says how the
model maps onto it, and :func:`canonical_spec` rewrites the model into that
form with ``mujoco.MjSpec``, physically unchanged:

- joints renamed to the canonical names (their actuators and joint sensors
  follow); a sign of -1 flips the joint's axis, range and standing angle, so
  the same servo target turns the same way as on the default robot;
- a hinge off its body's origin: the body's frame moves onto the hinge and
  everything the body holds moves back (the same world positions);
- joints the map lists as ``fixed`` are welded at 0, their actuators removed;
- feet: the model's foot boxes, or a sole box given in the map (for mesh
  feet); with ``collisions = "feet"`` (default, MJX's speed) only the soles
  and the floor collide, with ``"model"`` the model's own contacts stay;
- a floor plane is added where the model has none; the IMU site and its three
  sensors are added where the map names only the trunk body;
- the standing pose becomes the ``stand`` keyframe (a keyframe of the model,
  or joint angles with the height found so that the soles touch the floor).

What is refused, in one line (``InputFileError``): a map that does not fit its
model (a missing or unmapped joint, a sign not +-1, no sole, a standing pose
whose feet are off the floor), and what the rewrite does not handle: body
frames rotated at q = 0, a joint ``ref``. The canonical form's own checks
(``robot.load_robot``) follow. The identity map (every name its own, every
sign +1) changes nothing: the default robot has one (``assets/humanoid.joints.toml``).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import mujoco
import numpy as np

from cpgevo.cpg.gait import ARM_JOINT_NAMES, LEG_JOINT_NAMES
from cpgevo.errors import InputFileError, MissingPathError

CANONICAL = LEG_JOINT_NAMES + ARM_JOINT_NAMES
# docs/conventions.md: the world axis of each canonical joint at q = 0 (x
# forward, y left, z up); one leg's, both legs the same, then the arms'.
_YAW, _ROLL, _PITCH = (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)
LEG_JOINT_AXES = (_YAW, _ROLL, _PITCH, _PITCH, _PITCH, _ROLL)
ARM_JOINT_AXES = (_PITCH, _ROLL, _PITCH, _ROLL)
CANONICAL_AXES = dict(zip(CANONICAL, LEG_JOINT_AXES * 2 + ARM_JOINT_AXES, strict=True))
COLLISIONS = ("feet", "model")
SOLE_NAMES = ("l_sole", "r_sole")
FOOT_ON_FLOOR_TOL = 0.002  # m: a standing pose's soles within this of the floor
_SECTIONS = ("joints", "signs", "fixed", "stand", "imu", "feet")


@dataclasses.dataclass(frozen=True)
class JointMap:
    """How a model's joints, feet, IMU and standing pose map onto the canonical
    robot (module docstring). Hashable: a robot is cached by its map.

    Attributes:
      path: the TOML read (``None`` for the identity map).
      joints: ``(canonical, model name)`` for the 16 canonical joints.
      signs: ``[16]`` +-1 against docs/conventions.md, in :data:`CANONICAL` order.
      fixed: model joints welded at 0.
      stand_keyframe: the model's keyframe of the standing pose, or ``None``
        with ``stand_angles``.
      stand_angles: ``(canonical, angle)`` in canonical signs; the rest 0.
      imu_site: the model's IMU site, or ``None`` with ``imu_body``.
      imu_body, imu_pos: the trunk body the ``imu`` site is added to, at ``imu_pos``.
      foot_geoms: the model's two foot boxes (left, right), or ``None`` with
        a sole box.
      sole_half_size: ``[3]`` half extents of the sole box added to each ankle
        roll body; ``sole_pos`` ``[2, 3]`` its centre in that body's frame
        (after the frame moved onto the hinge).
      collisions: ``"feet"`` or ``"model"``.
    """

    path: Path | None = None
    joints: tuple[tuple[str, str], ...] = tuple((n, n) for n in CANONICAL)
    signs: tuple[int, ...] = (1,) * len(CANONICAL)
    fixed: tuple[str, ...] = ()
    stand_keyframe: str | None = "stand"
    stand_angles: tuple[tuple[str, float], ...] = ()
    imu_site: str | None = "imu"
    imu_body: str | None = None
    imu_pos: tuple[float, ...] = (0.0, 0.0, 0.0)
    foot_geoms: tuple[str, ...] | None = None
    sole_half_size: tuple[float, ...] | None = None
    sole_pos: tuple[tuple[float, ...], ...] | None = None
    collisions: str = "feet"

    @property
    def model_names(self) -> dict[str, str]:
        return dict(self.joints)

    @property
    def identity(self) -> bool:
        """Nothing to rewrite: the model already is the canonical robot."""
        return (
            all(a == b for a, b in self.joints)
            and all(s == 1 for s in self.signs)
            and not self.fixed
            and self.stand_keyframe == "stand"
            and self.imu_site == "imu"
            and self.sole_half_size is None
            and self.collisions == "feet"
        )


def map_path_for(model: Path) -> Path:
    """Where a model's own map lives: ``<model without .xml>.joints.toml``."""
    return model.with_name(model.stem + ".joints.toml")


def _bad(path, what: str) -> InputFileError:
    return InputFileError(f"joint map {path}: {what}")


def _vector(path, where: str, value, n: int) -> tuple[float, ...]:
    ok = isinstance(value, list | tuple) and len(value) == n
    ok = ok and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    )
    if not ok or not all(np.isfinite(v) for v in value):
        raise _bad(path, f"{where} must be a list of {n} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def read(path: str | Path) -> JointMap:
    """Parses and checks a joint map TOML (its fit to a model is checked by
    :func:`canonical_spec`).

    Raises:
      MissingPathError: the file does not exist.
      InputFileError: it is not TOML or breaks the format (one line).
    """
    path = Path(path).expanduser().resolve()
    if not path.is_file():
        raise MissingPathError(f"joint map not found: {path}")
    try:
        data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise _bad(path, f"not valid TOML: {err}") from None
    for key, value in data.items():
        if key not in _SECTIONS or not isinstance(value, dict):
            raise _bad(path, f"unknown section [{key}]; valid: {', '.join(_SECTIONS)}")
    joints = data.get("joints", {})
    for key, value in joints.items():
        if key not in CANONICAL:
            raise _bad(
                path, f"[joints] {key}: not a canonical joint ({', '.join(CANONICAL)})"
            )
        if not isinstance(value, str) or not value:
            raise _bad(
                path, f"[joints] {key} must be the model's joint name, got {value!r}"
            )
    names = {n: joints.get(n, n) for n in CANONICAL}
    if len(set(names.values())) != len(names):
        raise _bad(path, "[joints] maps two canonical joints to one model joint")
    signs = data.get("signs", {})
    for key, value in signs.items():
        if key not in CANONICAL:
            raise _bad(path, f"[signs] {key}: not a canonical joint")
        if isinstance(value, bool) or value not in (1, -1):
            raise _bad(path, f"[signs] {key} must be 1 or -1, got {value!r}")
    fixed = data.get("fixed", {})
    if set(fixed) - {"joints"}:
        raise _bad(path, "[fixed] takes one key, joints = [...]")
    welded = fixed.get("joints", [])
    if not isinstance(welded, list) or not all(isinstance(j, str) for j in welded):
        raise _bad(path, "[fixed] joints must be a list of joint names")
    if set(welded) & set(names.values()):
        raise _bad(path, "[fixed] lists a joint that [joints] maps")
    stand = data.get("stand", {})
    if set(stand) - {"keyframe", "angles"} or len(stand) > 1:
        raise _bad(path, "[stand] takes keyframe = NAME or angles = {joint = rad, ...}")
    keyframe, angles = "stand", ()
    if "keyframe" in stand:
        keyframe = stand["keyframe"]
        if not isinstance(keyframe, str) or not keyframe:
            raise _bad(path, f"[stand] keyframe must be a name, got {keyframe!r}")
    if "angles" in stand:
        keyframe = None
        if not isinstance(stand["angles"], dict):
            raise _bad(path, "[stand] angles must be a table {joint = rad, ...}")
        for key, value in stand["angles"].items():
            if key not in CANONICAL:
                raise _bad(path, f"[stand] angles: {key} is not a canonical joint")
            _vector(path, f"[stand] angles.{key}", [value], 1)
        angles = tuple((k, float(v)) for k, v in stand["angles"].items())
    imu = data.get("imu", {})
    if set(imu) - {"site", "body", "pos"} or ("site" in imu) == ("body" in imu) and imu:
        raise _bad(path, "[imu] takes site = NAME, or body = NAME with pos = [x, y, z]")
    for key in ("site", "body"):
        if key in imu and (not isinstance(imu[key], str) or not imu[key]):
            raise _bad(path, f"[imu] {key} must be a name, got {imu[key]!r}")
    if "pos" in imu and "body" not in imu:
        raise _bad(path, "[imu] pos goes with body")
    feet = data.get("feet", {})
    if set(feet) - {"geoms", "sole_half_size", "sole_pos", "collisions"}:
        raise _bad(path, "[feet] takes geoms, sole_half_size, sole_pos, collisions")
    geoms = feet.get("geoms")
    if geoms is not None and (
        not isinstance(geoms, list) or len(geoms) != 2
        or not all(isinstance(g, str) and g for g in geoms)
    ):  # fmt: skip
        raise _bad(path, "[feet] geoms must be the two foot boxes' names [left, right]")
    half = feet.get("sole_half_size")
    if (half is None) != (feet.get("sole_pos") is None):
        raise _bad(path, "[feet] sole_half_size and sole_pos go together")
    if half is not None and geoms is not None:
        raise _bad(path, "[feet] gives geoms or a sole box, not both")
    sole_pos = None
    if half is not None:
        half = _vector(path, "[feet] sole_half_size", half, 3)
        if min(half) <= 0:
            raise _bad(path, f"[feet] sole_half_size must be > 0, got {list(half)}")
        pos = feet["sole_pos"]
        if not isinstance(pos, list) or len(pos) != 2:
            raise _bad(
                path, "[feet] sole_pos must be [[x, y, z] left, [x, y, z] right]"
            )
        sole_pos = tuple(
            _vector(path, f"[feet] sole_pos[{i}]", p, 3) for i, p in enumerate(pos)
        )
    collisions = feet.get("collisions", "feet")
    if collisions not in COLLISIONS:
        raise _bad(
            path, f"[feet] collisions must be one of {COLLISIONS}, got {collisions!r}"
        )
    return JointMap(
        path=path,
        joints=tuple(names.items()),
        signs=tuple(int(signs.get(n, 1)) for n in CANONICAL),
        fixed=tuple(welded),
        stand_keyframe=keyframe,
        stand_angles=angles,
        imu_site=imu.get("site", "imu" if not imu else None),
        imu_body=imu.get("body"),
        imu_pos=_vector(path, "[imu] pos", imu.get("pos", [0, 0, 0]), 3),
        foot_geoms=tuple(geoms) if geoms is not None else None,
        sole_half_size=half,
        sole_pos=sole_pos,
        collisions=collisions,
    )


# -- the rewrite -------------------------------------------------------------------


def _named(items, name: str):
    for item in items:
        if item.name == name:
            return item
    return None


def _shift_children(body, p: np.ndarray) -> None:
    """Move everything ``body`` holds by ``-p`` (its frame moves by ``+p``)."""
    for elem in (
        list(body.geoms) + list(body.sites) + list(body.cameras) + list(body.lights)
    ):
        if hasattr(elem, "fromto") and np.isfinite(elem.fromto[0]):
            elem.fromto = np.asarray(elem.fromto) - np.concatenate([p, p])
        else:
            elem.pos = np.asarray(elem.pos) - p
    for child in body.bodies:
        child.pos = np.asarray(child.pos) - p
    if body.explicitinertial:
        body.ipos = np.asarray(body.ipos) - p


def _soles_z(m: mujoco.MjModel, qpos: np.ndarray, feet) -> np.ndarray:
    """The lowest z of each foot box at ``qpos``."""
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    out = []
    for g in feet:
        half = m.geom_size[g]
        corners = (
            np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * half
        )
        world = d.geom_xpos[g] + corners @ d.geom_xmat[g].reshape(3, 3).T
        out.append(world[:, 2].min())
    return np.array(out)


def canonical_spec(model: Path, jmap: JointMap) -> mujoco.MjSpec:
    """The model as the canonical robot (module docstring): a fresh
    ``mujoco.MjSpec`` to compile (or to extend, as the 3-D environment does).

    Raises:
      InputFileError: the map does not fit the model, or the model needs a
        rewrite that is not handled (one line each).
    """
    spec = mujoco.MjSpec.from_file(str(model))
    if jmap.identity:
        return spec
    where = jmap.path or model
    try:
        m0 = spec.compile()
    except ValueError as err:
        first = (str(err).strip().splitlines() or ["?"])[0]
        raise InputFileError(
            f"robot model {model}: cannot be compiled: {first}"
        ) from None
    spec = mujoco.MjSpec.from_file(str(model))  # compile() may fill in defaults
    names = jmap.model_names
    sign = dict(zip(CANONICAL, jmap.signs, strict=True))
    joints = {j.name: j for j in spec.joints}
    free = [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_FREE]
    if len(free) != 1:
        raise _bad(where, "the model needs exactly one free joint (its floating trunk)")
    for canon, name in names.items():
        if name not in joints:
            raise _bad(where, f"{canon} = {name!r}: the model has no joint {name!r}")
        if joints[name].type != mujoco.mjtJoint.mjJNT_HINGE:
            raise _bad(where, f"{canon} = {name!r} is not a hinge")
        if joints[name].ref != 0 or joints[name].springref != 0:
            raise _bad(where, f"joint {name!r} has a ref or springref; not supported")
    for name in jmap.fixed:
        if name not in joints:
            raise _bad(where, f"[fixed] {name!r}: the model has no such joint")
    mapped, fixed = set(names.values()), set(jmap.fixed)
    for name, j in joints.items():
        if j is free[0] or name in mapped or name in fixed:
            continue
        raise _bad(where, f"the model's joint {name!r} is neither mapped nor fixed")

    # The standing pose in the model's own coordinates, before anything moves.
    qadr = {mujoco.mj_id2name(m0, mujoco.mjtObj.mjOBJ_JOINT, j): m0.jnt_qposadr[j]
            for j in range(m0.njnt)}  # fmt: skip
    if jmap.stand_keyframe is not None:
        key = mujoco.mj_name2id(m0, mujoco.mjtObj.mjOBJ_KEY, jmap.stand_keyframe)
        if key < 0:
            raise _bad(
                where, f"[stand] the model has no keyframe {jmap.stand_keyframe!r}"
            )
        q_model = m0.key_qpos[key].copy()
        root = q_model[qadr[free[0].name] : qadr[free[0].name] + 7]
        stand = {c: sign[c] * q_model[qadr[n]] for c, n in names.items()}
        welded = {n: q_model[qadr[n]] for n in jmap.fixed}
        if any(abs(v) > 1e-6 for v in welded.values()):
            raise _bad(where, "[fixed] joints are welded at 0, the keyframe bends one")
    else:
        root = None
        stand = {c: 0.0 for c in CANONICAL} | dict(jmap.stand_angles)

    # Fixed joints: welded at 0 with their actuators (and sensors) gone.
    for act in list(spec.actuators):
        if act.target in fixed:
            spec.delete(act)
    for sensor in list(spec.sensors):
        if sensor.objtype == mujoco.mjtObj.mjOBJ_JOINT and sensor.objname in fixed:
            spec.delete(sensor)
    for name in jmap.fixed:
        spec.delete(joints[name])

    # Joint names in two passes (a model may use a canonical name for another
    # joint, and names stay unique); the references are strings, set once.
    canon_of = {name: canon for canon, name in names.items()}
    for i, name in enumerate(canon_of):
        joints[name].name = f"__cpgevo_{i}"
    for name, canon in canon_of.items():
        joints[name].name = canon
    for act in spec.actuators:
        act.target = canon_of.get(act.target, act.target)
    for sensor in spec.sensors:
        if sensor.objtype == mujoco.mjtObj.mjOBJ_JOINT:
            sensor.objname = canon_of.get(sensor.objname, sensor.objname)

    for canon in CANONICAL:
        j = spec.joint(canon)
        axis = np.asarray(j.axis, np.float64)
        axis = axis / max(np.linalg.norm(axis), 1e-300)
        turn = float(axis @ np.asarray(CANONICAL_AXES[canon]))
        if abs(abs(turn) - 1.0) < 1e-9 and np.sign(turn) != sign[canon]:
            raise _bad(
                where,
                f"[signs] {canon} = {sign[canon]}, but its joint {names[canon]!r} "
                f"turns about {axis.round(6).tolist()}, which is "
                f"{'with' if turn > 0 else 'against'} the convention's "
                f"{list(CANONICAL_AXES[canon])}: its sign is {int(np.sign(turn))}",
            )
        if sign[canon] < 0:
            j.axis = -np.asarray(j.axis)
            lo, hi = np.asarray(j.range)
            j.range = np.array([-hi, -lo])
            for act in spec.actuators:
                if act.target == canon and not act.inheritrange:
                    lo, hi = np.asarray(act.ctrlrange)
                    act.ctrlrange = np.array([-hi, -lo])
        p = np.asarray(j.pos, np.float64)
        if np.any(p != 0):
            body = j.parent
            body.pos = np.asarray(body.pos) + p
            _shift_children(body, p)
            j.pos = np.zeros(3)

    _feet(spec, jmap, where)
    _imu(spec, jmap, where)
    for key in list(spec.keys):
        spec.delete(key)
    m = _compile(spec, model)
    qpos = m.qpos0.copy()
    for canon, angle in stand.items():
        qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, canon)]] = (
            angle
        )
    feet = [
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in _foot_names(jmap)
    ]
    if root is None:  # joint angles: upright, the lower sole on the floor
        qpos[3:7] = (1, 0, 0, 0)
        qpos[2] = 0.0
        qpos[2] = -_soles_z(m, qpos, feet).min()
    else:
        qpos[:7] = root
    soles = _soles_z(m, qpos, feet)
    if np.any(np.abs(soles) > FOOT_ON_FLOOR_TOL):
        raise _bad(
            where,
            f"in the standing pose the soles are {soles[0] * 1e3:.1f} and "
            f"{soles[1] * 1e3:.1f} mm above the floor (at most "
            f"{FOOT_ON_FLOOR_TOL * 1e3:g} mm)",
        )
    key = spec.add_key()
    key.name = "stand"
    key.qpos = qpos
    return spec


def _foot_names(jmap: JointMap) -> tuple[str, str]:
    return (
        SOLE_NAMES
        if jmap.sole_half_size is not None
        else tuple(jmap.foot_geoms or ("l_foot", "r_foot"))
    )


def _feet(spec: mujoco.MjSpec, jmap: JointMap, where) -> None:
    """The soles (the model's boxes, or the map's added), the floor, and which
    geoms collide."""
    if jmap.sole_half_size is not None:
        for side, name in enumerate(SOLE_NAMES):
            body = spec.joint(CANONICAL[6 * side + 5]).parent  # ankle roll
            g = body.add_geom()
            g.name = name
            g.type = mujoco.mjtGeom.mjGEOM_BOX
            g.size = np.asarray(jmap.sole_half_size)
            g.pos = np.asarray(jmap.sole_pos[side])
            g.mass = 0.0
            g.group = 3
            g.friction = np.array([1.0, 0.005, 0.0001])
            g.condim = 3
    feet = [_named(spec.geoms, n) for n in _foot_names(jmap)]
    for name, g in zip(_foot_names(jmap), feet, strict=True):
        if g is None:
            raise _bad(where, f"[feet] the model has no geom {name!r}")
    floor = [g for g in spec.worldbody.geoms if g.type == mujoco.mjtGeom.mjGEOM_PLANE]
    if not floor:
        g = spec.worldbody.add_geom()
        g.name = "floor"
        g.type = mujoco.mjtGeom.mjGEOM_PLANE
        g.size = np.array([0.0, 0.0, 0.05])
        g.friction = np.array([1.0, 0.005, 0.0001])
        g.condim = 3
        floor = [g]
    if jmap.collisions == "feet":
        for g in spec.geoms:
            g.contype, g.conaffinity = 0, 0
    floor[0].contype, floor[0].conaffinity = 1, 0
    for g in feet:
        g.contype, g.conaffinity = 0, 1


def _imu(spec: mujoco.MjSpec, jmap: JointMap, where) -> None:
    """The ``imu`` site on the trunk, with a gyro, accelerometer, frame quat."""
    if jmap.imu_site is not None:
        site = _named(spec.sites, jmap.imu_site)
        if site is None:
            raise _bad(where, f"[imu] the model has no site {jmap.imu_site!r}")
        for sensor in spec.sensors:
            if sensor.objname == site.name and sensor.objtype in (
                mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_UNKNOWN
            ):  # fmt: skip
                sensor.objname = "imu"
        site.name = "imu"
    else:
        body = _named(spec.bodies, jmap.imu_body)
        if body is None:
            raise _bad(where, f"[imu] the model has no body {jmap.imu_body!r}")
        site = body.add_site()
        site.name = "imu"
        site.pos = np.asarray(jmap.imu_pos)
    have = {s.type for s in spec.sensors if s.objname == "imu"}
    for kind in (mujoco.mjtSensor.mjSENS_GYRO, mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                 mujoco.mjtSensor.mjSENS_FRAMEQUAT):  # fmt: skip
        if kind not in have:
            s = spec.add_sensor()
            s.type = kind
            s.objtype = mujoco.mjtObj.mjOBJ_SITE
            s.objname = "imu"


def _compile(spec: mujoco.MjSpec, model: Path) -> mujoco.MjModel:
    try:
        return spec.compile()
    except ValueError as err:
        first = (str(err).strip().splitlines() or ["?"])[0]
        raise InputFileError(
            f"robot model {model}: the mapped model cannot be compiled: {first}"
        ) from None
