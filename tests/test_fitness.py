"""Eqs. (8)-(13): terms by hand, batched evaluation, invalid genomes, and
walking beats not walking."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cpgevo.cpg import gait, genome, oscillator
from cpgevo.errors import ConfigError
from cpgevo.planar import fitness, walker2d

SMALL = fitness.FitnessConfig(n_steps=60, warmup_steps=20)


@pytest.fixture(scope="module")
def robot_geom():
    return walker2d.geometry()


def _obs(**kw):
    base = dict(
        trunk=jnp.zeros(3), com=jnp.zeros(3), support=jnp.int32(0),
        anchor=jnp.zeros(3), swing=jnp.zeros(3), swing_ankle=jnp.zeros(3),
        speed=jnp.float32(0), switched=jnp.bool_(False),
        step_length=jnp.float32(0), penetration=jnp.float32(0),
    )  # fmt: skip
    base.update({k: jnp.asarray(v, jnp.float32) if k != "switched" else v
                 for k, v in kw.items()})  # fmt: skip
    return walker2d.WalkerObs(**base)


def test_terms_of_a_hand_made_trajectory():
    config = fitness.FitnessConfig(n_steps=4, warmup_steps=1, speed_filter_s=0.0)
    weights = (0.2, 0.3, 0.2, 0.2, 0.1, 0.7)  # all six different from 0
    params = fitness.default_params(
        weights=weights, desired_speed=0.1, desired_step_length=0.05
    )
    # t=0 warm-up (ignored), then 4 scored steps.
    seq = [
        _obs(speed=5.0, com=[9, 9, 0]),  # warm-up: must not count
        _obs(speed=0.0, com=[0.01, 0.02, 0.25], trunk=[0, 0, 0.26],
             swing=[0.03, 0, 0.02], swing_ankle=[0.02, 0, 0.05]),
        _obs(speed=0.2, com=[0.03, -0.01, 0.25], trunk=[0, 0, 0.26],
             swing=[0.05, 0, 0.05], swing_ankle=[0.04, 0, 0.08]),
        _obs(speed=0.1, com=[0.0, 0.0, 0.25], trunk=[0.05, 0, 0.26],
             swing=[0.01, 0, 0.03], swing_ankle=[0.0, 0, 0.06]),  # trunk ahead
        _obs(speed=0.3, com=[-0.02, 0.04, 0.25], switched=True, step_length=0.07,
             trunk=[0, 0, 0.26], swing=[0, 0, 0.0], swing_ankle=[0, 0, 0]),
    ]  # fmt: skip
    # ZMP distances outside the support polygon (m); the warm-up's must not count.
    zmp_outside = [9.0, 0.0, 0.01, 0.03, 0.0]
    acc = fitness.init_sums()
    for t, (obs, z) in enumerate(zip(seq, zmp_outside, strict=True)):
        acc = fitness.accumulate(acc, obs, jnp.float32(z), params, t >= 1, config)
    terms = np.asarray(fitness.terms_from(acc, params, config.n_steps))
    assert terms.shape == (6,) and fitness.TERM_NAMES[5] == "zmp_outside"
    # Eq. 8: mean |0.1 - v| over 0, 0.2, 0.1, 0.3 = (0.1 + 0.1 + 0 + 0.2) / 4.
    assert terms[0] == pytest.approx(0.1, abs=1e-6)
    # Eq. 9: one step of 0.07 against 0.05.
    assert terms[1] == pytest.approx(0.02, abs=1e-6)
    # Eq. 10: highest swing point while the trunk is behind the ankle: 0.05,
    # capped at 0.04 (the 0.03 at t=3 does not count: trunk ahead).
    assert terms[2] == pytest.approx(0.04, abs=1e-6)
    # Eqs. 11-12: mean |CoM - support| lateral and forward.
    assert terms[3] == pytest.approx((0.02 + 0.01 + 0.0 + 0.04) / 4, abs=1e-6)
    assert terms[4] == pytest.approx((0.01 + 0.03 + 0.0 + 0.02) / 4, abs=1e-6)
    # The ZMP term: the mean over the scored steps, (0 + 0.01 + 0.03 + 0) / 4.
    assert terms[5] == pytest.approx(0.01, abs=1e-7)
    f = float(fitness.combine(jnp.asarray(terms), params.weights))
    w = np.asarray(weights)
    assert f == pytest.approx(
        w[0] * terms[0] + w[1] * terms[1] - w[2] * terms[2] + w[3] * terms[3]
        + w[4] * terms[4] + w[5] * terms[5], abs=1e-7,
    )  # fmt: skip
    # The paper's weights leave the ZMP term out; the stable ones count it.
    paper = float(
        fitness.combine(jnp.asarray(terms), jnp.asarray(fitness.PAPER_WEIGHTS))
    )
    stable = float(
        fitness.combine(jnp.asarray(terms), jnp.asarray(fitness.STABLE_WEIGHTS))
    )
    assert stable - paper == pytest.approx(fitness.STABLE_WEIGHTS[5] * 0.01, abs=1e-7)


def test_weight_presets():
    assert fitness.PAPER_WEIGHTS == (0.2, 0.3, 0.2, 0.2, 0.1, 0.0)  # Table III + 0
    assert fitness.STABLE_WEIGHTS[:5] == fitness.PAPER_WEIGHTS[:5]
    assert fitness.STABLE_WEIGHTS[5] > 0
    np.testing.assert_array_equal(
        fitness.default_params().weights, np.float32(fitness.PAPER_WEIGHTS)
    )
    assert len(fitness.TERM_NAMES) == fitness.N_TERMS == 6


def test_zmp_term_of_standing_and_of_one_leg(robot_geom):
    """Standing still on both feet: the ZMP is the CoM, inside the two soles'
    hull: 0. On the left foot with the right one held up: the CoM at rest sits
    near the middle, outside the left sole by its distance to the sole's edge."""
    T = 600
    stand = fitness.score_trajectory(np.zeros((T, 12), np.float32))
    assert float(stand.terms[5]) == 0.0
    one_leg = np.zeros((T, 12), np.float32)
    one_leg[:, 9], one_leg[:, 10] = -0.6, 0.6  # right foot held up
    result = fitness.score_trajectory(one_leg)
    kin = walker2d.leg_kinematics(robot_geom, one_leg[0])
    com, left = np.asarray(kin.com), np.asarray(kin.sole[0])
    beyond = np.maximum(np.abs(com[:2] - left[:2]) - robot_geom.foot_half_size[:2], 0)
    expected = float(np.hypot(*beyond))
    assert expected > 0.005  # the CoM is well inside the feet's hull, not the sole
    assert float(result.terms[5]) == pytest.approx(expected, abs=1e-6)


