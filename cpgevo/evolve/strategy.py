"""Evolution strategies from evosax behind the SSGA's generation step (beyond
the paper, issue 21).

``[evolution] strategy`` names the search: ``"ssga"`` is the paper's SSGA
(Eq. 14, ``cpgevo.evolve.ssga``); the others are evosax's (>= 0.2 API:
``init(key, mean, params)``, ``ask(key, state, params)``,
``tell(key, population, fitness, state, params)``; evosax minimises):

==============  ===============================================================
``cma_es``      ``CMA_ES``: full covariance (Hansen's CMA-ES)
``sep_cma_es``  ``Sep_CMA_ES``: diagonal covariance
``snes``        ``SNES``: separable natural ES
``open_es``     ``Open_ES``: OpenAI-ES, antithetic, Adam on the mean
==============  ===============================================================

The search runs in normalised gene coordinates ``z = (genes - low) / (high -
low)``, so one step size ``sigma`` fits every gene whatever its bounds; the
``lambda = children`` candidates of a generation are clipped to ``[0, 1]``
(the points evosax is told are those evaluated) and mapped back to the bounds,
and the strategy's mean is kept in ``[0, 1]``.

:class:`ESState` has the fields the driver reads of an ``SSGAState``
(``genes``, ``fitness``, ``terms``, ``generation``, ``key``): an archive of
the ``N`` best individuals evaluated so far, best first, so best.json, the
snapshots, the metrics and ``cpgevo check`` read it as the SSGA's population.
Each generation merges the candidates into the archive and keeps the ``N``
lowest fitness values (a stable sort: on a tie the archive's member stays, then
the earlier candidate), so the best never gets worse. ``es`` holds the evosax
state as a flat dict of named arrays (``"mean"``, ``"C"``,
``"opt_state.0.mu"``, ...), which the driver checkpoints as ``es.<name>``.

This module imports nothing of cpgevo but ``ssga`` (its ``EvalFn``, ``clip``
and ``summary``); evosax (and with it flax) is imported only when a strategy
is built, so ``import cpgevo`` does not import it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.evolve import ssga

# config name -> evosax class (evosax.algorithms).
ALGORITHMS = {
    "cma_es": "CMA_ES",
    "sep_cma_es": "Sep_CMA_ES",
    "snes": "SNES",
    "open_es": "Open_ES",
}
# Open_ES's Adam step on the mean, as a multiple of its constant sigma: the
# ratio of estool's defaults (sigma 0.1, learning rate 0.01). On a 53-gene
# sphere (lambda 16, 200 generations, from 4.3) 0.05, 0.1 and 0.3 end at
# 0.20-0.28, the floor a constant sigma leaves, 1.0 at 0.70.
OPEN_ES_LR_PER_SIGMA = 0.1


@dataclasses.dataclass(frozen=True)
class ESConfig:
    """Static settings of an evosax strategy (hashable: a jit static).

    Attributes:
        name: a key of :data:`ALGORITHMS`.
        population_size: lambda, candidates per generation (``children``).
        sigma: the initial step size in normalised gene units (the search box
            is [0, 1] on every gene); Open_ES keeps it constant.
        origin: keep the initial mean as ``es["origin"]`` (checkpointed as
            ``es.origin``) for restarts that begin there (:func:`restart`).
    """

    name: str
    population_size: int
    sigma: float = 0.1
    origin: bool = False


def from_evolution(ev) -> ESConfig | None:
    """The strategy of an ``[evolution]`` section (``config.EvolutionConfig``:
    ``strategy``, ``children``, ``sigma``), None for the SSGA."""
    if ev.strategy == "ssga":
        return None
    origin = bool(ev.restart_below) and ev.restart_from == "start"
    return ESConfig(ev.strategy, ev.children, ev.sigma, origin)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ESState:
    """The archive and the strategy's state.

    Attributes:
        genes: float32[N, G] the N best individuals evaluated so far, best first.
        fitness: float32[N] their fitness (minimised; NaN stored as +inf).
        terms: float32[N, n_terms] their fitness terms.
        generation: int32[] generations done.
        key: the PRNG key for the next generation.
        es: the evosax state as ``{name: array}``, its leaves named by their
            path (``mean``, ``C``, ``opt_state.0.mu``; :func:`spec`).
    """

    genes: jax.Array
    fitness: jax.Array
    terms: jax.Array
    generation: jax.Array
    key: jax.Array
    es: dict[str, jax.Array]

    def replace(self, **changes) -> ESState:
        return dataclasses.replace(self, **changes)


def _evosax():
    """evosax broadcasts a mean[G] against a population[lambda, G]: allowed
    inside its calls where the tests make rank promotion an error."""
    return jax.numpy_rank_promotion("allow")


@functools.lru_cache(maxsize=32)
def _algorithm(config: ESConfig, n_genes: int):
    """The evosax strategy object (built once per config; its constructor runs
    jnp code, kept out of any trace so no tracer is cached)."""
    import optax
    from evosax import algorithms

    cls = getattr(algorithms, ALGORITHMS[config.name])
    kwargs: dict[str, Any] = {}
    if config.name == "open_es":
        # Its own defaults (std 1, SGD 1e-3) are for network weights.
        kwargs = {
            "std_schedule": optax.constant_schedule(config.sigma),
            "optimizer": optax.adam(OPEN_ES_LR_PER_SIGMA * config.sigma),
        }
    with jax.ensure_compile_time_eval(), _evosax():
        return cls(config.population_size, jnp.zeros((n_genes,), jnp.float32), **kwargs)


def _params(algo, config: ESConfig):
    """evosax's default params with the initial step size set to ``sigma``."""
    with _evosax():
        params = algo.default_params
    if hasattr(params, "std_init"):
        params = params.replace(std_init=jnp.asarray(config.sigma, jnp.float32))
    return params


