"""Closed-loop 3-D walks (cpgevo.body.walk3d, beyond the paper): MuJoCo C stepped
a cycle at a time against one ``mujoco.rollout``, the closed loop without
gains against the open loop, MJX against C with feedback, the contact signal
and evolved gains in the evaluator."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo.body import feedback, fitness3d, humanoid, physics, walk3d
from cpgevo.cpg import gait, genome, oscillator
from cpgevo.cpg.controller import Controller
from cpgevo.model.robot import load_robot
from cpgevo.planar import fitness, walker2d

FIXTURE = Path(__file__).parent / "fixtures" / "walking_genome_3d.json"


@pytest.fixture(scope="module")
def genes3d():
    return np.asarray(json.loads(FIXTURE.read_text())["genes"], np.float32)


@pytest.fixture(scope="module")
def ec():
    return fitness3d.env_config(fitness.default_config())


def _starts(ec, b):
    env = walk3d.env(ec)
    ph = physics.PhysicsConfig(kind="mjx", starts=b, joint_noise=0.03, push=0.05)
    return fitness3d.starts(ph, 3, env.robot)


def _closed(impl, ec, genes, G, qpos, qvel, t):
    W, mu = genome.decode(jnp.asarray(genes))
    osc = oscillator.default_params()
    run = jax.jit(lambda *a: walk3d.closed_loop(impl, ec, *a, t, osc))
    return np.asarray(
        run(
            W,
            mu,
            jnp.asarray(G, jnp.float32),
            jnp.asarray(qpos, jnp.float32),
            jnp.asarray(qvel, jnp.float32),
        )  # fmt: skip
    )


def test_cycle_by_cycle_c_steps_are_one_rollout(ec, genes3d):
    """The closed loop's host steps (integration state in, out every 0.01 s)
    give mujoco.rollout's walk bit for bit: the warm start travels with the
    state. Its senses are the sensors of the same walk."""
    env, cp = walk3d.env(ec), walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 3)
    targets = np.asarray(
        Controller(reading=ec.reading, feet=env.feet).rollout_genes(
            jnp.asarray(genes3d[None]), 80
        )
    )
    targets = np.repeat(targets, 3, axis=0)
    ref = cp.run(qpos, qvel, targets)
    state, senses = cp.start(qpos, qvel)
    assert senses.shape == (3, walk3d.N_SENSE)
    obs = []
    for t in range(80):
        state, o, senses = cp.step(state, targets[:, t])
        obs.append(o)
    np.testing.assert_array_equal(np.stack(obs, axis=1), ref)
    # The senses after the last cycle: the sole bottoms are the feet's boxes
    # less their half height; the quaternion's tilt is the obs's uprightness.
    half = env.robot.foot_half_size[2]
    np.testing.assert_allclose(senses[:, 7], ref[:, -1, 10] - half, atol=1e-6)
    np.testing.assert_allclose(senses[:, 8], ref[:, -1, 13] - half, atol=1e-6)
    q = senses[:, :4]
    np.testing.assert_allclose(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), ref[:, -1, 4],
                               atol=1e-6)  # fmt: skip


def test_a_cycle_from_inside_jit_is_the_host_step(ec, genes3d):
    """The closed loop's cycle from inside jit (its inputs cross to the host
    as one uint32 array, its outputs come back as one) gives the host's
    steps bit for bit: the integration state, the observations and the
    senses; a walk held down is not stepped and gives back what it held."""
    env, cp = walk3d.env(ec), walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 3)
    targets = np.asarray(
        Controller(reading=ec.reading, feet=env.feet).rollout_genes(
            jnp.asarray(np.repeat(genes3d[None], 3, axis=0)), 30
        )
    )
    state, senses = cp.start(qpos, qvel)
    held_obs = np.full((3, walk3d.N_OBS), -0.0, np.float32)
    held_obs[2, 0] = np.float32(1e-40)  # a subnormal keeps its bits too
    held_senses = np.full((3, walk3d.N_SENSE), 7.5, np.float32)
    down = np.array([False, False, True])

    def run(bits, qs):
        def body(bits, q):
            bits, obs, sen = walk3d._c_step(
                cp, bits, q, held=(jnp.asarray(down), held_obs, held_senses)
            )
            return bits, (obs, sen)

        return jax.lax.scan(body, bits, jnp.swapaxes(qs, 0, 1))

    bits, (obs, sen) = jax.jit(run)(
        jnp.asarray(walk3d._as_bits(state)), jnp.asarray(targets)
    )
    ref_obs, ref_sen = [], []
    for t in range(30):
        state, o, s = cp.step(state, targets[:, t], skip=down)
        o[2], s[2] = held_obs[2], held_senses[2]
        ref_obs.append(o)
        ref_sen.append(s)
    np.testing.assert_array_equal(walk3d._from_bits(np.asarray(bits)), state)
    ref_obs, ref_sen = np.stack(ref_obs), np.stack(ref_sen)
    assert np.asarray(obs).view(np.uint32).tolist() == ref_obs.view(np.uint32).tolist()
    np.testing.assert_array_equal(np.asarray(sen), ref_sen)
    assert not np.array_equal(ref_obs[0, :2], ref_obs[-1, :2])  # they walked


def test_closed_loop_without_gains_is_the_open_loop(ec, genes3d):
    """G = 0: the same walk as the open loop's, to float32 rounding of the
    targets (the oscillator is vmapped per cycle there, lax.mapped here) and
    of the start (it crosses JAX in float32); 0.4 s, before such differences
    grow (chaos, docs/humanoid.md)."""
    env, cp = walk3d.env(ec), walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 2)
    genes = np.repeat(genes3d[None], 2, axis=0)
    closed = _closed("c", ec, genes, np.zeros((2, 12, 5)), qpos, qvel, 40)
    targets = Controller(reading=ec.reading, feet=env.feet).rollout_genes(
        jnp.asarray(genes), 40
    )
    opened = cp.run(qpos.astype(np.float32), qvel.astype(np.float32), targets)
    np.testing.assert_allclose(closed, opened, atol=2e-5)


def test_mjx_closed_loop_agrees_with_c(ec, genes3d):
    """With feedback on (roll and contact), MJX (float32) walks like MuJoCo
    C over 0.3 s: positions within 2 mm."""
    r = walk3d.env(ec).robot
    qpos, qvel = _starts(ec, 2)
    fb = feedback.parse("roll:hip_roll:1,contact:hip_pitch:0.5")
    G = np.broadcast_to(feedback.matrix(fb, r, ec.reading), (2, 12, 5))
    genes = np.repeat(genes3d[None], 2, axis=0)
    c = _closed("c", ec, genes, G, qpos, qvel, 30)
    j = _closed("jax", ec, genes, G, qpos, qvel, 30)
    np.testing.assert_allclose(j[..., :3], c[..., :3], atol=2e-3)
    np.testing.assert_allclose(j[..., 8:14], c[..., 8:14], atol=2e-3)  # soles, m
    np.testing.assert_allclose(j[..., walk3d.YAW], c[..., walk3d.YAW], atol=5e-3)


def test_feedback_gains_are_genes_of_the_evaluator(genes3d):
    """An evolved gain is a gene after the 53: at 0 the walk is the open
    loop's (fitness to 1e-3), at 2 it is another walk."""
    kw = dict(kind="mjx", impl="c", seconds=1.0, starts=2)
    plain = fitness3d.walk_metrics(genes3d, physics.PhysicsConfig(**kw))
    ph = physics.PhysicsConfig(
        **kw, feedback="roll:hip_roll:evolve,contact:hip_pitch:evolve"
    )
    assert ph.n_feedback_genes == 2
    genes = np.stack([np.r_[genes3d, 0.0, 0.0], np.r_[genes3d, 2.0, 0.0],
                      np.r_[genes3d, 0.0, 2.0]]).astype(np.float32)  # fmt: skip
    m = fitness3d.walk_metrics(genes, ph)
    assert m["fitness"][0] == pytest.approx(plain["fitness"][0], abs=1e-3)
    assert abs(m["fitness"][1] - m["fitness"][0]) > 1e-3
    assert abs(m["fitness"][2] - m["fitness"][0]) > 1e-3


