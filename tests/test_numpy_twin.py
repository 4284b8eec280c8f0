"""The numpy twin (benchmarks/numpy_twin.py) against ``fitness.evaluate_population``.

The twin is written from the equations in float64 without calling the JAX
code, so agreement to 1e-4 on the fitness and every term checks the whole
chain: decode, oscillator, the joint reading, the crossing rule, walker, the
ZMP filter and support polygon, fitness sums and Eq. (13) with its sixth term.

Random genomes: a few percent of them are rounding-sensitive. Their swing
foot's height is within ~1e-7 m of the floor (float32's resolution at these
lengths) when the support switch is tested, or their network amplifies
rounding, so float32 and float64 take a step at different control steps and
the terms differ by 1e-4..1e-2. Such genomes are recognised with the twin
alone (its float32 and float64 results differ by more than 1e-5) and left out
of the comparison; the test requires most of the sample to be compared.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_twin
from cpgevo.cpg import gait, genome
from cpgevo.model import robot
from cpgevo.planar import fitness, walker2d

CONFIG = fitness.FitnessConfig(n_steps=150, warmup_steps=50)
TOL = 1e-4


def _jax(genes, config=CONFIG):
    result = fitness.evaluate_population(np.asarray(genes, np.float32), config)
    return np.asarray(result.fitness), np.asarray(result.terms)


def _errors(a, b):
    """Per genome: the largest absolute difference over fitness and terms."""
    return np.maximum(np.abs(a[0] - b[0]), np.abs(a[1] - b[1]).max(axis=1))


def test_decode_matches_table_iv():
    W, mu = numpy_twin.decode(genome.paper_genome()[None])
    np.testing.assert_allclose(W[0], genome.paper_weights(), atol=1e-6)
    np.testing.assert_allclose(mu[0], genome.PAPER_GAINS, atol=1e-6)


def test_paper_and_walking_genomes_agree(walking_genes):
    genes = np.stack([genome.paper_genome(), walking_genes])
    twin = numpy_twin.evaluate(genes, CONFIG)
    ref = _jax(genes)
    np.testing.assert_allclose(twin[0], ref[0], atol=TOL, rtol=0)
    np.testing.assert_allclose(twin[1], ref[1], atol=TOL, rtol=0)
    # The walking genome takes steps, so every term is exercised.
    assert ref[1][1, 2] > 0.0


def _compare(genes, config):
    """Twin (float64) against JAX on ``genes``; returns the twin's diagnostics,
    the JAX terms and which genomes were compared (not rounding-sensitive)."""
    diag = {}
    twin64 = numpy_twin.evaluate(genes, config, diagnostics=diag)
    twin32 = numpy_twin.evaluate(genes, config, dtype=np.float32)
    conditioned = _errors(twin64, twin32) < 1e-5
    assert conditioned.sum() >= 0.75 * len(genes), "too many rounding-sensitive"
    ref = _jax(genes, config)
    err = _errors(twin64, ref)
    assert np.all(err[conditioned] < TOL), err
    return diag, ref[1], conditioned


@pytest.mark.parametrize("reading", sorted(gait.READINGS))
def test_random_genomes_agree(reading):
    config = dataclasses.replace(CONFIG, reading=reading)
    genes = np.asarray(genome.sample(jax.random.key(3), 12))
    diag, terms, compared = _compare(genes, config)
    # The comparison covers what is new: the crossing rule opened the hips,
    # walks were in double support, and the ZMP left the support polygon.
    assert np.sum(compared & (diag["crossing_steps"] > 0)) >= 6
    assert np.sum(compared & (diag["double_support_steps"] > 0)) >= 6
    assert np.sum(compared & (terms[:, 5] > 1e-3)) >= 6


def test_other_walk_settings_agree():
    """Clearance, ZMP filter and double-support height reach both sides alike."""
    config = dataclasses.replace(
        CONFIG, foot_clearance=0.015, zmp_filter_hz=4.0, double_support_height=0.01
    )
    genes = np.asarray(genome.sample(jax.random.key(9), 8))
    diag, terms, compared = _compare(genes, config)
    assert np.sum(compared & (diag["crossing_steps"] > 0)) >= 4
    # And the settings matter: the defaults give other terms.
    assert np.abs(_jax(genes)[1] - terms).max() > 1e-3


def test_readings_are_the_gait_modules():
    """The twin's own reading table covers gait.READINGS and reads alike."""
    assert set(numpy_twin.READINGS) == set(gait.READINGS)
    rng = np.random.default_rng(2)
    y = rng.uniform(0, 1.5, (300, 12))
    mu = rng.uniform(0.8, 3.0, (300, 3))
    for name in gait.READINGS:
        twin = numpy_twin.joint_angles(y, mu, name).reshape(-1, 12)
        ref = gait.leg_targets(jnp.asarray(y, jnp.float32), jnp.asarray(mu), name)
        np.testing.assert_allclose(twin, ref, atol=2e-6, err_msg=name)
    with pytest.raises(ValueError, match="nope"):
        numpy_twin.joint_angles(y, mu, "nope")