def _name(path) -> str:
    parts = []
    for k in path:
        for attr in ("name", "key", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
    return ".".join(parts)


def _canonical(x):
    """float32 / int32, not weakly typed: the scan carry and the checkpoint
    see the same dtypes at every generation."""
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.floating):
        return jnp.asarray(x, jnp.float32)
    if jnp.issubdtype(x.dtype, jnp.integer):
        return jnp.asarray(x, jnp.int32)
    return jnp.asarray(x, x.dtype)


def _flat(es) -> dict[str, jax.Array]:
    leaves = jax.tree_util.tree_flatten_with_path(es)[0]
    return {_name(p): _canonical(v) for p, v in leaves}


@functools.lru_cache(maxsize=32)
def _template(config: ESConfig, n_genes: int):
    """``(names, treedef, shapes)`` of the evosax state: the leaves' names in
    flattening order, the structure to rebuild it, ``{name: ShapeDtypeStruct}``."""
    algo = _algorithm(config, n_genes)

    def build():
        mean = jnp.zeros((n_genes,), jnp.float32)
        with _evosax():
            return algo.init(jax.random.key(0), mean, _params(algo, config))

    shaped = jax.eval_shape(build)
    paths, treedef = jax.tree_util.tree_flatten_with_path(shaped)
    names = tuple(_name(p) for p, _ in paths)
    shapes = jax.eval_shape(lambda: _flat(build()))
    return names, treedef, shapes


def _unflat(es: dict[str, jax.Array], config: ESConfig, n_genes: int):
    names, treedef, _ = _template(config, n_genes)
    return jax.tree_util.tree_unflatten(treedef, [es[n] for n in names])


def spec(config: ESConfig, n_genes: int, lead=()) -> dict[str, list]:
    """``{"es.<name>": [shape, dtype.str]}`` of the checkpointed evosax state,
    with ``lead`` (``[S]`` in a sweep) before each shape (``runfolder.state_spec``)."""
    shapes = dict(_template(config, n_genes)[2])
    if config.origin:
        shapes["origin"] = jax.ShapeDtypeStruct((n_genes,), jnp.float32)
    return {
        f"es.{k}": [list(lead) + list(s.shape), np.dtype(s.dtype).str]
        for k, s in shapes.items()
    }


