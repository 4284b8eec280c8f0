"""The planar walker: forward kinematics against MuJoCo, hand-computed poses,
support switching."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cpgevo.cpg import gait
from cpgevo.model.robot import load_robot
from cpgevo.planar import walker2d


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def geom(robot):
    return walker2d.geometry(robot)


@pytest.fixture(scope="module")
def kin_jit(geom):
    return jax.jit(lambda q: walker2d.leg_kinematics(geom, q))


def _mujoco_pose(robot, q):
    """MuJoCo's kinematics with the trunk at the origin, upright."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[:7] = (0, 0, 0, 1, 0, 0, 0)
    d.qpos[robot.leg_qpos_adr] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    bodies = [
        m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]
        for n in gait.LEG_JOINT_NAMES
    ]
    joints = d.xpos[bodies].reshape(2, 6, 3)
    soles, rots = [], []
    for g in robot.foot_geoms:
        rot = d.geom_xmat[g].reshape(3, 3)
        soles.append(d.geom_xpos[g] + rot @ np.array([0, 0, -m.geom_size[g, 2]]))
        rots.append(rot)
    return joints, np.array(soles), np.array(rots), d.subtree_com[robot.root_body]


def test_kinematics_match_mujoco_for_random_angles(robot, kin_jit, rng):
    for _ in range(20):
        q = rng.uniform(robot.leg_range[:, 0], robot.leg_range[:, 1]).astype(np.float32)
        kin = kin_jit(q)
        joints, soles, rots, com = _mujoco_pose(robot, q)
        np.testing.assert_allclose(kin.joints, joints, atol=2e-6)
        np.testing.assert_allclose(kin.sole, soles, atol=2e-6)
        np.testing.assert_allclose(kin.sole_rot, rots, atol=2e-6)
        np.testing.assert_allclose(kin.com, com, atol=2e-6)


def test_straight_legs_by_hand(robot, geom):
    kin = walker2d.leg_kinematics(geom, np.zeros(12, np.float32))
    off = robot.leg_offsets
    leg = -off[0, :, 2].sum()  # hip to ankle, along -z
    for side, y in ((0, 1.0), (1, -1.0)):
        hip_y = off[side, 0, 1]
        expected = np.array([robot.sole_offset[side, 0], hip_y, 0.0])
        expected[1] += robot.sole_offset[side, 1]
        expected[2] = -(leg - robot.sole_offset[side, 2])
        np.testing.assert_allclose(kin.sole[side], expected, atol=1e-6)
        assert np.sign(hip_y) == y
    assert kin.sole[0, 2] == pytest.approx(-robot.standing_height, abs=1e-6)