def test_table_iv_walks_under_the_default_reading():
    """The paper's Table IV genome (Section V.B) walks forward on the walker
    under the default joint reading, and scores better than the same gains with
    no connections at all (every weight gene 0: no oscillation)."""
    assert fitness.default_config().reading == gait.DEFAULT_READING == "section3a"
    paper = genome.paper_genome()
    trace = walker2d.simulate_walk(paper, 600, settings=walker2d.WalkSettings())
    trunk = np.asarray(trace.obs.trunk)
    distance = trunk[-1, 0] - trunk[100, 0]  # 5 s after a 1 s warm-up
    assert distance > 0.1, distance  # measured: +0.21 m
    assert np.asarray(trace.obs.switched)[100:].sum() >= 4  # it takes steps
    no_connection = np.zeros(genome.N_GENES, np.float32)
    no_connection[genome.N_WEIGHT_GENES :] = genome.PAPER_GAINS
    W, _ = genome.decode(no_connection)
    assert not np.any(np.asarray(W))
    result = fitness.evaluate_population(np.stack([paper, no_connection]))
    f = np.asarray(result.fitness)
    assert f[0] < f[1], f  # measured: 0.0314 against 0.0475
    # Standing still: no step (full step-length error) and no ZMP excursion.
    terms = np.asarray(result.terms)
    assert terms[1, 1] == pytest.approx(0.05) and terms[1, 5] == 0.0
    # Walking: steps nearer d_l than none, speed nearer d_v than standing.
    assert terms[0, 1] < 0.05 and terms[0, 0] < terms[1, 0]


def test_the_reading_changes_the_walk():
    """FitnessConfig.reading reaches the walk: the Table IV genome read the old
    way is a different walk."""
    paper = genome.paper_genome()[None]
    base = fitness.default_config()
    new = fitness.evaluate_population(paper, base)
    old = fitness.evaluate_population(
        paper, dataclasses.replace(base, reading="abstract")
    )
    assert abs(float(new.fitness[0]) - float(old.fitness[0])) > 1e-3
    with pytest.raises(ConfigError, match="did you mean 'abstract'"):
        dataclasses.replace(base, reading="abstrct")


def test_no_step_means_full_step_error_and_no_height():
    result = fitness.score_trajectory(np.zeros((600, 12), np.float32))
    terms = np.asarray(result.terms)
    assert terms[1] == pytest.approx(0.05)  # d_l, no step taken
    assert terms[2] == 0.0
    assert terms[0] == pytest.approx(0.1, abs=1e-3)  # standing still: |d_v - 0|


def test_walking_beats_not_walking(walking_genes):
    walk = fitness.evaluate_population(walking_genes[None])
    T = 600
    stand = fitness.score_trajectory(np.zeros((T, 12), np.float32))
    one_leg = np.zeros((T, 12), np.float32)
    one_leg[:, 9], one_leg[:, 10] = -0.6, 0.6  # right foot held up
    t = np.arange(T) * 0.01
    march = np.zeros((T, 12), np.float32)  # knees alternate, hips still
    for side in (0, 1):
        knee = -0.5 * np.maximum(0.0, np.sin(2 * np.pi * t + side * np.pi))
        march[:, 6 * side + 3], march[:, 6 * side + 4] = knee, -knee
    # No oscillation at all: every weight gene <= 0.
    still = np.full(53, -1.0, np.float32)
    still[50:] = 1.5
    still_fit = fitness.evaluate_population(still[None]).fitness[0]
    f_walk = float(walk.fitness[0])
    others = {
        "standing": stand.fitness,
        "one leg": fitness.score_trajectory(one_leg).fitness,
        "marching in place": fitness.score_trajectory(march).fitness,
        "no oscillation": still_fit,
    }
    for name, f in others.items():
        assert f_walk < float(f), name
    # And the walker really walks: steps near d_l, speed error below standing's.
    assert walk.terms[0, 1] < 0.01 and walk.terms[0, 0] < stand.terms[0]