def _kept(old: dict[str, jax.Array], es) -> dict[str, jax.Array]:
    """The flat evosax state ``es`` with ``old``'s own entries (``origin``)."""
    flat = _flat(es)
    return {**{k: v for k, v in old.items() if k not in flat}, **flat}


def tree(state: ESState) -> dict[str, jax.Array]:
    """The evosax state's arrays named ``es.<name>`` (for a checkpoint)."""
    return {f"es.{k}": v for k, v in state.es.items()}


def es_from_tree(arrays: dict[str, Any]) -> dict[str, jax.Array]:
    """The ``es`` field of :class:`ESState` from a checkpoint's ``es.<name>``
    arrays (other keys are ignored); empty for an SSGA checkpoint."""
    return {k[3:]: jnp.asarray(v) for k, v in arrays.items() if k.startswith("es.")}


# --- the search ----------------------------------------------------------------


def _span(low, high) -> jax.Array:
    span = jnp.asarray(high, jnp.float32) - jnp.asarray(low, jnp.float32)
    return jnp.where(span > 0, span, 1.0)  # a fixed gene: z = 0


def _normalised(genes: jax.Array, low, high) -> jax.Array:
    """A genome in the search's coordinates, kept in ``[0, 1]``."""
    return jnp.clip((genes - low) / _span(low, high), 0.0, 1.0)


def _started(key, mean, config: ESConfig, n_genes: int) -> dict[str, jax.Array]:
    """The flat evosax state of a strategy begun at ``mean`` (normalised) with
    step size ``config.sigma``: :func:`init`'s and :func:`restart`'s."""
    algo = _algorithm(config, n_genes)
    with _evosax():
        return _flat(algo.init(key, mean, _params(algo, config)))


def _no_nan(fitness: jax.Array, genes: jax.Array) -> jax.Array:
    """NaN fitness, or that of a genome with a non-finite gene, as +inf (the
    SSGA's rule)."""
    fitness = jnp.asarray(fitness, jnp.float32)
    finite = jnp.all(jnp.isfinite(genes), axis=-1)
    return jnp.where(jnp.isnan(fitness) | ~finite, jnp.inf, fitness)


def _keep_best(genes, fitness, terms, n: int):
    """The ``n`` lowest fitness, best first; a stable sort, so on a tie the
    lower index (the archive before the candidates) stays."""
    order = jnp.argsort(fitness, stable=True)[:n]
    return genes[order], fitness[order], terms[order]


def init(
    key: jax.Array,
    genes: jax.Array,
    fitness: jax.Array,
    terms: jax.Array,
    config: ESConfig,
    low: jax.Array,
    high: jax.Array,
) -> ESState:
    """The state of an evaluated initial population at generation 0.

    The population is the archive (sorted best first); the strategy's mean
    starts at its best individual, its step size at ``config.sigma``
    (normalised units).

    Args:
        key: PRNG key for the generations to come.
        genes: float32[N, G]; fitness: float32[N]; terms: float32[N, n_terms].
        config: the strategy; low, high: float32[G] the gene bounds.
    """
    genes = jnp.asarray(genes, jnp.float32)
    n, n_genes = genes.shape
    fitness = _no_nan(fitness, genes)
    genes, fitness, terms = _keep_best(
        genes, fitness, jnp.asarray(terms, jnp.float32), n
    )
    key, key_init = jax.random.split(key)
    mean = _normalised(genes[0], low, high)
    flat = _started(key_init, mean, config, n_genes)
    if config.origin:
        flat["origin"] = _canonical(mean)
    return ESState(
        genes=genes,
        fitness=fitness,
        terms=terms,
        generation=jnp.zeros((), jnp.int32),
        key=key,
        es=flat,
    )