# -- the contact signal ------------------------------------------------------------


def test_contact_signal():
    z = jnp.zeros(2)

    def s(soles):
        return np.asarray(feedback.signals(z, jnp.zeros(3), jnp.asarray(soles)))

    assert s([0.001, 0.03])[4] == 1.0  # only the left sole down
    assert s([0.03, 0.001])[4] == -1.0
    assert s([0.001, 0.002])[4] == 0.0 and s([0.03, 0.04])[4] == 0.0


def test_contact_extends_the_loaded_hip(walking_genes):
    """Left foot loaded (contact +1) held through the oscillator: the left
    sole moves back relative to the body (the stance hip extends), the right
    one forward (the swing hip flexes), in the legs' kinematics."""
    robot = load_robot()
    g = feedback.matrix(
        feedback.parse("contact:hip_pitch:1"), robot, gait.DEFAULT_READING
    )
    geom = walker2d.geometry(robot)
    W, mu = genome.decode(jnp.asarray(walking_genes))

    def soles_rel(contact):
        osc = oscillator.default_params()
        s = np.zeros(len(feedback.SIGNALS), np.float32)
        s[feedback.SIGNALS.index("contact")] = contact
        osc = osc.replace(tonic=osc.tonic + jnp.asarray(g) @ jnp.asarray(s))
        q = np.asarray(Controller(osc=osc).rollout(W, mu, 300))[100:].mean(axis=0)
        k = walker2d.leg_kinematics(geom, jnp.asarray(q))
        return np.asarray(k.sole[:, 0] - k.com[0])

    d = soles_rel(0.5) - soles_rel(0.0)
    assert d[0] < -1e-4 and d[1] > 1e-4