def test_bent_knee_with_flat_foot_by_hand(robot, geom):
    theta = 0.5
    q = np.zeros(12, np.float32)
    q[3], q[4] = -theta, theta  # left knee bent, ankle keeps the foot flat
    kin = walker2d.leg_kinematics(geom, q)
    off = robot.leg_offsets[0]
    knee = off[:4].sum(axis=0)
    shank = -off[4, 2]
    ankle = knee + np.array([-shank * np.sin(theta), 0.0, -shank * np.cos(theta)])
    np.testing.assert_allclose(kin.joints[0, 3], knee, atol=1e-6)
    np.testing.assert_allclose(kin.joints[0, 4], ankle, atol=1e-6)
    np.testing.assert_allclose(kin.sole_rot[0], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(kin.sole[0], ankle + robot.sole_offset[0], atol=1e-6)


def _run(geom, qs):
    state = walker2d.init(geom, qs[0])
    obs = []
    for q in qs:
        state, o = walker2d.step(geom, state, jnp.asarray(q))
        obs.append(o)
    return state, jax.tree.map(lambda *x: np.stack(x), *obs)


def test_support_switch_puts_the_swing_foot_down(robot, geom):
    """Left stance; the legs open to +-phi while the right knee bends, then the
    right knee straightens until the right foot reaches the floor.

    With the thigh at +phi and the knee at kappa, the right leg reaches as low
    as the straight left leg at -phi when cos(phi + kappa) = cos(phi), i.e. at
    kappa = -2 phi: touch-down comes before the knee is straight.
    """
    phi = 0.15
    s = np.linspace(0.0, 1.0, 30)
    open_ = phi * np.minimum(1.0, 2.0 * s)
    knee = np.where(s < 0.5, -0.6 * np.sin(np.pi * s), -0.6 + 0.7 * (s - 0.5))
    qs = np.zeros((40, 12), np.float32)
    qs[:30, 2], qs[:30, 8], qs[:30, 9] = -open_, open_, knee
    qs[30:] = qs[29]
    for side in (0, 1):
        qs[:, 6 * side + 4] = -(qs[:, 6 * side + 2] + qs[:, 6 * side + 3])
    state, obs = _run(geom, qs)
    assert obs.support[0] == 0
    switches = np.nonzero(obs.switched)[0]
    assert len(switches) == 1
    k = switches[0]
    assert qs[k, 9] >= -2 * phi and qs[k - 1, 9] < -2 * phi
    assert obs.support[k] == 1 and np.all(obs.support[k:] == 1)
    thigh, shank = -robot.leg_offsets[0, 3, 2], -robot.leg_offsets[0, 4, 2]
    expected = (thigh * np.sin(phi) + shank * np.sin(phi + qs[k, 9])) + (
        thigh + shank
    ) * np.sin(phi)
    assert obs.step_length[k] == pytest.approx(expected, abs=1e-5)
    assert obs.anchor[k, 2] == 0.0
    assert 0 <= obs.penetration[k] < 2e-3
    # The trunk does not jump at the switch.
    assert abs(obs.trunk[k, 0] - obs.trunk[k - 1, 0]) < 2e-3
    # During the swing the right foot was in the air.
    assert np.all(obs.swing[1:k, 2] > 0.0) and obs.swing[:k, 2].max() > 0.009
    assert int(state.n_steps) == 1


def test_trunk_advances_over_the_stance_foot(geom):
    """With the stance leg sweeping backward, the trunk moves forward by L sin."""
    qs = np.zeros((20, 12), np.float32)
    qs[:, 2] = -np.linspace(0.0, 0.2, 20)  # left hip extends
    qs[:, 9] = -0.8  # right knee bent: right foot in the air
    qs[:, 4] = -qs[:, 2]
    qs[:, 10] = 0.8
    _, obs = _run(geom, qs)
    assert not obs.switched.any()
    assert np.all(obs.support == 0)
    assert np.all(np.diff(obs.trunk[:, 0]) > 0)
    assert np.all(obs.speed[1:] > 0)


def test_simulate_walk_of_the_walking_fixture(walking_genes):
    trace = walker2d.simulate_walk(walking_genes, 600)
    obs = trace.obs
    assert trace.joints.shape == (600, 2, 6, 3)
    distance = obs.trunk[-1, 0] - obs.trunk[100, 0]
    assert distance > 0.2  # walks forward
    steps = np.asarray(obs.switched)[100:]
    assert steps.sum() >= 6
    # Feet never end a step below the floor beyond one step's descent.
    assert float(np.asarray(trace.sole)[:, :, 2].min()) > -0.02


# --- the zero-moment point (cart-table model) ----------------------------------

G = walker2d.GRAVITY


def test_gravity_is_standard():
    assert G == pytest.approx(9.81)


def test_zmp_by_hand():
    com = jnp.array([0.1, -0.02, 0.25], jnp.float32)
    # At rest (no acceleration) the ZMP is the CoM's floor projection.
    np.testing.assert_allclose(walker2d.zmp(com, jnp.zeros(3)), [0.1, -0.02], atol=0)
    # p = c_xy - (c_z / g) c''_xy; the vertical acceleration is not in it.
    acc = jnp.array([1.0, -2.0, 5.0], jnp.float32)
    expected = [0.1 - 0.25 / G * 1.0, -0.02 + 0.25 / G * 2.0]
    np.testing.assert_allclose(walker2d.zmp(com, acc), expected, atol=1e-7)


def _filter_run(inputs, omega, start=None):
    f = walker2d.com_filter_init(inputs[0] if start is None else start)
    out = []
    for c in inputs:
        old = f
        f, a = walker2d.com_filter_step(f, jnp.asarray(c, jnp.float32), omega)
        # The acceleration returned is the filter's own, exactly.
        np.testing.assert_allclose(
            (f.vel - old.vel) / walker2d.DT, a, rtol=1e-4, atol=1e-5
        )
        out.append((np.asarray(f.pos), np.asarray(f.vel), np.asarray(a)))
    return [np.array(x) for x in zip(*out, strict=True)]


def test_com_filter_settles_on_a_constant_input():
    omega = walker2d.WalkSettings().omega
    assert omega == pytest.approx(2 * np.pi * walker2d.ZMP_FILTER_HZ)
    c = np.array([0.1, -0.05, 0.25], np.float32)
    pos, vel, acc = _filter_run([c] * 300, omega, start=np.zeros(3, np.float32))
    np.testing.assert_allclose(pos[-1], c, atol=1e-6)
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-5)
    np.testing.assert_allclose(acc[-1], 0.0, atol=1e-4)
    # Started on the input it stays there: no spurious acceleration.
    pos, vel, acc = _filter_run([c] * 20, omega)
    np.testing.assert_allclose(pos, np.broadcast_to(c, pos.shape), atol=0)
    assert np.all(acc == 0.0) and np.all(vel == 0.0)


