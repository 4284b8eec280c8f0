"""The steady-state genetic algorithm of Section III.C (Eq. 14), as pure functions.

One generation of the paper's SSGA takes the best individual and the worst
individual of the population, builds one child by *elitist crossover* and
*adaptive mutation* (Eq. 14) and lets the child replace the worst::

    x_worst,j = x_rand,j + alpha * N(0, 1) * (N_gen - t) / N_gen   if r_j < r
                x_best,j + beta  * N(0, 1) * (N_gen - t) / N_gen   otherwise

with one ``r ~ U(0, r_max)`` (``r_max = 0.5``) per child, one ``r_j ~ U(0, 1)``
per gene, ``t`` the current generation (0-based) and ``N_gen`` the run's total
number of generations, so the annealing factor stays in (0, 1]
(docs/decisions.md, reading note 6).
The child is clipped to the gene bounds.

The batched form makes ``k = n_children`` children per generation from the same
population, evaluates them as one batch and lets them replace the ``k`` worst:

- each child draws its own ``r``, its own random partner (uniform over the whole
  population, with replacement; the partner may be the best itself, as in the
  paper's ``k = 1`` form) and its own ``r_j`` and noise;
- the ``k`` individuals replaced are the ``k`` distinct worst ones
  (``lax.top_k``), chosen with the best individual masked out, so no slot is
  replaced twice and the best always survives (elitism: the best fitness never
  gets worse). ``k = 1`` is exactly the paper's form.

For ``k = 1`` the children of ``B`` coming generations can be made at once
(``propose``: each with its own generation's keys and annealing, crossed with
the current best) and kept in order while they are the sequential run's
(``still_exact``: the best unchanged, the partner's slot not overwritten since;
``accept`` does the generation's replacement), so a driver can walk them as
one batch and get the sequential run's states.

This module works on genes and fitness values, whatever computed them: it never
imports the fitness, the walker or the genome layout. The population axis is the
leading array axis everywhere and there are no host loops over individuals.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

# genes[k, G] -> (fitness[k], terms[k, n_terms]); lower fitness is better.
EvalFn = Callable[[jax.Array], tuple[jax.Array, jax.Array]]


@dataclasses.dataclass(frozen=True)
class SSGAConfig:
    """Static settings of the SSGA (Table III).

    Attributes:
        n_generations: ``N_gen`` of Eq. (14), the run's total number of
            generations; sets the annealing factor.
        n_children: children per generation ``k`` (1 is the paper's form).
        alpha: mutation scale for genes taken from the random partner.
        beta: mutation scale for genes taken from the best individual.
        r_max: upper bound of the per-child crossover threshold ``r``.
    """

    n_generations: int
    n_children: int = 1
    alpha: float = 0.01
    beta: float = 0.01
    r_max: float = 0.5


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SSGAState:
    """Population and search state.

    Attributes:
        genes: float32[N, G] the population.
        fitness: float32[N] fitness of each individual (minimised).
        terms: float32[N, n_terms] the fitness terms of each individual.
        generation: int32[] number of generations done (``t`` of Eq. 14).
        key: the PRNG key for the next generation.
    """

    genes: jax.Array
    fitness: jax.Array
    terms: jax.Array
    generation: jax.Array
    key: jax.Array

    def replace(self, **changes) -> SSGAState:
        return dataclasses.replace(self, **changes)


def _no_nan(fitness: jax.Array, genes: jax.Array) -> jax.Array:
    """A NaN fitness, or any fitness of a genome with a non-finite gene, is
    stored as +inf: such an individual is never the best while any other is
    selectable, even if every fitness ties at the evaluator's worst value."""
    fitness = jnp.asarray(fitness, jnp.float32)
    finite_genes = jnp.all(jnp.isfinite(genes), axis=-1)
    return jnp.where(jnp.isnan(fitness) | ~finite_genes, jnp.inf, fitness)


def init(
    key: jax.Array, genes: jax.Array, fitness: jax.Array, terms: jax.Array
) -> SSGAState:
    """The state of an evaluated initial population at generation 0.

    Args:
        key: PRNG key for the generations to come.
        genes: float32[N, G]; fitness: float32[N]; terms: float32[N, n_terms].
    """
    return SSGAState(
        genes=jnp.asarray(genes, jnp.float32),
        fitness=_no_nan(fitness, genes),
        terms=jnp.asarray(terms, jnp.float32),
        generation=jnp.zeros((), jnp.int32),
        key=key,
    )


def annealing(generation: jax.Array, n_generations: int) -> jax.Array:
    """The factor ``(N_gen - t) / N_gen`` of Eq. (14), clamped to [0, 1]."""
    t = jnp.asarray(generation, jnp.float32)
    return jnp.clip((n_generations - t) / n_generations, 0.0, 1.0)


def argbest(fitness: jax.Array) -> jax.Array:
    """Index of the lowest fitness, lowest index on ties (``jnp.argmin``).

    Written as a min and a masked min of indices: XLA's CPU argmin (a variadic
    reduce) costs about 4x more, which is most of the driver's per-generation
    time for N = 5000.
    """
    n = fitness.shape[0]
    lowest = jnp.min(fitness)
    return jnp.min(jnp.where(fitness == lowest, jnp.arange(n), n)).astype(jnp.int32)


def _argworst(fitness: jax.Array) -> jax.Array:
    n = fitness.shape[0]
    highest = jnp.max(fitness)
    return jnp.min(jnp.where(fitness == highest, jnp.arange(n), n)).astype(jnp.int32)


def select(
    key: jax.Array, fitness: jax.Array, n_children: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Parent selection and the slots to replace.

    Args:
        key: PRNG key for the random partners.
        fitness: float32[N], lower is better.
        n_children: ``k``, at most ``N - 1``.

    Returns:
        ``(best[], partners[k], worst[k])`` int32 indices: the best individual
        (lowest index among ties), one uniform random partner per child, and the
        ``k`` distinct worst individuals with the best excluded. A NaN fitness
        never reaches here: ``init`` and ``tell`` store it, and the fitness of a
        genome with a non-finite gene, as +inf (the worst).
    """
    n = fitness.shape[0]
    best = argbest(fitness)
    partners = jax.random.randint(key, (n_children,), 0, n, dtype=jnp.int32)
    # Masking the best keeps it alive even if the whole population ties;
    # top_k returns distinct indices (lowest first among ties, as max does).
    masked = fitness.at[best].set(-jnp.inf)
    if n_children == 1:
        worst = _argworst(masked)[None]
    else:
        worst = jax.lax.top_k(masked, n_children)[1]
    return best, partners, worst.astype(jnp.int32)


def crossover(
    key: jax.Array, best: jax.Array, partners: jax.Array, r_max: float
) -> tuple[jax.Array, jax.Array]:
    """Elitist crossover of Eq. (14) without the noise.

    Args:
        key: PRNG key.
        best: float32[G] genes of the best individual.
        partners: float32[k, G] genes of each child's random partner.
        r_max: upper bound of ``r``.

    Returns:
        ``(children[k, G], from_partner[k, G])``: gene ``j`` of child ``c``
        comes from its partner where ``r_j < r_c`` (``from_partner`` true), from
        the best otherwise.
    """
    key_r, key_rj = jax.random.split(key)
    k = partners.shape[0]
    r = jax.random.uniform(key_r, (k, 1), maxval=r_max)
    r_j = jax.random.uniform(key_rj, partners.shape)
    from_partner = r_j < r
    return jnp.where(from_partner, partners, best[None, :]), from_partner


def mutate(
    key: jax.Array,
    children: jax.Array,
    from_partner: jax.Array,
    alpha: float,
    beta: float,
    anneal: jax.Array,
) -> jax.Array:
    """Adaptive mutation of Eq. (14): add ``alpha`` (genes from the partner) or
    ``beta`` (genes from the best) times ``N(0, 1)`` times the annealing factor.

    Args: children and from_partner float32 / bool [k, G]; anneal a scalar.
    """
    scale = jnp.where(from_partner, alpha, beta) * anneal
    return children + scale * jax.random.normal(key, children.shape)


def clip(genes: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """Clip genes[..., G] to the bounds low[G], high[G]."""
    low = jnp.broadcast_to(low, genes.shape)
    high = jnp.broadcast_to(high, genes.shape)
    return jnp.clip(genes, low, high)


def ask(
    state: SSGAState, config: SSGAConfig, low: jax.Array, high: jax.Array
) -> tuple[jax.Array, jax.Array, SSGAState]:
    """The children of one generation.

    Returns:
        ``(children[k, G], worst[k], state)`` with the state's key advanced.
    """
    key, key_sel, key_cross, key_mut = jax.random.split(state.key, 4)
    best, partners, worst = select(key_sel, state.fitness, config.n_children)
    children = _breed(
        key_cross,
        key_mut,
        state.genes[best],
        state.genes[partners],
        state.generation,
        config,
        low,
        high,
    )
    return children, worst, state.replace(key=key)


def _breed(key_cross, key_mut, best, partners, generation, config, low, high):
    """Crossover, mutation (Eq. 14) and clipping of the children of one
    generation: best float32[G], partners float32[k, G] -> children[k, G]."""
    children, from_partner = crossover(key_cross, best, partners, config.r_max)
    anneal = annealing(generation, config.n_generations)
    children = mutate(
        key_mut, children, from_partner, config.alpha, config.beta, anneal
    )
    return clip(children, low, high)


def tell(
    state: SSGAState,
    children: jax.Array,
    fitness: jax.Array,
    terms: jax.Array,
    worst: jax.Array,
) -> SSGAState:
    """Replace the individuals at ``worst[k]`` with the evaluated children and
    count the generation."""
    fitness = _no_nan(fitness, children)
    return state.replace(
        genes=state.genes.at[worst].set(children),
        fitness=state.fitness.at[worst].set(fitness),
        terms=state.terms.at[worst].set(terms.astype(jnp.float32)),
        generation=state.generation + 1,
    )


def generation(
    state: SSGAState,
    evaluate: EvalFn,
    config: SSGAConfig,
    low: jax.Array,
    high: jax.Array,
) -> tuple[SSGAState, dict[str, jax.Array]]:
    """One generation: ask, evaluate the ``k`` children as one batch, tell.

    Returns:
        ``(state, metrics)``; metrics are the best and mean fitness after the
        generation, the terms of the best (float32 [] / [] / [n_terms]) and its
        index ``best_index``.
    """
    children, worst, state = ask(state, config, low, high)
    child_fitness, child_terms = evaluate(children)
    state = tell(state, children, child_fitness, child_terms, worst)
    return state, summary(state)


def summary(state: SSGAState) -> dict[str, jax.Array]:
    """Best fitness, mean fitness, the best individual's terms and index."""
    best = argbest(state.fitness)
    return {
        "best_index": best,
        "best": state.fitness[best],
        "mean": jnp.mean(state.fitness),
        "best_terms": state.terms[best],
    }


def diversity(genes: jax.Array) -> jax.Array:
    """Mean over genes of the population's standard deviation (genes[N, G])."""
    return jnp.mean(jnp.std(genes, axis=0))


def run(
    state: SSGAState,
    evaluate: EvalFn,
    config: SSGAConfig,
    low: jax.Array,
    high: jax.Array,
    n: int,
) -> tuple[SSGAState, dict[str, jax.Array]]:
    """``n`` generations in one ``lax.scan``; metrics stacked along a leading
    axis [n]. Not jitted here: the caller jits with ``evaluate``, ``config`` and
    ``n`` static."""

    def body(s, _):
        return generation(s, evaluate, config, low, high)

    return jax.lax.scan(body, state, None, length=n)


# --- speculative k = 1 generations -------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Proposal:
    """The children of ``B`` coming ``k = 1`` generations, made from one state.

    Attributes:
        children: float32[B, G] the child of generation ``t + i``, made with
            that generation's own random numbers and the state's best.
        partners: int32[B] the random partner's slot of each child.
        best: int32[] the best individual all ``B`` children were crossed with.
        keys: PRNG keys[B], the state's key after generation ``t + i``.
    """

    children: jax.Array
    partners: jax.Array
    best: jax.Array
    keys: jax.Array


def propose(
    state: SSGAState, config: SSGAConfig, low: jax.Array, high: jax.Array, width: int
) -> Proposal:
    """The children of generations ``t .. t + width - 1`` of a ``k = 1`` run,
    each exactly what ``ask`` would make at its generation provided that the
    best individual and the child's partner slot are still those of ``state``
    by then (:func:`still_exact`).

    The key chain is ``ask``'s: generation ``t + i`` splits the key left by
    generation ``t + i - 1`` into (next key, selection, crossover, mutation).
    """
    if config.n_children != 1:
        raise ValueError(f"propose is for k = 1 runs, got k = {config.n_children}")

    def next_key(key, _):
        key, key_sel, key_cross, key_mut = jax.random.split(key, 4)
        return key, (key, key_sel, key_cross, key_mut)

    _, (keys, keys_sel, keys_cross, keys_mut) = jax.lax.scan(
        next_key, state.key, None, length=width
    )
    n = state.fitness.shape[0]
    best = argbest(state.fitness)
    # select's draw of one partner, with each generation's own selection key.
    draw = functools.partial(jax.random.randint, shape=(1,), minval=0, maxval=n)
    partners = jax.vmap(lambda k: draw(k, dtype=jnp.int32))(keys_sel)
    generations = state.generation + jnp.arange(width, dtype=jnp.int32)

    def breed(key_cross, key_mut, partner, generation):
        return _breed(
            key_cross,
            key_mut,
            state.genes[best],
            state.genes[partner],
            generation,
            config,
            low,
            high,
        )[0]

    children = jax.vmap(breed)(keys_cross, keys_mut, partners, generations)
    return Proposal(children=children, partners=partners[:, 0], best=best, keys=keys)


def still_exact(
    state: SSGAState, proposal: Proposal, i: jax.Array, written: jax.Array
) -> jax.Array:
    """Whether child ``i`` of ``proposal`` is the one the sequential run makes
    from ``state``: the best is unchanged (the best's slot is never replaced)
    and no child accepted since the proposal overwrote the partner's slot
    (``written`` bool[N] marks those slots)."""
    return (argbest(state.fitness) == proposal.best) & ~written[proposal.partners[i]]


def accept(
    state: SSGAState,
    proposal: Proposal,
    i: jax.Array,
    fitness: jax.Array,
    terms: jax.Array,
) -> tuple[SSGAState, jax.Array]:
    """Generation ``t`` done with the evaluated child ``i`` of ``proposal``
    (``fitness[1]``, ``terms[1, n_terms]``), as ``generation`` would do it;
    only valid where :func:`still_exact` holds. Returns ``(state, worst[])``,
    the slot replaced."""
    masked = state.fitness.at[proposal.best].set(-jnp.inf)
    worst = _argworst(masked)[None].astype(jnp.int32)
    child = jax.lax.dynamic_slice_in_dim(proposal.children, i, 1)
    state = state.replace(key=proposal.keys[i])
    return tell(state, child, fitness, terms, worst), worst[0]