def test_one_fall_test_scores_walks(ec):
    """walk3d.first_fall (humanoid.fallen on NumPy walks): a tilt, a drop and
    a blown-up simulation each end a walk at their cycle; nothing is scored
    after it."""
    obs = np.zeros((4, 5, walk3d.N_OBS))
    obs[..., 0] = 0.01 * np.arange(5) + 0.5
    obs[..., 2], obs[..., 4] = 0.28, 1.0
    obs[1, 2, 4] = np.cos(ec.fall_tilt) - 1e-3  # leans too far in cycle 3
    obs[2, 3, 2] = ec.fall_height - 1e-3  # too low in cycle 4
    obs[3, 1, 7] = np.nan  # blown up in cycle 2
    obs[3, 3, 4] = 0.0  # a later tilt does not count
    qpos0 = np.zeros((4, 7))
    qpos0[:, 0] = 0.5
    r = walk3d.first_fall(obs, qpos0, ec)
    np.testing.assert_allclose(r["first_fall_s"], [0.05, 0.03, 0.04, 0.02])
    assert r["fell"].tolist() == [False, True, True, True]
    np.testing.assert_allclose(r["forward_m"], [0.04, 0.02, 0.03, 0.01])


# -- disturbances (walk3d.Disturbance, MuJoCo C) ------------------------------------


@pytest.fixture(scope="module")
def walk_targets(ec, genes3d):
    """The fixture gait's leg targets over 0.6 s, for two walks."""
    env = walk3d.env(ec)
    t = walk3d.servo_targets(env, genes3d[None], 60)
    return np.repeat(t, 2, axis=0).astype(np.float64)