def test_com_filter_step_is_critically_damped():
    """A step from rest: monotone, never beyond the step (no overshoot), and
    close to the continuous critically damped response 1 - (1 + w t) e^(-w t)."""
    omega = walker2d.WalkSettings().omega
    step = np.array([0.1, -0.05, 0.02], np.float32)
    pos, vel, _ = _filter_run([step] * 300, omega, start=np.zeros(3, np.float32))
    for axis in range(3):
        x = pos[:, axis] / step[axis]
        assert np.all(np.diff(x) >= 0), axis  # monotone
        assert x.max() <= 1.0 + 1e-6, axis  # no overshoot
    t = walker2d.DT * np.arange(1, 301)
    continuous = 1.0 - (1.0 + omega * t) * np.exp(-omega * t)
    np.testing.assert_allclose(pos[:, 0] / step[0], continuous, atol=0.05)
    # Half the frequency would be far off: the test sees omega.
    slow = 1.0 - (1.0 + 0.5 * omega * t) * np.exp(-0.5 * omega * t)
    assert np.abs(pos[:, 0] / step[0] - slow).max() > 0.2


def test_com_filter_follows_a_constant_acceleration():
    """A CoM accelerating at a constant a: the filtered acceleration converges
    to a, so the ZMP lies (c_z / g) a behind the filtered CoM."""
    omega = walker2d.WalkSettings().omega
    a = np.array([0.3, -0.2, 0.0])
    t = walker2d.DT * np.arange(1, 401)
    c = (0.5 * a[None, :] * t[:, None] ** 2 + [0, 0, 0.25]).astype(np.float32)
    pos, _, acc = _filter_run(c, omega, start=np.array([0, 0, 0.25], np.float32))
    np.testing.assert_allclose(acc[-1], a, atol=1e-3)
    p = walker2d.zmp(jnp.asarray(pos[-1]), jnp.asarray(acc[-1]))
    np.testing.assert_allclose(p, pos[-1, :2] - 0.25 / G * a[:2], atol=1e-5)


HALF = np.array([0.064, 0.036], np.float32)


def _outside(p, support, other, double):
    return float(
        walker2d.distance_outside_support(
            jnp.asarray(p, jnp.float32),
            jnp.asarray(support, jnp.float32),
            jnp.asarray(other, jnp.float32),
            jnp.asarray(double),
            HALF,
        )
    )


def test_distance_outside_support_by_hand():
    s, o = np.array([0.1, 0.05]), np.array([0.1, -0.07])
    for double in (False, True):
        assert _outside(s, s, o, double) == 0.0  # centre
        assert _outside(s + [0.06, -0.03], s, o, double) == 0.0  # inside
    # 0.1 m beyond the front edge, and 0.1 m beside the outer edge.
    assert _outside(s + [0.064 + 0.1, 0.0], s, o, False) == pytest.approx(0.1, abs=1e-6)
    assert _outside(s + [0.0, 0.036 + 0.1], s, o, True) == pytest.approx(0.1, abs=1e-6)
    # Beyond a corner: the Euclidean distance to it.
    corner = _outside(s + [-(0.064 + 0.03), 0.036 + 0.04], s, o, False)
    assert corner == pytest.approx(0.05, abs=1e-6)
    # Between the feet: inside the double-support hull, outside the sole.
    mid = (s + o) / 2
    assert _outside(mid, s, o, True) == 0.0
    assert _outside(mid, s, o, False) == pytest.approx(0.06 - 0.036, abs=1e-6)
    assert _outside(mid, o, s, False) == pytest.approx(0.06 - 0.036, abs=1e-6)