def ask(
    state: ESState, config: ESConfig, low: jax.Array, high: jax.Array
) -> tuple[jax.Array, jax.Array, ESState]:
    """The candidates of one generation.

    Returns:
        ``(genes[lambda, G], z[lambda, G], state)``: the candidates within the
        bounds, the same in normalised coordinates, the state with its key
        advanced and the strategy's ask done.
    """
    n_genes = state.genes.shape[1]
    key, key_ask = jax.random.split(state.key)
    algo = _algorithm(config, n_genes)
    es = _unflat(state.es, config, n_genes)
    with _evosax():
        z, es = algo.ask(key_ask, es, _params(algo, config))
    z = jnp.clip(z, 0.0, 1.0)
    genes = ssga.clip(low[None, :] + z * _span(low, high)[None, :], low, high)
    return genes, z, state.replace(key=key, es=_kept(state.es, es))


def tell(
    state: ESState,
    config: ESConfig,
    genes: jax.Array,
    z: jax.Array,
    fitness: jax.Array,
    terms: jax.Array,
) -> ESState:
    """Tell the strategy the candidates' fitness, merge them into the archive
    and count the generation."""
    n, n_genes = state.genes.shape
    fitness = _no_nan(fitness, genes)
    key, key_tell = jax.random.split(state.key)
    algo = _algorithm(config, n_genes)
    es = _unflat(state.es, config, n_genes)
    with _evosax():
        es, _ = algo.tell(key_tell, z, fitness, es, _params(algo, config))
    # A step of the mean (SNES, OpenAI-ES) can leave the box the candidates
    # are clipped to; outside it every candidate would be on the boundary.
    es = es.replace(mean=jnp.clip(es.mean, 0.0, 1.0))
    all_genes = jnp.concatenate([state.genes, genes])
    all_fitness = jnp.concatenate([state.fitness, fitness])
    all_terms = jnp.concatenate([state.terms, jnp.asarray(terms, jnp.float32)])
    genes, fitness, terms = _keep_best(all_genes, all_fitness, all_terms, n)
    return state.replace(
        genes=genes,
        fitness=fitness,
        terms=terms,
        generation=state.generation + 1,
        key=key,
        es=_kept(state.es, es),
    )


def restart(
    state: ESState, config: ESConfig, sigma: float, low: jax.Array, high: jax.Array
) -> ESState:
    """The strategy started afresh, as :func:`init` starts it, with step size
    ``sigma`` (normalised units): at the run's initial mean when the config
    keeps it (``config.origin``), else at the archive's best; the archive is
    kept, and the key advanced once (beyond the paper: ``[evolution]
    restart_below``, docs/evolution.md "Restarts")."""
    key, key_init = jax.random.split(state.key)
    if config.origin:
        mean = state.es["origin"]
    else:
        mean = _normalised(state.genes[0], low, high)
    fresh = dataclasses.replace(config, sigma=sigma)
    started = _started(key_init, mean, fresh, state.genes.shape[1])
    return state.replace(key=key, es={**state.es, **started})


def generation(
    state: ESState,
    evaluate: ssga.EvalFn,
    config: ESConfig,
    low: jax.Array,
    high: jax.Array,
) -> tuple[ESState, dict[str, jax.Array]]:
    """One generation: ask lambda candidates, evaluate them as one batch
    (``evaluate(genes[lambda, G]) -> (fitness[lambda], terms[lambda, T])``,
    the SSGA's ``EvalFn``), tell, merge into the archive.

    Returns:
        ``(state, metrics)``, the metrics those of ``ssga.summary`` over the
        archive: ``best_index``, ``best``, ``mean``, ``best_terms``.
    """
    genes, z, state = ask(state, config, low, high)
    fitness, terms = evaluate(genes)
    state = tell(state, config, genes, z, fitness, terms)
    return state, summary(state)


def summary(state: ESState) -> dict[str, jax.Array]:
    """``ssga.summary`` of the archive: the same keys and dtypes."""
    return ssga.summary(state)