def test_no_disturbance_is_todays_walk(ec, genes3d, walk_targets):
    """Disturbance() takes the undisturbed path: open and closed loop bit for
    bit; a latency of 0 and a push of 0 are no disturbance either."""
    cp = walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 2)
    ref = cp.walk(qpos, qvel, walk_targets)
    none = walk3d.Disturbance()
    np.testing.assert_array_equal(cp.walk(qpos, qvel, walk_targets, none), ref)
    np.testing.assert_array_equal(
        cp.walk(qpos, qvel, walk_targets, [none, none.replace(noise_seed=3)]), ref
    )
    genes = np.repeat(genes3d[None], 2, axis=0)
    fb = feedback.parse("roll:hip_roll:1")
    a = walk3d.c_first_fall(genes, 0.3, ec, 0.02, 5, fb=fb)
    b = walk3d.c_first_fall(genes, 0.3, ec, 0.02, 5, fb=fb, disturbances=none)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_push_changes_momentum_by_its_impulse(ec, walk_targets):
    """In the air (started 1 m up: only gravity, vertical, and internal
    forces) a 1.5 N*s side push changes the robot's horizontal momentum by
    1.5 N*s against an unpushed twin, in its direction, exactly once."""
    cp = walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 2)
    qpos, qvel = np.repeat(qpos[1:], 2, 0), np.repeat(qvel[1:], 2, 0)  # twins
    qpos[:, 2] += 1.0
    push = walk3d.Disturbance(push=1.5, push_angle=np.pi / 2, push_start=0.1)
    obs = cp.walk(qpos, qvel, walk_targets[:, :40], [walk3d.Disturbance(), push])
    mass = float(np.sum(cp.model.body_mass))
    dcom = obs[1, :, 5:7] - obs[0, :, 5:7]  # the CoM's offset from the twin's
    v = np.diff(dcom, axis=0) / walk3d.DT
    np.testing.assert_allclose(dcom[:9], 0.0, atol=1e-12)  # before the push
    np.testing.assert_allclose(v[25:] * mass, [[0.0, 1.5]] * len(v[25:]), atol=1e-3)


def test_model_variations_are_what_they_say(ec):
    cp = walk3d.c_physics(ec)
    m0, r = cp.model, cp.env.robot
    d = walk3d.Disturbance(mass_scale=1.1, com_offset=(0.01, 0, 0), friction=0.6,
                           stiffness_scale=0.8, force_scale=0.5,
                           slope=0.05)  # fmt: skip
    m = cp.model_for(d)
    b = r.root_body
    assert m is not m0 and cp.model_for(d) is m  # one copy per variation
    assert m.body_mass[b] == pytest.approx(1.1 * m0.body_mass[b])
    assert np.sum(m.body_mass) == pytest.approx(
        np.sum(m0.body_mass) + 0.1 * m0.body_mass[b]
    )
    np.testing.assert_allclose(m.body_ipos[b], m0.body_ipos[b] + [0.01, 0, 0])
    assert np.all(m.geom_friction[:, 0] == 0.6)
    np.testing.assert_allclose(
        m.actuator_gainprm[:, 0], 0.8 * m0.actuator_gainprm[:, 0]
    )
    np.testing.assert_allclose(m.actuator_biasprm[:, 1], -m.actuator_gainprm[:, 0])
    np.testing.assert_allclose(m.actuator_forcerange, 0.5 * m0.actuator_forcerange)
    np.testing.assert_allclose(
        m.opt.gravity, 9.81 * np.array([-np.sin(0.05), 0, -np.cos(0.05)])
    )
    assert m0.body_mass[b] == pytest.approx(cp.env.robot.mj_model.body_mass[b])
    assert cp.model_for(walk3d.Disturbance(push=1.0)) is m0


def test_mass_and_latency_change_the_walk(ec, walk_targets):
    """A heavier trunk walks differently; a latency of n cycles is the walk of
    the targets shifted by n (the standing targets first), exactly."""
    cp = walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 2)
    ref = cp.walk(qpos, qvel, walk_targets)
    heavy = cp.walk(qpos, qvel, walk_targets, walk3d.Disturbance(mass_scale=1.1))
    assert np.max(np.abs(heavy - ref)) > 1e-4
    r = cp.env.robot
    stand = r.stand_qpos[r.leg_qpos_adr]
    late = cp.walk(qpos, qvel, walk_targets, walk3d.Disturbance(latency=2))
    shifted = np.concatenate(
        [np.broadcast_to(stand, (2, 2, 12)), walk_targets[:, :-2]], axis=1
    )
    np.testing.assert_array_equal(late, cp.walk(qpos, qvel, shifted))