def test_crossing_rule_agrees_with_gait():
    """The twin's crossing rule (closed-form shares) against gait.leg_targets'
    (two passes of clipped moves), and each side's gap seen by the other."""
    legs = numpy_twin.Legs(walker2d.geometry())
    feet = robot.foot_geometry(robot.load_robot())
    assert legs.standing_gap == pytest.approx(gait.standing_gap(feet), abs=1e-7)
    rng = np.random.default_rng(4)
    y = rng.uniform(0, 1.5, (4000, 12)).astype(np.float32)
    mu = rng.uniform(0.8, 3.0, (4000, 3)).astype(np.float32)
    for name in gait.READINGS:
        q0 = numpy_twin.joint_angles(y.astype(np.float64), mu.astype(np.float64), name)
        twin, opened = legs.keep_apart(q0, float(feet.min_gap))
        assert 0.1 < opened.mean() < 0.9, name  # both cases are common
        ref = np.asarray(gait.leg_targets(y, mu, name, feet))
        # Each rule keeps the gap by the other one's measure.
        assert legs.sole_gap(ref.reshape(-1, 2, 6)).min() >= feet.min_gap - 2e-6
        assert np.asarray(gait.sole_gap(feet, twin.reshape(-1, 12))).min() >= (
            feet.min_gap - 1e-6
        )
        # The same angles, where a leg's roll moves its sole (a leg that hardly
        # moves sideways has an ill-conditioned roll, harmless to the walk).
        reach = np.abs(legs.reach(q0))
        well = np.repeat(np.all(reach > 0.01, axis=1), 12)
        np.testing.assert_allclose(
            twin.reshape(-1)[well], ref.reshape(-1)[well], atol=1e-5, err_msg=name
        )
        untouched = ~opened
        np.testing.assert_array_equal(twin[untouched], q0[untouched])


def test_support_distance_agrees_with_walker():
    """Exact candidates (twin) against the ternary search (walker2d)."""
    rng = np.random.default_rng(5)
    n = 2000
    a = rng.uniform(-0.1, 0.1, (n, 2))
    b = a + rng.uniform(-0.25, 0.25, (n, 2))
    b[:50, 0] = a[:50, 0]  # feet side by side
    b[50:60] = a[50:60]  # one point: the hull is one sole
    p = a + rng.uniform(0, 1, (n, 1)) * (b - a) + rng.uniform(-0.15, 0.15, (n, 2))
    half = np.asarray(walker2d.geometry().foot_half_size[:2])
    twin = numpy_twin.hull_distance(p, a, b, half.astype(np.float64))
    ref = jax.vmap(
        lambda p, a, b: walker2d.distance_outside_support(p, a, b, True, half)
    )(*(jnp.asarray(x, jnp.float32) for x in (p, a, b)))
    np.testing.assert_allclose(twin, ref, atol=2e-6)
    assert np.mean(twin == 0) > 0.15 and np.mean(twin > 0.03) > 0.15


def test_twin_rejects_bad_settings():
    genes = genome.paper_genome()[None]
    with pytest.raises(ValueError, match="foot_clearance"):
        numpy_twin.evaluate(genes, dataclasses.replace(CONFIG, foot_clearance=0.03))
    with pytest.raises(ValueError, match="weights"):
        numpy_twin.evaluate(
            genes, CONFIG, fitness.FitnessParams(np.ones(5), 0.1, 0.05, 0.04)
        )


def test_per_genome_matches_population(walking_genes):
    genes = np.stack([walking_genes, genome.paper_genome()])
    f, terms = numpy_twin.evaluate(genes, CONFIG)
    f1, terms1 = numpy_twin.evaluate_one(walking_genes, CONFIG)
    assert f1 == pytest.approx(f[0], abs=1e-12)
    np.testing.assert_allclose(terms1, terms[0], atol=1e-12)


def test_invalid_genome_is_worst(walking_genes):
    genes = np.stack([walking_genes, walking_genes])
    genes[1, 7] = np.nan
    f, terms = numpy_twin.evaluate(genes, CONFIG)
    assert f[1] == numpy_twin.WORST_FITNESS == fitness.WORST_FITNESS
    assert np.all(terms[1] == 0.0)
    assert f[0] < numpy_twin.WORST_FITNESS