@pytest.fixture(scope="module")
def small_eval():
    return jax.jit(
        lambda g, p: fitness.evaluate(g, p, SMALL, oscillator.default_params())
    )


def test_batch_equals_loop_and_odd_sizes(small_eval):
    params = fitness.default_params()
    genes = genome.sample(jax.random.key(4), 7)
    batch = small_eval(genes, params)
    assert batch.fitness.shape == (7,) and batch.terms.shape == (7, 6)
    for i in range(7):
        one = small_eval(genes[i : i + 1], params)
        np.testing.assert_allclose(
            one.fitness[0], batch.fitness[i], rtol=1e-5, atol=1e-6
        )
        np.testing.assert_allclose(one.terms[0], batch.terms[i], rtol=1e-5, atol=1e-6)
    thirteen = small_eval(genome.sample(jax.random.key(5), 13), params)
    assert np.all(np.isfinite(thirteen.fitness))


def test_jit_equals_no_jit(small_eval):
    params = fitness.default_params()
    genes = genome.sample(jax.random.key(6), 3)
    eager = fitness.evaluate(genes, params, SMALL, oscillator.default_params())
    jitted = small_eval(genes, params)
    np.testing.assert_allclose(eager.fitness, jitted.fitness, rtol=1e-5, atol=1e-6)


def test_params_vmap_over_a_sweep(small_eval):
    genes = genome.sample(jax.random.key(7), 5)
    speeds = jnp.array([0.05, 0.1, 0.2])
    params = jax.vmap(lambda v: fitness.default_params().replace(desired_speed=v))(
        speeds
    )
    swept = jax.jit(
        jax.vmap(
            lambda p: fitness.evaluate(genes, p, SMALL, oscillator.default_params())
        )
    )(params)
    for i, v in enumerate([0.05, 0.1, 0.2]):
        one = small_eval(genes, fitness.default_params(desired_speed=v))
        np.testing.assert_allclose(swept.fitness[i], one.fitness, rtol=1e-5, atol=1e-6)


def test_non_finite_genomes_get_the_worst_fitness(small_eval):
    genes = np.array(genome.sample(jax.random.key(8), 4))
    genes[0, 3] = np.nan
    genes[1, 51] = np.inf
    genes[2, :] = 1e30  # huge, out of bounds
    r = small_eval(jnp.asarray(genes), fitness.default_params())
    f = np.asarray(r.fitness)
    assert not np.any(np.isnan(f)) and not np.any(np.isnan(np.asarray(r.terms)))
    assert f[0] == fitness.WORST_FITNESS and f[1] == fitness.WORST_FITNESS
    assert np.isfinite(f[2])
    assert f[3] < fitness.WORST_FITNESS


genome_in_bounds = arrays(
    np.float32, (4, 53),
    elements=st.floats(-3.5, 3.5, width=32, allow_nan=False, allow_infinity=False),
)  # fmt: skip


@settings(max_examples=25, deadline=None)
@given(genome_in_bounds)
def test_every_genome_in_bounds_has_a_finite_fitness(genes):
    genes = np.asarray(genome.clip(genes))  # gains into [0.8, 3.0]
    r = fitness.evaluate_population(genes, SMALL)
    assert np.all(np.isfinite(np.asarray(r.fitness)))
    assert np.all(np.asarray(r.fitness) < fitness.WORST_FITNESS)


def test_bad_input():
    with pytest.raises(ConfigError, match="genes"):
        fitness.evaluate_population(np.zeros((3, 52)))
    with pytest.raises(ConfigError, match="weights"):
        fitness.evaluate_population(
            np.zeros((1, 53)), params=fitness.default_params(weights=(1, 2, 3))
        )
    with pytest.raises(ConfigError, match="weights must have 6 entries"):
        fitness.default_params(weights=fitness.PAPER_WEIGHTS[:5])
    with pytest.raises(ConfigError, match="weights must have 6 entries"):
        fitness.default_params(weights=(*fitness.PAPER_WEIGHTS, 0.1))
    with pytest.raises(ConfigError, match="weights must be finite"):
        fitness.default_params(weights=(0.2, np.nan, 0.2, 0.2, 0.1, 0.0))
    with pytest.raises(ConfigError, match="n_steps"):
        fitness.FitnessConfig(n_steps=0)
    with pytest.raises(ConfigError, match="speed_filter_s"):
        dataclasses.replace(fitness.default_config(), speed_filter_s=-1.0)