def test_closed_loop_disturbed_is_the_open_loop_disturbed(ec, genes3d):
    """G = 0 with a push, a mass change and a latency: the closed loop (its
    push set per physics step, its latency queue) walks as the open loop's
    rollout does (to float32 rounding, as without disturbance)."""
    env, cp = walk3d.env(ec), walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 2)
    qpos, qvel = qpos.astype(np.float32), qvel.astype(np.float32)
    genes = np.repeat(genes3d[None], 2, axis=0)
    d = (walk3d.Disturbance(push=0.5, push_angle=1.0, push_start=0.1, latency=1),
         walk3d.Disturbance(mass_scale=1.2, push=0.3, push_start=0.05))  # fmt: skip
    W, mu = genome.decode(jnp.asarray(genes))
    osc = oscillator.default_params()
    run = jax.jit(lambda *a: walk3d.closed_loop("c", ec, *a, 40, osc, d))
    closed = np.asarray(run(W, mu, jnp.zeros((2, 12, 5)), qpos, qvel))
    targets = Controller(reading=ec.reading, feet=env.feet).rollout_genes(
        jnp.asarray(genes), 40
    )
    opened = cp.run(qpos, qvel, np.asarray(targets), d)
    assert np.max(np.abs(opened - cp.run(qpos, qvel, np.asarray(targets)))) > 1e-3
    np.testing.assert_allclose(closed, opened, atol=2e-5)


def test_disturbed_c_steps_are_one_rollout(ec, walk_targets):
    """Stepped a cycle at a time, walks with a disturbance each (a push, a
    heavier trunk on a slope, none) walk the open loop's rollout bit for bit
    (one mujoco.batch call per cycle: a model per walk, the push set before
    each physics step of the pushed walk alone); the same batch then steps
    undisturbed walks as the plain rollout does."""
    cp = walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 3)
    targets = np.concatenate([walk_targets, walk_targets[:1]])[:, :30]
    dists = (walk3d.Disturbance(push=1.0, push_angle=2.0, push_start=0.05),
             walk3d.Disturbance(mass_scale=1.2, slope=0.05),
             walk3d.Disturbance())  # fmt: skip
    for d in (dists, None):
        ref = cp.run(qpos, qvel, targets, d)
        state, _ = cp.start(qpos, qvel)
        obs = []
        for t in range(targets.shape[1]):
            state, o, _ = cp.step(state, targets[:, t], d)
            obs.append(o)
        np.testing.assert_array_equal(np.stack(obs, axis=1), ref)


def test_bad_disturbances_are_config_errors():
    from cpgevo.errors import ConfigError

    for kw in (dict(push=-1.0), dict(mass_scale=0.0), dict(latency=1.5),
               dict(friction=-0.1), dict(slope=1.0),
               dict(push_duration=0.0)):  # fmt: skip
        with pytest.raises(ConfigError, match="disturbance"):
            walk3d.Disturbance(**kw)


def test_mjx_disturbed_walk_agrees_with_c(ec, walk_targets):
    """The same disturbances in MJX (batched model fields through vmap, the
    push in xfrc_applied per step, the latency on the targets) walk like
    MuJoCo C over 0.3 s: positions within 2 mm, while the disturbances move
    the robot by more than twice that."""
    env, cp = walk3d.env(ec), walk3d.c_physics(ec)
    qpos, qvel = _starts(ec, 2)
    qpos, qvel = qpos.astype(np.float32), qvel.astype(np.float32)
    t = walk_targets[:, :30].astype(np.float32)
    d = (walk3d.Disturbance(push=0.5, push_angle=np.pi / 2, push_start=0.05,
                            latency=1, slope=0.05),
         walk3d.Disturbance(push=0.4, push_start=0.1, mass_scale=1.1, friction=0.8,
                            stiffness_scale=0.9, force_scale=0.9))  # fmt: skip
    c = cp.run(qpos, qvel, t, d)
    assert np.max(np.abs(c[..., :3] - cp.run(qpos, qvel, t)[..., :3])) > 5e-3
    run = jax.jit(lambda q, v, x: walk3d.observe_mjx(env, q, v, x, d))
    j = np.asarray(run(jnp.asarray(qpos), jnp.asarray(qvel), jnp.asarray(t)))
    np.testing.assert_allclose(j[..., :3], c[..., :3], atol=2e-3)
    np.testing.assert_allclose(j[..., 8:14], c[..., 8:14], atol=2e-3)  # soles, m
    np.testing.assert_allclose(j[..., walk3d.YAW], c[..., walk3d.YAW], atol=5e-3)


