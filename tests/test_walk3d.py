"""Closed-loop 3-D walks (cpgevo.walk3d, beyond the paper): MuJoCo C stepped
a cycle at a time against one ``mujoco.rollout``, the closed loop without
gains against the open loop, MJX against C with feedback, the contact signal
and evolved gains in the evaluator."""

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo import (
    feedback,
    fitness,
    fitness3d,
    gait,
    genome,
    oscillator,
    physics,
    walk3d,
    walker2d,
)
from cpgevo.controller import Controller
from cpgevo.robot import load_robot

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
    np.testing.assert_allclose(j[..., 8:], c[..., 8:], atol=2e-3)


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
