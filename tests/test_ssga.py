"""Tests of the SSGA operators (Eq. 14) against hand-computed cases."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cpgevo.evolve import ssga

G = 53
LOW = jnp.full((G,), -3.5, jnp.float32)
HIGH = jnp.full((G,), 3.5, jnp.float32)


def sphere(genes):
    """Stand-in fitness: squared distance to 1, terms = (sum, max, 0, 0, 0)."""
    d = (genes - 1.0) ** 2
    terms = jnp.stack([d.sum(-1), d.max(-1)] + [jnp.zeros(genes.shape[0])] * 3, axis=-1)
    return d.sum(-1), terms


def make_state(seed=0, n=16):
    key_pop, key = jax.random.split(jax.random.key(seed))
    genes = jax.random.uniform(key_pop, (n, G), minval=-3.5, maxval=3.5)
    fit, terms = sphere(genes)
    return ssga.init(key, genes, fit, terms)


def test_annealing_hand_values():
    assert float(ssga.annealing(0, 100)) == 1.0
    assert float(ssga.annealing(25, 100)) == pytest.approx(0.75)
    assert float(ssga.annealing(100, 100)) == 0.0
    assert float(ssga.annealing(150, 100)) == 0.0  # never negative


def test_select_hand_case():
    fitness = jnp.array([3.0, 1.0, 4.0, 1.0, 5.0])
    best, partners, worst = ssga.select(jax.random.key(0), fitness, 2)
    assert int(best) == 1  # lowest index among ties
    assert sorted(np.asarray(worst).tolist()) == [2, 4]
    assert partners.shape == (2,)
    assert np.all((np.asarray(partners) >= 0) & (np.asarray(partners) < 5))


def test_select_ties_never_replace_best():
    fitness = jnp.zeros(4)
    best, _, worst = ssga.select(jax.random.key(1), fitness, 3)
    assert int(best) == 0
    assert sorted(np.asarray(worst).tolist()) == [1, 2, 3]


def test_crossover_r_zero_copies_best():
    best = jnp.arange(G, dtype=jnp.float32)
    partners = -jnp.ones((3, G))
    children, from_partner = ssga.crossover(jax.random.key(0), best, partners, 0.0)
    assert not bool(from_partner.any())
    np.testing.assert_array_equal(children, jnp.broadcast_to(best, (3, G)))


def test_crossover_fraction_from_partner():
    # r ~ U(0, 0.5) and r_j ~ U(0, 1): P(r_j < r) = E[r] = 0.25.
    best = jnp.zeros(G)
    partners = jnp.ones((4000, G))
    children, from_partner = ssga.crossover(jax.random.key(2), best, partners, 0.5)
    np.testing.assert_array_equal(children, from_partner.astype(jnp.float32))
    assert float(from_partner.mean()) == pytest.approx(0.25, abs=0.01)
    # One r per child: the per-child fraction varies across children.
    assert float(from_partner.mean(axis=1).std()) > 0.1


def test_mutate_scales():
    children = jnp.zeros((2000, G))
    mask = jnp.zeros((2000, G), bool).at[:1000].set(True)
    out = ssga.mutate(jax.random.key(3), children, mask, 0.02, 0.01, 0.5)
    assert float(out[:1000].std()) == pytest.approx(0.01, rel=0.03)
    assert float(out[1000:].std()) == pytest.approx(0.005, rel=0.03)
    unchanged = ssga.mutate(jax.random.key(3), children, mask, 0.02, 0.01, 0.0)
    np.testing.assert_array_equal(unchanged, children)


def test_clip_to_bounds():
    genes = jnp.array([[-9.0] * G, [9.0] * G])
    out = ssga.clip(genes, LOW, HIGH)
    assert float(out.min()) == -3.5 and float(out.max()) == 3.5


@pytest.mark.parametrize("fraction", [0.0, 0.5, 0.9])
def test_eq14_mutation_shrinks_with_generations(fraction):
    # A population of identical genomes: a child differs from its parents only
    # by the noise, whose std is 0.01 * (N_gen - t) / N_gen.
    n_gen = 1000
    state = ssga.init(
        jax.random.key(4), jnp.zeros((64, G)), jnp.zeros(64), jnp.zeros((64, 5))
    )
    state = state.replace(generation=jnp.int32(int(fraction * n_gen)))
    config = ssga.SSGAConfig(n_generations=n_gen, n_children=63)
    children, _, _ = ssga.ask(state, config, LOW, HIGH)
    assert float(children.std()) == pytest.approx(0.01 * (1 - fraction), rel=0.05)


def test_tell_replaces_and_counts():
    state = make_state(n=5)
    children = jnp.full((2, G), 7.0)
    new = ssga.tell(
        state, children, jnp.array([0.5, 0.25]), jnp.ones((2, 5)), jnp.array([3, 1])
    )
    np.testing.assert_array_equal(new.genes[3], children[0])
    assert float(new.fitness[1]) == 0.25 and int(new.generation) == 1
    np.testing.assert_array_equal(new.genes[0], state.genes[0])


@pytest.mark.parametrize("k", [1, 4])
def test_elitism_and_progress(k):
    state = make_state(n=16)
    config = ssga.SSGAConfig(n_generations=200, n_children=k)
    run = jax.jit(ssga.run, static_argnums=(1, 2, 5))
    final, metrics = run(state, sphere, config, LOW, HIGH, 200)
    best = np.asarray(metrics["best"])
    assert np.all(np.diff(best) <= 0), "the best fitness got worse"
    assert best[-1] < float(state.fitness.min())
    assert int(final.generation) == 200
    assert metrics["best_terms"].shape == (200, 5)
    # The population stays consistent with its fitness.
    np.testing.assert_allclose(final.fitness, sphere(final.genes)[0], rtol=1e-6)
    assert float(final.genes.min()) >= -3.5 and float(final.genes.max()) <= 3.5


def test_same_seed_same_result_and_jit_matches_eager():
    config = ssga.SSGAConfig(n_generations=10, n_children=2)
    a, _ = ssga.run(make_state(seed=5), sphere, config, LOW, HIGH, 10)
    run = jax.jit(ssga.run, static_argnums=(1, 2, 5))
    b, _ = run(make_state(seed=5), sphere, config, LOW, HIGH, 10)
    c, _ = run(make_state(seed=6), sphere, config, LOW, HIGH, 10)
    np.testing.assert_array_equal(a.genes, b.genes)
    np.testing.assert_array_equal(
        jax.random.key_data(a.key), jax.random.key_data(b.key)
    )
    assert not np.array_equal(np.asarray(a.genes), np.asarray(c.genes))


def test_scan_split_equals_one_scan():
    # Two chunks of 5 equal one chunk of 10 (the basis of exact resume).
    config = ssga.SSGAConfig(n_generations=10)
    run = jax.jit(ssga.run, static_argnums=(1, 2, 5))
    whole, _ = run(make_state(), sphere, config, LOW, HIGH, 10)
    half, _ = run(make_state(), sphere, config, LOW, HIGH, 5)
    half, _ = run(half, sphere, config, LOW, HIGH, 5)
    np.testing.assert_array_equal(whole.genes, half.genes)
    np.testing.assert_array_equal(whole.fitness, half.fitness)


def test_diversity():
    assert float(ssga.diversity(jnp.ones((4, G)))) == 0.0
    genes = jnp.array([[0.0] * G, [2.0] * G])
    assert float(ssga.diversity(genes)) == pytest.approx(1.0)


def test_argbest_matches_argmin_with_ties():
    rng = np.random.default_rng(0)
    for _ in range(20):
        f = jnp.asarray(rng.integers(0, 4, size=50).astype(np.float32))
        assert int(ssga.argbest(f)) == int(jnp.argmin(f))
    assert int(ssga.argbest(jnp.array([jnp.inf, 2.0, jnp.inf]))) == 1


def test_nan_fitness_is_stored_as_worst():
    state = ssga.init(
        jax.random.key(0),
        jnp.zeros((3, G)),
        jnp.array([jnp.nan, 1.0, 2.0]),
        jnp.zeros((3, 5)),
    )
    assert float(state.fitness[0]) == np.inf
    _, _, worst = ssga.select(jax.random.key(1), state.fitness, 1)
    assert int(worst[0]) == 0
    new = ssga.tell(
        state, jnp.ones((1, G)), jnp.array([jnp.nan]), jnp.zeros((1, 5)), jnp.array([2])
    )
    assert float(new.fitness[2]) == np.inf


@settings(max_examples=30, deadline=None)
@given(
    # No subnormals: XLA on CPU flushes them to zero, so 6e-44 and 0.0 tie
    # there while Python orders them.
    fitness=st.lists(
        st.floats(-10, 10, allow_nan=False, allow_subnormal=False, width=32),
        min_size=2,
        max_size=12,
    ),
    data=st.data(),
)
def test_select_properties(fitness, data):
    f = jnp.asarray(fitness, jnp.float32)
    k = data.draw(st.integers(1, len(fitness) - 1))
    best, partners, worst = ssga.select(jax.random.key(0), f, k)
    worst = np.asarray(worst).tolist()
    assert int(best) == int(np.argmin(np.asarray(f)))
    assert len(set(worst)) == k and int(best) not in worst
    # Every individual left out is at least as good as every one replaced.
    kept = [i for i in range(len(fitness)) if i not in worst and i != int(best)]
    if kept:
        assert max(float(f[i]) for i in kept) <= min(float(f[i]) for i in worst)


def test_propose_makes_each_generations_ask_child():
    # With the population untouched, generation t + i's ask (its key and t)
    # makes child i of the proposal: the same keys, partner and bits.
    config = ssga.SSGAConfig(n_generations=50)
    state = make_state(n=16).replace(generation=jnp.int32(7))
    prop = jax.jit(ssga.propose, static_argnums=(1, 4))(state, config, LOW, HIGH, 6)
    ask = jax.jit(ssga.ask, static_argnums=(1,))  # both compiled, as in a run
    s = state
    for i in range(6):
        key_sel = jax.random.split(s.key, 4)[1]
        _, partners, _ = ssga.select(key_sel, s.fitness, 1)
        child, _, s = ask(s, config, LOW, HIGH)
        np.testing.assert_array_equal(prop.children[i], child[0])
        assert int(prop.partners[i]) == int(partners[0])
        np.testing.assert_array_equal(
            jax.random.key_data(prop.keys[i]), jax.random.key_data(s.key)
        )
        s = s.replace(generation=s.generation + 1)
    assert int(prop.best) == int(ssga.argbest(state.fitness))
    with pytest.raises(ValueError, match="k = 1"):
        ssga.propose(state, ssga.SSGAConfig(10, n_children=2), LOW, HIGH, 4)


def _leaves(state):
    key = jax.random.key_data(state.key)
    return [state.genes, state.fitness, state.terms, state.generation, key]


def test_accept_is_a_generation_and_still_exact_checks_its_inputs():
    config = ssga.SSGAConfig(n_generations=50)
    state = make_state(n=8)
    prop = ssga.propose(state, config, LOW, HIGH, 4)

    def poor(genes):  # never the new best, so only the masks below decide
        return jnp.full((genes.shape[0],), 1e9), sphere(genes)[1]

    fit, terms = poor(prop.children)
    none = jnp.zeros((8,), bool)
    assert bool(ssga.still_exact(state, prop, 0, none))
    after, slot = ssga.accept(state, prop, 0, fit[:1], terms[:1])
    ref = ssga.generation(state, poor, config, LOW, HIGH)[0]
    for a, b in zip(_leaves(after), _leaves(ref), strict=True):
        np.testing.assert_array_equal(a, b)
    assert bool(ssga.still_exact(after, prop, 1, none))
    hit = dataclasses.replace(prop, partners=prop.partners.at[1].set(slot))
    assert not bool(ssga.still_exact(after, hit, 1, none.at[slot].set(True)))
    moved = dataclasses.replace(prop, best=(prop.best + 1) % 8)
    assert not bool(ssga.still_exact(after, moved, 1, none))