def test_imu_noise_reaches_the_feedback_only(ec, genes3d):
    """IMU noise changes a closed-loop walk with gains; with G = 0 the walk is
    the undisturbed one, bit for bit (the noise enters through G alone)."""
    qpos, qvel = _starts(ec, 2)
    genes = np.repeat(genes3d[None], 2, axis=0)
    W, mu = genome.decode(jnp.asarray(genes))
    osc = oscillator.default_params()
    r = walk3d.env(ec).robot
    fb = feedback.parse("roll:hip_roll:1,pitch:hip_pitch:1")
    G = jnp.asarray(np.broadcast_to(feedback.matrix(fb, r, ec.reading), (2, 12, 5)))
    noisy = (walk3d.Disturbance(imu_noise=0.05, noise_seed=1),
             walk3d.Disturbance(imu_noise=0.05, noise_seed=2))  # fmt: skip
    q, v = jnp.asarray(qpos, jnp.float32), jnp.asarray(qvel, jnp.float32)

    def walk(G, d):
        f = jax.jit(lambda *a: walk3d.closed_loop("c", ec, *a, 30, osc, d))
        return np.asarray(f(W, mu, G, q, v))

    np.testing.assert_array_equal(walk(0 * G, noisy), walk(0 * G, None))
    assert np.max(np.abs(walk(G, noisy) - walk(G, None))) > 1e-5


