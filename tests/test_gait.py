"""Eqs. (4)-(6): neuron outputs to joint targets, by hand; the joint readings;
the crossing rule (feet never cross) against the walker's own kinematics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cpgevo.cpg import gait, genome, oscillator
from cpgevo.errors import ConfigError
from cpgevo.model import robot
from cpgevo.planar import walker2d

ROLL_MAX = np.float32(gait.HIP_ROLL_LIMIT[1])  # the limit as float32 holds it


@pytest.fixture(scope="module")
def feet():
    return robot.foot_geometry(robot.load_robot())


def _pairs_y():
    """Outputs whose six pair differences (1-based pairs) are all different."""
    y = np.zeros(12, np.float32)
    y[0], y[1] = 0.3, 0.1  # neurons 1-2: +0.2
    y[2], y[3] = 0.0, 0.1  # neurons 3-4: -0.1
    y[4], y[5] = 0.1, 0.0  # neurons 5-6: +0.1
    y[6], y[7] = 0.05, 0.0  # neurons 7-8: +0.05
    y[8], y[9] = 0.2, 0.0  # neurons 9-10: +0.2
    y[10], y[11] = 0.0, 0.0  # neurons 11-12: 0
    return y


MU = np.array([2.0, 1.0, 0.5], np.float32)  # genes 51, 52, 53


def test_pairs_and_gains_by_hand():
    """The default reading (section3a): hip roll on neurons 1-2 / 5-6 with gene
    51, hip pitch on 3-4 / 7-8 with gene 52, knees on 9-10 / 11-12 with 53."""
    assert gait.DEFAULT_READING == "section3a"
    y = _pairs_y()
    theta = np.asarray(gait.oscillator_angles(y, MU))
    # l pitch 1.0 * -0.1, l roll 2.0 * 0.2, r pitch 1.0 * 0.05, r roll 2.0 * 0.1.
    np.testing.assert_allclose(theta, [-0.1, 0.4, 0.05, 0.2, 0.1, 0.0], rtol=1e-6)
    q = np.asarray(gait.leg_targets(y, MU))
    names = dict(zip(gait.LEG_JOINT_NAMES, q, strict=True))
    assert names["l_hip_pitch"] == pytest.approx(-0.1)
    assert names["l_hip_roll"] == pytest.approx(0.4)  # abduction
    assert names["l_knee"] == pytest.approx(-0.1)  # flexion is negative
    assert names["l_ankle_pitch"] == pytest.approx(-(-0.1 - 0.1))  # foot flat
    assert names["l_ankle_roll"] == pytest.approx(-0.4)
    assert names["r_hip_pitch"] == pytest.approx(0.05)
    assert names["r_hip_roll"] == pytest.approx(-0.2)  # mirrored: abduction
    assert names["r_ankle_roll"] == pytest.approx(0.2)
    assert names["r_knee"] == 0.0
    assert names["r_ankle_pitch"] == pytest.approx(-0.05)
    assert names["l_hip_yaw"] == 0.0 and names["r_hip_yaw"] == 0.0


# reading -> (theta in THETA_NAMES order for _pairs_y() and MU, gain_names)
BY_HAND = {
    # pitch 3-4 / 7-8 with G52 (1.0), roll 1-2 / 5-6 with G51 (2.0)
    "section3a": (
        [1.0 * -0.1, 2.0 * 0.2, 1.0 * 0.05, 2.0 * 0.1, 0.5 * 0.2, 0.0],
        ("hip_roll", "hip_pitch", "knee"),
    ),
    # pitch 3-4 / 7-8 with G51 (2.0), roll 1-2 / 5-6 with G52 (1.0)
    "section3a-g51": (
        [2.0 * -0.1, 1.0 * 0.2, 2.0 * 0.05, 1.0 * 0.1, 0.5 * 0.2, 0.0],
        ("hip_pitch", "hip_roll", "knee"),
    ),
    # the old layout: pitch 1-2 / 5-6 with G51 (2.0), roll 3-4 / 7-8 with G52
    "abstract": (
        [2.0 * 0.2, 1.0 * -0.1, 2.0 * 0.1, 1.0 * 0.05, 0.5 * 0.2, 0.0],
        ("hip_pitch", "hip_roll", "knee"),
    ),
}


@pytest.mark.parametrize("name", sorted(gait.READINGS))
def test_each_reading_by_hand(name):
    assert set(BY_HAND) == set(gait.READINGS)  # a new reading needs its case here
    expected, gain_names = BY_HAND[name]
    r = gait.reading(name)
    assert r.name == name and r.gain_names == gain_names
    assert (r.pitch_sign, r.roll_sign) == (1, 1)
    y = _pairs_y()
    theta = np.asarray(gait.oscillator_angles(y, MU, name))
    np.testing.assert_allclose(theta, expected, rtol=1e-6)
    # The Reading object itself reads the same as its name.
    np.testing.assert_array_equal(gait.oscillator_angles(y, MU, r), theta)
    # Joint targets put theta where THETA_NAMES says (right roll mirrored).
    q = np.asarray(gait.leg_targets(y, MU, name))
    idx = [gait.LEG_JOINT_NAMES.index(n) for n in gait.THETA_NAMES]
    np.testing.assert_allclose(
        q[idx], np.array(expected) * [1, 1, 1, -1, -1, -1], rtol=1e-6
    )


def test_reading_signs_flip_only_their_joints():
    flipped = gait.Reading("x", pitch_pair=1, pitch_gain=1, pitch_sign=-1, roll_sign=-1)
    y = _pairs_y()
    base = np.asarray(gait.oscillator_angles(y, MU, "section3a"))
    theta = np.asarray(gait.oscillator_angles(y, MU, flipped))
    np.testing.assert_allclose(theta, base * [-1, -1, -1, -1, 1, 1], rtol=1e-6)


def test_abstract_reading_is_the_old_layout():
    """The old reading (before the Reading type): pair n of neurons 2n+1, 2n+2
    drives joint n of (l pitch, l roll, r pitch, r roll, l knee, r knee) with
    gains (0, 1, 0, 1, 2, 2)."""
    rng = np.random.default_rng(1)
    y = rng.uniform(0, 1, (50, 12)).astype(np.float32)
    mu = rng.uniform(0.8, 3.0, (50, 3)).astype(np.float32)
    old = mu[:, [0, 1, 0, 1, 2, 2]] * (y[:, 0::2] - y[:, 1::2])
    np.testing.assert_allclose(
        gait.oscillator_angles(y, mu, "abstract"), old, rtol=1e-6, atol=1e-7
    )


@pytest.mark.parametrize(
    "name, hint", [("section3", "did you mean 'section3a'"), ("abstrac", "abstract")]
)
def test_unknown_reading_is_a_config_error_with_a_suggestion(name, hint):
    with pytest.raises(ConfigError, match=hint) as err:
        gait.reading(name)
    assert isinstance(err.value, ValueError) and "\n" not in str(err.value)
    with pytest.raises(ConfigError, match=hint):
        gait.leg_targets(np.zeros(12), np.ones(3), name)
    with pytest.raises(ConfigError, match="choose one of section3a"):
        gait.reading("nope")


def test_limits_are_applied():
    y = np.zeros(12, np.float32)
    y[2] = 5.0  # neuron 3: huge left hip pitch (default reading)
    y[1] = 5.0  # neuron 2: huge negative left roll
    y[9] = 5.0  # knee extension beyond straight
    q = np.asarray(gait.leg_targets(y, np.ones(3, np.float32)))
    assert q[2] == pytest.approx(np.pi / 2)
    assert q[1] == pytest.approx(-np.pi / 4)
    assert q[3] == 0.0  # the knee never hyperextends
    assert q[4] == pytest.approx(-np.pi / 2)


def test_mirror_symmetry_of_the_table_iv_gait():
    """Half a period apart the right leg mirrors the left: same pitch, roll negated."""
    W, mu = genome.decode(genome.paper_genome())
    y, _ = oscillator.simulate(W, oscillator.default_params(), 2000)
    q = np.asarray(gait.leg_targets(y, mu))
    period = oscillator.measure_period(np.asarray(gait.oscillator_angles(y, mu))[:, 0])
    half = int(round(period / 2))
    left, right = q[1000:1800], q[1000 + half : 1800 + half]
    mirror = np.array([-1, -1, 1, 1, 1, -1])  # yaw, roll, pitch, knee, ankle p, ankle r
    np.testing.assert_allclose(right[:, 6:], left[:, :6] * mirror, atol=0.03)


def test_batch_shapes():
    y = jax.random.uniform(jax.random.key(0), (5, 7, 12))
    mu = jax.random.uniform(jax.random.key(1), (5, 7, 3))
    q = gait.leg_targets(y, mu)
    assert q.shape == (5, 7, 12)
    np.testing.assert_allclose(q[2, 3], gait.leg_targets(y[2, 3], mu[2, 3]), rtol=1e-6)
    with pytest.raises(ValueError, match="y"):
        gait.leg_targets(np.zeros(11), np.zeros(3))


# --- feet never cross -----------------------------------------------------------


def _level_q(pitch, roll, knee):
    """``q[..., 12]`` from per-leg ``[..., 2]`` angles, soles level (Eqs. 5-6)."""
    legs = [
        jnp.stack(
            [
                jnp.zeros_like(pitch[..., s]),
                roll[..., s],
                pitch[..., s],
                knee[..., s],
                -(pitch[..., s] + knee[..., s]),
                -roll[..., s],
            ],
            axis=-1,
        )
        for s in (0, 1)
    ]
    return jnp.concatenate(legs, axis=-1)


def _fk_gap(geom, half_width, q):
    """The soles' lateral gap from the walker's forward kinematics, ``q[N, 12]``."""
    sole = jax.vmap(lambda q: walker2d.leg_kinematics(geom, q).sole)(q)
    return (sole[..., 0, 1] - half_width) - (sole[..., 1, 1] + half_width)


def test_standing_gap_of_our_robot(feet):
    rob = robot.load_robot()
    geom = walker2d.geometry(rob)
    gap = float(_fk_gap(geom, rob.foot_half_size[1], np.zeros((1, 12), np.float32))[0])
    assert gap == pytest.approx(0.024, abs=1e-6)
    assert gait.standing_gap(feet) == pytest.approx(gap, abs=1e-7)
    assert feet.min_gap == pytest.approx(robot.MIN_SOLE_GAP)


def test_sole_gap_against_the_walkers_kinematics(feet):
    """``sole_gap`` (closed form) against the forward kinematics of the chains."""
    rng = np.random.default_rng(3)
    rob = robot.load_robot()
    geom = walker2d.geometry(rob)
    n = 400
    pitch = rng.uniform(*gait.HIP_PITCH_LIMIT, (n, 2))
    roll = rng.uniform(*gait.HIP_ROLL_LIMIT, (n, 2))
    knee = rng.uniform(*gait.KNEE_LIMIT, (n, 2))
    q = _level_q(*(jnp.asarray(a, jnp.float32) for a in (pitch, roll, knee)))
    kin = jax.vmap(lambda q: walker2d.leg_kinematics(geom, q))(q)
    # The premise of the closed form: Eqs. (5)-(6) keep the soles level.
    np.testing.assert_allclose(
        kin.sole_rot, np.broadcast_to(np.eye(3), kin.sole_rot.shape), atol=2e-6
    )
    fk = np.asarray(_fk_gap(geom, rob.foot_half_size[1], q))
    gap = np.asarray(gait.sole_gap(feet, q))
    np.testing.assert_allclose(gap, fk, atol=1e-6)
    assert fk.min() < 0 < fk.max()  # the sample has crossing and open feet


def _straight_leg():
    """Hip roll joint to ankle roll joint of a straight leg (m), from the MJCF."""
    off = robot.load_robot().leg_offsets
    return float(-off[0, 2:, 2].sum())


def test_crossing_rule_by_hand(feet):
    """Both hips adducted by 0.2 rad, legs straight: the soles overlap; the rule
    opens both rolls alike until the gap is exactly min_gap."""
    y = np.zeros(12, np.float32)
    y[1], y[5] = 0.2, 0.2  # default reading: l roll -0.2, r theta -0.2 -> +0.2
    mu = np.ones(3, np.float32)
    q0 = np.asarray(gait.leg_targets(y, mu))
    np.testing.assert_allclose(q0[[1, 7]], [-0.2, 0.2], rtol=1e-6)
    leg = _straight_leg()
    standing = gait.standing_gap(feet)
    gap0 = standing + 2 * leg * np.sin(-0.2)
    assert float(gait.sole_gap(feet, q0)) == pytest.approx(gap0, abs=1e-6)
    assert gap0 < 0  # the soles overlap
    q = np.asarray(gait.leg_targets(y, mu, feet=feet))
    roll = np.arcsin((robot.MIN_SOLE_GAP - standing) / (2 * leg))
    np.testing.assert_allclose(q[[1, 7]], [roll, -roll], atol=1e-6)
    np.testing.assert_allclose(q[[5, 11]], [-roll, roll], atol=1e-6)  # ankles follow
    assert float(gait.sole_gap(feet, q)) == pytest.approx(robot.MIN_SOLE_GAP, abs=1e-6)
    # Only the hip and ankle rolls change.
    others = np.setdiff1d(np.arange(12), [1, 5, 7, 11])
    np.testing.assert_array_equal(q[others], q0[others])


def test_crossing_rule_puts_a_stuck_legs_share_on_the_other(feet):
    """A leg held horizontal (hip pitch pi/2, knee straight) cannot move its sole
    sideways by rolling: the other leg takes all of the opening."""
    y = np.zeros(12, np.float32)
    y[2] = 5.0  # neuron 3: left hip pitch clipped to pi/2, knee straight
    y[1] = 0.3  # left roll -0.3 (inward, but the horizontal leg does not move)
    y[5] = 0.3  # right roll joint +0.3: inward
    mu = np.ones(3, np.float32)
    q0 = np.asarray(gait.leg_targets(y, mu))
    assert q0[2] == pytest.approx(np.pi / 2) and q0[3] == 0.0
    leg = _straight_leg()
    standing = gait.standing_gap(feet)
    gap0 = float(gait.sole_gap(feet, q0))
    assert gap0 == pytest.approx(standing - leg * np.sin(0.3), abs=1e-6) and gap0 < 0
    q = np.asarray(gait.leg_targets(y, mu, feet=feet))
    assert q[1] == q0[1]  # the stuck leg keeps its roll
    right = np.arcsin((standing - robot.MIN_SOLE_GAP) / leg)
    assert q[7] == pytest.approx(right, abs=1e-6)
    assert float(gait.sole_gap(feet, q)) == pytest.approx(robot.MIN_SOLE_GAP, abs=1e-6)


_RULES = {}


def _rule(name, feet):
    if name not in _RULES:
        _RULES[name] = jax.jit(
            lambda y, mu: (
                gait.leg_targets(y, mu, name, feet),
                gait.leg_targets(y, mu, name),
            )
        )
    return _RULES[name]


BOUNDS = genome.GenomeBounds()
# A genome inside the bounds: 50 weight genes and 3 gains, each in its range.
genome_in_bounds = st.tuples(
    arrays(
        np.float32,
        (genome.N_WEIGHT_GENES,),
        elements=st.floats(BOUNDS.weight_min, BOUNDS.weight_max, width=32),
    ),
    arrays(
        np.float32,
        (genome.N_GAINS,),
        # float32 bounds (0.8 is not one): arrays() refuses an element that
        # rounds when stored.
        elements=st.floats(
            float(np.float32(BOUNDS.gain_min)),
            float(np.float32(BOUNDS.gain_max)),
            width=32,
        ),
    ),
).map(lambda wg: np.clip(np.concatenate(wg), BOUNDS.low(), BOUNDS.high()))
outputs = arrays(np.float32, (16, 12), elements=st.floats(0.0, 2.0, width=32))


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(sorted(gait.READINGS)), genes=genome_in_bounds, y=outputs)
def test_feet_never_cross(feet, name, genes, y):
    """For every reading, genome in the bounds and oscillator outputs: the
    soles keep min_gap apart, hip rolls stay in their limits, and targets that
    already keep the gap are left bit-identical."""
    assert np.all((genes >= BOUNDS.low()) & (genes <= BOUNDS.high()))
    _, mu = genome.decode(genes)
    mu = np.broadcast_to(np.asarray(mu), (len(y), 3))
    q, q_free = (np.asarray(a) for a in _rule(name, feet)(y, mu))
    gap = np.asarray(gait.sole_gap(feet, q))
    assert np.all(gap >= feet.min_gap - 1e-6), gap.min()
    # The walker's own kinematics agree that the soles are apart.
    rob = robot.load_robot()
    fk = np.asarray(_fk_gap(walker2d.geometry(rob), rob.foot_half_size[1], q))
    assert np.all(fk >= feet.min_gap - 2e-6), fk.min()
    rolls = q[:, [1, 7]]
    assert np.all(np.abs(rolls) <= ROLL_MAX), rolls
    np.testing.assert_array_equal(q[:, [5, 11]], -rolls)  # soles stay level
    free_gap = np.asarray(gait.sole_gap(feet, q_free))
    ok = free_gap >= feet.min_gap
    np.testing.assert_array_equal(q[ok], q_free[ok])
    # Only the rolls ever change.
    others = np.setdiff1d(np.arange(12), [1, 5, 7, 11])
    np.testing.assert_array_equal(q[:, others], q_free[:, others])


def test_feet_never_cross_on_many_random_inputs(feet):
    """The property on a large sample, which also shows the rule is exercised."""
    key_y, key_g = jax.random.split(jax.random.key(11))
    y = jax.random.uniform(key_y, (4000, 12), maxval=1.5)
    _, mu = genome.decode(genome.sample(key_g, 4000))
    for name in gait.READINGS:
        q, q_free = (np.asarray(a) for a in _rule(name, feet)(y, mu))
        free_gap = np.asarray(gait.sole_gap(feet, q_free))
        assert np.mean(free_gap < feet.min_gap) > 0.1, name  # often crossing
        assert np.all(np.asarray(gait.sole_gap(feet, q)) >= feet.min_gap - 1e-6)
        assert np.all(np.abs(q[:, [1, 7]]) <= ROLL_MAX)


def test_min_gap_outside_the_standing_gap_is_a_config_error(feet):
    with pytest.raises(ConfigError, match="foot_clearance"):
        gait.with_min_gap(feet, 0.03)  # more than the standing 24 mm
    with pytest.raises(ConfigError, match="foot_clearance"):
        robot.foot_geometry(robot.load_robot(), -0.001)
    assert gait.with_min_gap(feet, 0.0).min_gap == 0.0


def test_rollout_genes_rows_do_not_depend_on_the_batch():
    """Controller.rollout_genes walks the genomes in vmapped groups of
    ROLLOUT_WIDTH: a genome's targets are the same bits whatever batch it
    comes in (alone among fewer than the width, in a padded last group, in a
    full one), and fewer than the width go one at a time (lax.map)."""
    from cpgevo.cpg.controller import ROLLOUT_WIDTH, Controller

    legs = Controller()
    genes = genome.sample(jax.random.PRNGKey(7), 2 * ROLLOUT_WIDTH + 3)
    run = jax.jit(lambda g: legs.rollout_genes(g, 40))
    full = np.asarray(run(genes))
    assert full.shape == (len(genes), 40, 12)
    n = ROLLOUT_WIDTH + 1  # another batch, its last group padded
    np.testing.assert_array_equal(np.asarray(run(genes[:n])), full[:n])
    shifted = np.asarray(run(genes[3:]))  # every genome in another group slot
    np.testing.assert_array_equal(shifted, full[3:])
    few = genes[:3]
    one_at_a_time = jax.jit(
        lambda g: jax.lax.map(lambda x: legs.rollout(*legs.decode(x), 40), g)
    )
    np.testing.assert_array_equal(np.asarray(run(few)), np.asarray(one_at_a_time(few)))
