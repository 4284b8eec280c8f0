"""Tests of cpgevo.model.robot: what it reads from the robot model, checked
against MuJoCo's own kinematics, and the model against docs/conventions.md."""

from __future__ import annotations

import re

import mujoco
import numpy as np
import pytest

from cpgevo.errors import InputFileError, MissingPathError
from cpgevo.model.robot import (
    ARM_JOINT_NAMES,
    DEFAULT_PATH,
    LEG_JOINT_NAMES,
    load_robot,
)


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def _rot(axis, angle):
    """Rodrigues: rotation matrix about a unit axis."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _quat_to_mat(quat):
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, float))
    return mat.reshape(3, 3)


def _chain(robot, q_leg, root_pos, root_rot):
    """Numpy forward kinematics of both legs from the extracted chain.

    Returns joint positions [2, 6, 3], link CoMs [2, 6, 3], sole centres
    [2, 3] and foot rotations [2, 3, 3], all in the world frame.
    """
    joints = np.zeros((2, 6, 3))
    coms = np.zeros((2, 6, 3))
    soles = np.zeros((2, 3))
    feet = np.zeros((2, 3, 3))
    for side in range(2):
        pos, rot = np.asarray(root_pos, float), np.asarray(root_rot, float)
        for k in range(6):
            pos = pos + rot @ robot.leg_offsets[side, k]
            rot = rot @ _rot(robot.leg_axes[side, k], q_leg[6 * side + k])
            joints[side, k] = pos
            coms[side, k] = pos + rot @ robot.link_com[side, k]
        soles[side] = pos + rot @ robot.sole_offset[side]
        feet[side] = rot
    return joints, coms, soles, feet


def _mj_pose(robot, q_leg, root_pos=(0, 0, 0), root_quat=(1, 0, 0, 0)):
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[:3], d.qpos[3:7] = root_pos, root_quat
    d.qpos[robot.leg_qpos_adr] = q_leg
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    return d


def _leg_bodies(robot):
    m = robot.mj_model
    return np.array([m.jnt_bodyid[m.joint(n).id] for n in LEG_JOINT_NAMES]).reshape(
        2, 6
    )


def test_names_order_and_addresses(robot):
    m = robot.mj_model
    assert robot.leg_joint_names == LEG_JOINT_NAMES
    assert robot.arm_joint_names == ARM_JOINT_NAMES
    for names, qadr, vadr, act in (
        (LEG_JOINT_NAMES, robot.leg_qpos_adr, robot.leg_qvel_adr, robot.leg_actuator),
        (ARM_JOINT_NAMES, robot.arm_qpos_adr, robot.arm_qvel_adr, robot.arm_actuator),
    ):
        for i, name in enumerate(names):
            jid = m.joint(name).id
            assert qadr[i] == m.jnt_qposadr[jid]
            assert vadr[i] == m.jnt_dofadr[jid]
            assert m.actuator_trnid[act[i], 0] == jid
    # 12 leg + 4 arm servos, nothing else.
    assert m.nu == 16
    assert len(set(robot.leg_actuator) | set(robot.arm_actuator)) == 16


def test_axes_follow_conventions(robot):
    # docs/conventions.md: yaw +z, roll +x, pitch/knee/ankle pitch -y, both legs.
    one_leg = np.array(
        [[0, 0, 1], [1, 0, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [1, 0, 0]]
    )
    np.testing.assert_array_equal(robot.leg_axes, np.stack([one_leg, one_leg]))


def test_ranges_contain_paper_limits(robot):
    r = robot.leg_range.reshape(2, 6, 2)
    half, quarter = np.pi / 2, np.pi / 4
    for side in range(2):
        assert r[side, 2, 0] <= -half and r[side, 2, 1] >= half  # hip pitch
        assert r[side, 1, 0] <= -quarter and r[side, 1, 1] >= quarter  # hip roll
        assert r[side, 3, 0] <= -half and r[side, 3, 1] >= 0  # knee
        assert r[side, 4, 0] <= -half and r[side, 4, 1] >= np.pi  # ankle pitch
    np.testing.assert_allclose(
        robot.mj_model.actuator_ctrlrange[robot.leg_actuator], robot.leg_range
    )
    np.testing.assert_allclose(
        robot.mj_model.actuator_ctrlrange[robot.arm_actuator], robot.arm_range
    )


def test_masses(robot):
    m = robot.mj_model
    assert robot.total_mass == pytest.approx(mujoco.mj_getTotalmass(m))
    assert robot.trunk_mass + robot.link_mass.sum() == pytest.approx(robot.total_mass)
    # A kid-size robot of the OP3's class (0.51 m, about 3-3.5 kg).
    assert 2.8 < robot.total_mass < 4.0


def test_whole_body_com_at_zero_arms(robot):
    rng = np.random.default_rng(0)
    q = rng.uniform(robot.leg_range[:, 0], robot.leg_range[:, 1])
    d = _mj_pose(robot, q)
    _, coms, _, _ = _chain(robot, q, np.zeros(3), np.eye(3))
    com = (
        robot.trunk_mass * robot.trunk_com
        + (robot.link_mass[..., None] * coms).sum((0, 1))
    ) / robot.total_mass
    np.testing.assert_allclose(com, d.subtree_com[robot.root_body], atol=1e-9)


@pytest.mark.parametrize("seed", [None, 1, 2, 3])
def test_chain_reproduces_mujoco_kinematics(robot, seed):
    bodies = _leg_bodies(robot)
    m = robot.mj_model
    if seed is None:  # q = 0, root at the origin
        q, pos, quat = np.zeros(12), np.zeros(3), np.array([1.0, 0, 0, 0])
    else:
        rng = np.random.default_rng(seed)
        q = rng.uniform(robot.leg_range[:, 0], robot.leg_range[:, 1])
        pos = rng.normal(size=3)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
    d = _mj_pose(robot, q, pos, quat)
    joints, coms, soles, feet = _chain(robot, q, pos, _quat_to_mat(quat))
    np.testing.assert_allclose(joints, d.xpos[bodies], atol=1e-12)
    np.testing.assert_allclose(coms, d.xipos[bodies], atol=1e-12)
    np.testing.assert_allclose(feet, d.xmat[bodies[:, 5]].reshape(2, 3, 3), atol=1e-12)
    # The sole centre is the foot box centre minus its half height along the
    # foot's z axis.
    g = robot.foot_geoms
    np.testing.assert_allclose(robot.foot_half_size, m.geom_size[g[0]])
    bottom = d.geom_xpos[g] - robot.foot_half_size[2] * feet[:, :, 2]
    np.testing.assert_allclose(soles, bottom, atol=1e-12)


def test_foot_flat_rule_and_signs(robot):
    """Eqs. (5)-(6) with the conventions keep the feet parallel to the floor,
    and each positive angle moves the limb the way conventions.md says."""
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = np.zeros(12)
        for side in range(2):
            hip_roll = rng.uniform(-np.pi / 4, np.pi / 4)
            hip_pitch = rng.uniform(-np.pi / 2, np.pi / 2)
            knee = rng.uniform(-np.pi / 2, 0)
            q[6 * side : 6 * side + 6] = (
                0,
                hip_roll,
                hip_pitch,
                knee,
                -(hip_pitch + knee),
                -hip_roll,
            )
        _, _, _, feet = _chain(robot, q, np.zeros(3), np.eye(3))
        np.testing.assert_allclose(feet, np.stack([np.eye(3)] * 2), atol=1e-12)

    def sole(index, angle):
        q = np.zeros(12)
        q[index] = angle
        return _chain(robot, q, np.zeros(3), np.eye(3))[2]

    zero = sole(0, 0.0)
    assert sole(2, 0.3)[0, 0] > zero[0, 0]  # hip pitch +: leg swings forward
    assert sole(8, 0.3)[1, 0] > zero[1, 0]
    assert sole(3, -0.3)[0, 0] < zero[0, 0]  # knee -: shank swings back
    assert sole(1, 0.3)[0, 1] > zero[0, 1]  # l_hip_roll +: outward (left)
    assert sole(7, 0.3)[1, 1] > zero[1, 1]  # r_hip_roll +: inward (left)
    toes = robot.sole_offset[0] + np.array([robot.foot_half_size[0], 0, 0])
    up = _rot(robot.leg_axes[0, 4], 0.3) @ toes
    assert up[2] > toes[2]  # ankle pitch +: toes up


def test_standing_height_and_stand_keyframe(robot):
    m = robot.mj_model
    expected = -(robot.leg_offsets[0, :, 2].sum() + robot.sole_offset[0, 2])
    assert robot.standing_height == pytest.approx(expected)
    assert 0.2 < robot.standing_height < 0.4
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qpos, robot.stand_qpos)
    assert d.xpos[robot.root_body, 2] == pytest.approx(robot.standing_height)
    for g in robot.foot_geoms:  # all four bottom corners on z = 0
        rot = d.geom_xmat[g].reshape(3, 3)
        h = m.geom_size[g]
        for sx in (-1, 1):
            for sy in (-1, 1):
                corner = d.geom_xpos[g] + rot @ (h * np.array([sx, sy, -1]))
                assert corner[2] == pytest.approx(0.0, abs=1e-12)
    # Robot height about 0.5 m: the highest geom point above the floor.
    top = max(
        d.geom_xpos[g, 2] + m.geom_rbound[g]
        for g in range(m.ngeom)
        if g != robot.floor_geom
    )
    assert 0.45 < top < 0.6


def test_only_feet_touch_the_floor(robot):
    m = robot.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    # Drop the robot on its side: still only foot-floor contacts can exist.
    d.qpos[2] = 0.05
    d.qpos[3:7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0)
    mujoco.mj_forward(m, d)
    for i in range(d.ncon):
        pair = {int(d.contact[i].geom1), int(d.contact[i].geom2)}
        assert robot.floor_geom in pair
        assert pair & set(robot.foot_geoms.tolist())


def test_stands_for_one_second_in_mujoco(robot):
    m = robot.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    d.ctrl[robot.leg_actuator] = robot.stand_qpos[robot.leg_qpos_adr]
    d.ctrl[robot.arm_actuator] = robot.stand_qpos[robot.arm_qpos_adr]
    n = round(1.0 / m.opt.timestep)
    for _ in range(n):
        mujoco.mj_step(m, d)
    assert abs(d.qpos[2] - robot.standing_height) < 3e-3
    # Trunk still upright (z axis within 0.05 rad of vertical).
    z_axis = d.xmat[robot.root_body].reshape(3, 3)[:, 2]
    assert np.arccos(np.clip(z_axis[2], -1, 1)) < 0.05
    # The IMU reads gravity (accelerometer ~ +9.81 z) and a near-still gyro.
    acc = d.sensordata[robot.accel_adr : robot.accel_adr + 3]
    gyro = d.sensordata[robot.gyro_adr : robot.gyro_adr + 3]
    assert acc[2] == pytest.approx(9.81, abs=0.3)
    assert np.abs(gyro).max() < 0.05
    quat = d.sensordata[robot.quat_adr : robot.quat_adr + 4]
    np.testing.assert_allclose(np.abs(quat[0]), 1.0, atol=1e-3)


def test_cached_and_hashable(robot):
    assert load_robot() is robot
    assert load_robot(DEFAULT_PATH) is robot
    assert hash(robot) == hash(load_robot())


def test_missing_file(tmp_path):
    with pytest.raises(MissingPathError, match="not found"):
        load_robot(tmp_path / "nope.xml")


def test_garbled_file(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(InputFileError) as err:
        load_robot(bad)
    assert "\n" not in str(err.value)


def _variant(tmp_path, old, new):
    text = DEFAULT_PATH.read_text()
    assert old in text
    path = tmp_path / "variant.xml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            '<joint name="l_knee" axis="0 -1 0"',
            '<joint name="l_knee" axis="0 1 0"',
            "axis",
        ),
        ('"r_hip_roll"', '"r_hip_rol"', "missing"),
        ('range="-1.65 0.05"', 'range="-1.2 0.05"', "does not contain"),
        (
            '<geom name="head" type="box"',
            '<geom name="head" contype="1" conaffinity="1" type="box"',
            "collide",
        ),
        ('<key name="stand"', '<key name="crouch"', "stand"),
    ],
)
def test_model_breaking_conventions_is_rejected(tmp_path, old, new, message):
    with pytest.raises(InputFileError, match=re.escape(message)):
        load_robot(_variant(tmp_path, old, new))