def test_distance_outside_a_slanted_hull_edge():
    """Feet apart in x and y: the hull has slanted edges, its distance is the
    distance to the edge, not to either sole."""
    a, b = np.array([0.0, 0.06]), np.array([0.1, -0.06])
    # Front-left corners (0.064, 0.096) and (0.164, -0.024): the slanted edge.
    e0, e1 = np.array([0.064, 0.096]), np.array([0.164, -0.024])
    edge = e1 - e0
    normal = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)  # outward
    assert normal[0] > 0 and normal[1] > 0
    p = (e0 + e1) / 2 + 0.01 * normal
    assert _outside(p, a, b, True) == pytest.approx(0.01, abs=1e-6)
    assert _outside(p, b, a, True) == pytest.approx(0.01, abs=1e-6)
    single = np.maximum(np.abs(p - a) - HALF, 0.0)
    assert _outside(p, a, b, False) == pytest.approx(np.hypot(*single), abs=1e-6)


def _hull_distance(p, a, b):
    """Distance from p to the convex hull of both rectangles (SciPy's hull)."""
    from scipy.spatial import ConvexHull

    signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
    corners = np.concatenate([a + signs * HALF, b + signs * HALF])
    hull = ConvexHull(corners)
    if np.all(hull.equations[:, :2] @ p + hull.equations[:, 2] <= 1e-12):
        return 0.0
    best = np.inf
    for i, j in hull.simplices:
        u, v = corners[i], corners[j]
        t = np.clip(np.dot(p - u, v - u) / np.dot(v - u, v - u), 0.0, 1.0)
        best = min(best, np.linalg.norm(p - (u + t * (v - u))))
    return best


def test_double_support_distance_against_scipys_hull():
    rng = np.random.default_rng(7)
    dist = jax.jit(
        jax.vmap(
            lambda p, a, b: walker2d.distance_outside_support(
                p, a, b, jnp.bool_(True), HALF
            )
        )
    )
    n = 300
    a = rng.uniform(-0.1, 0.1, (n, 2))
    b = a + rng.uniform(-0.25, 0.25, (n, 2))
    p = a + rng.uniform(0, 1, (n, 1)) * (b - a) + rng.uniform(-0.15, 0.15, (n, 2))
    got = np.asarray(dist(*(jnp.asarray(x, jnp.float32) for x in (p, a, b))))
    want = np.array([_hull_distance(*x) for x in zip(p, a, b, strict=True)])
    np.testing.assert_allclose(got, want, atol=2e-6)
    assert np.mean(want == 0) > 0.15 and np.mean(want > 0.03) > 0.15  # both kinds


def test_walk_trace_zmp_follows_from_its_com():
    """simulate_walk's zmp and zmp_outside, recomputed from its CoM with the
    filter written out here (semi-implicit Euler of the critically damped
    low-pass, started at rest on the start pose's CoM)."""
    from cpgevo.cpg import genome, oscillator

    settings = walker2d.WalkSettings()
    geom = walker2d.geometry()
    genes = genome.paper_genome()
    trace = walker2d.simulate_walk(genes, 300, settings=settings)
    _, mu = genome.decode(genes)
    start = walker2d.walk_start(geom, settings, mu)
    feet = walker2d.feet(geom, settings)
    q0 = gait.leg_targets(oscillator.output(start.osc.x), mu, settings.reading, feet)
    com0 = np.asarray(start.walker.trunk + walker2d.leg_kinematics(geom, q0).com)
    np.testing.assert_allclose(start.com_filter.pos, com0, atol=1e-7)
    w, dt = settings.omega, walker2d.DT
    pos, vel = com0.astype(np.float64), np.zeros(3)
    zmp = []
    for c in np.asarray(trace.obs.com, np.float64):
        acc = w * w * (c - pos) - 2 * w * vel
        vel = vel + dt * acc
        pos = pos + dt * vel
        zmp.append(pos[:2] - pos[2] / G * acc[:2])
    np.testing.assert_allclose(trace.zmp, np.array(zmp), atol=2e-5)
    obs = trace.obs
    double = np.asarray(obs.swing[:, 2]) <= settings.double_support_height
    assert double.any() and not double.all()
    want = [
        _outside(z, s, o, d)
        for z, s, o, d in zip(
            np.asarray(trace.zmp),
            obs.anchor[:, :2],
            obs.swing[:, :2],
            double,
            strict=True,
        )
    ]
    np.testing.assert_allclose(trace.zmp_outside, want, atol=1e-7)
    assert np.asarray(trace.zmp_outside).max() > 0  # the ZMP does leave the polygon