def assert_same_scores(ec, full, cut):
    """``fitness3d.score_walk`` of every walk of ``full`` and ``cut`` (obs
    ``[B, T, 15]``): fitness and terms equal to the bit."""
    t = full.shape[1]
    ph = physics.PhysicsConfig(kind="3d", seconds=t * walk3d.DT, starts=len(full))
    fcfg, params = fitness.default_config(), fitness.default_params()
    robot = walk3d.env(ec).robot

    def score(obs):
        return jax.vmap(
            lambda o: fitness3d.score_walk(o, params, fcfg, ph, ec, robot)
        )(jnp.asarray(obs))

    for a, b in zip(score(full), score(cut), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_walks_that_stop_at_their_fall_score_as_the_full_walks(ec, genes3d):
    """``until_fall``: each walk stops once fallen (a chunk of cycles after
    its fall at most); up to its first fall it is the full walk bit for bit,
    after it the fall's cycle repeats, and the 3-D fitness of every walk is
    the same to the bit. Two walks walk on, two are pushed over (one with a
    model copy, heavier), so both code paths of the models are crossed."""
    cp = walk3d.c_physics(ec)
    env = walk3d.env(ec)
    t = 3 * walk3d.FALL_CHUNK + 40
    targets = np.repeat(walk3d.servo_targets(env, genes3d[None], t), 4, axis=0)
    qpos, qvel = _starts(ec, 4)
    shove = walk3d.Disturbance(push=6.0, push_angle=np.pi / 2, push_start=0.2)
    dists = [walk3d.Disturbance(), walk3d.Disturbance(push=0.3, push_start=0.5),
             shove, shove.replace(mass_scale=1.1)]  # fmt: skip
    full = cp.run(qpos, qvel, targets, dists)
    cut = cp.run(qpos, qvel, targets, dists, until_fall=True)
    fell = humanoid.fallen(full[..., 4], full[..., 2], np.isfinite(full).all(-1), ec)
    first = np.where(fell.any(1), fell.argmax(1), t)
    assert first[0] == first[1] == t and first[2] < t - walk3d.FALL_CHUNK
    assert first[3] < t - walk3d.FALL_CHUNK
    np.testing.assert_array_equal(cut[:2], full[:2])
    for i in (2, 3):
        f = first[i]
        np.testing.assert_array_equal(cut[i, : f + 1], full[i, : f + 1])
        stop = f + walk3d.FALL_CHUNK  # the chunk that saw the fall, at most
        assert np.all(cut[i, stop:] == cut[i, stop - 1]), "it walked on"
        assert not np.array_equal(cut[i], full[i])
    assert_same_scores(ec, full, cut)


@pytest.mark.parametrize("disturbed", [False, True])
def test_closed_loop_walks_that_stop_at_their_fall_score_the_same(
    ec, genes3d, disturbed
):
    """The closed loop with ``until_fall``: a walk the fall test sees down
    is no longer stepped and repeats its fall's observation; up to it every
    walk is the full walk bit for bit, and every score is the same. Three
    walks with a roll gain, two of them shoved over (one heavier: a model
    copy) when ``disturbed``, else by their start; the full loop walks on."""
    t = 90
    qpos, qvel = _starts(ec, 3)
    qpos, qvel = qpos.astype(np.float32), qvel.astype(np.float32)
    genes = np.repeat(genes3d[None], 3, axis=0)
    G = np.zeros((3, 12, 5), np.float32)
    G[:, 1, 0] = 0.3  # some feedback, so the loop is closed
    shove = walk3d.Disturbance(push=6.0, push_angle=np.pi / 2, push_start=0.2)
    if disturbed:
        d = (walk3d.Disturbance(), shove, shove.replace(mass_scale=1.1))
    else:
        d = None
        qvel = qvel.copy()
        qvel[1:, 1] = 3.0  # thrown sideways at the start
    W, mu = genome.decode(jnp.asarray(genes))
    osc = oscillator.default_params()
    walks = [
        np.asarray(
            jax.jit(
                lambda *a, u=u: walk3d.closed_loop("c", ec, *a, t, osc, d, until_fall=u)
            )(W, mu, jnp.asarray(G), qpos, qvel)
        )
        for u in (False, True)
    ]
    full, cut = walks
    fell = humanoid.fallen(full[..., 4], full[..., 2], np.isfinite(full).all(-1), ec)
    first = np.where(fell.any(1), fell.argmax(1), t)
    assert first[0] == t and first[1] < t - 10 and first[2] < t - 10
    np.testing.assert_array_equal(cut[0], full[0])
    for i in (1, 2):
        f = first[i]
        np.testing.assert_array_equal(cut[i, : f + 1], full[i, : f + 1])
        assert np.all(cut[i, f:] == cut[i, f]) and not np.array_equal(cut[i], full[i])
    assert_same_scores(ec, full, cut)


@pytest.mark.parametrize("closed", [False, True])
def test_host_walks_that_stop_at_their_fall_score_the_same(ec, genes3d, closed):
    """``c_first_fall(until_fall=True)`` (the check's and walk_check's
    walks, open loop and with feedback): the same first falls, distances and
    flags, two of the four walks shoved over."""
    shove = walk3d.Disturbance(push=6.0, push_angle=-np.pi / 2, push_start=0.3)
    dists = [walk3d.Disturbance(), shove, walk3d.Disturbance(), shove]
    genes = np.repeat(genes3d[None, : genome.N_GENES], 4, axis=0)
    fb = feedback.parse("roll:hip_roll:0.3") if closed else None
    a = walk3d.c_first_fall(genes, 1.5, ec, 0.02, 4, fb=fb, disturbances=dists)
    b = walk3d.c_first_fall(genes, 1.5, ec, 0.02, 4, fb=fb, disturbances=dists,
                            until_fall=True)  # fmt: skip
    assert a["fell"].tolist() == [False, True, False, True]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
