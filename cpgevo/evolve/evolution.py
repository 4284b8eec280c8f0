"""The run driver: the SSGA (Eq. 14) wired to the fitness (Eqs. 8-13).

A run is a frozen :class:`~cpgevo.evolve.config.RunConfig` and a run folder
(``cpgevo.evolve.runfolder``: config.json, metrics.jsonl, status.json, the lock and
the checkpoints; ``cpgevo.evolve.artifacts``: best.json and the figures at the end).
``evolve``, ``run_sweep`` and ``resume`` check everything they can before
anything is written in one place, :func:`preflight`.

How it runs: the initial population (``genome.sample`` over the bounds) is
evaluated in one batch and checkpointed as generation 0. Then jitted chunks of
``run.chunk`` generations, each a ``lax.scan`` of the pure
``ssga.generation`` (with ``[evolution] strategy`` an evosax strategy's,
``strategy.generation``) with no host round trip inside; a generation past the end
is a no-op (``lax.cond``), so one compiled chunk serves every chunk. Between
chunks the loop calls its hooks: the run folder's metrics and, every
``run.checkpoint_every`` generations, a checkpoint of the whole state
(population, fitness, terms, generation, PRNG key data, the best genomes kept
for Fig. 6); then the progress bar and ``progress_fn(generation, metrics)``
(as brax's ``train(progress_fn=...)``).

Resume restores the newest good checkpoint, truncates ``metrics.jsonl`` to it
and continues with the same compiled chunk, so the result is bit-for-bit the
run never interrupted. SIGINT / SIGTERM finish the chunk, checkpoint and return
``status="interrupted"``; further signals while that checkpoint is written are
noted and ignored.

A sweep (``run_sweep``) is ``jax.vmap`` of the same chunk over S members that
differ in their :class:`~cpgevo.planar.fitness.FitnessParams` (and seeds): one process,
one stacked checkpoint in ``<sweep>/checkpoints``, one folder per member under
``<sweep>/runs/<name>/`` and a summary (``summary.json``, ``summary.md``,
``tradeoff.png``).

Devices (``run.devices``, docs/scaling.md): the initial population, the ``k``
children of a batched generation and the S members of a sweep are split over a
1-D mesh of devices (``cpgevo.evolve.sharding``, padded to a multiple of the device
count); the rest of the state is replicated. A ``k = 1`` run is one child per
generation: it runs on one device. The walks do not depend on the
device count; XLA:CPU rounds a few numbers of the replicated SSGA step and of
Eq. (13)'s sum differently in a partitioned program (docs/scaling.md).

Several processes (``jax.distributed``, one per host; ``cpgevo.evolve.multihost``):
every process runs the same driver and the same programs; process 0 alone
touches the run folder (lock, config, metrics, checkpoints, figures) and
shares what it read, the others hold no files. A file step that fails on
process 0, and a signal that reaches any process, stop all of them at the same
point.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cpgevo.body import physics
from cpgevo.cpg import genome
from cpgevo.cpg.oscillator import OscillatorParams
from cpgevo.errors import CheckpointError, ConfigError, CpgevoError
from cpgevo.evolve import (
    artifacts,
    checkpoint,
    config,
    halloffame,
    multihost,
    runfolder,
    sharding,
    ssga,
    strategy,
)
from cpgevo.evolve.memory import check_memory
from cpgevo.evolve.runfolder import CHECKPOINTS, CONFIG_FILE, METRICS_FILE, Member
from cpgevo.planar import fitness

# Exit codes of `cpgevo evolve / resume / sweep` (documented in docs/evolution.md).
EXIT_OK = 0
EXIT_USER_ERROR = 2
EXIT_SIGINT = 130
EXIT_SIGTERM = 143

# evaluate(genes[N, 53], fitness_params, fitness_config, oscillator_params)
#   -> (fitness[N], terms[N, len(cfg.term_names)]); cpgevo.planar.fitness.evaluate for
#   planar physics, cpgevo.body.fitness3d.evaluator for 3-D (default_evaluator).
Evaluator = Callable[
    [jax.Array, fitness.FitnessParams, fitness.FitnessConfig, OscillatorParams],
    tuple[jax.Array, jax.Array],
]

# progress_fn(generation, metrics): called on process 0 after the initial
# population (or the restored checkpoint) and after every chunk, with
# metrics {"best_fitness": float ([S] list in a sweep),
# "generations_per_s": float or None}.
ProgressFn = Callable[[int, dict[str, Any]], None]


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["ga", "snap_genes", "snap_fitness", "snap_terms",
                 "hof_genes", "hof_fitness", "hof_terms", "hof_n"],  # fmt: skip
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class RunState:
    """The whole state of a run (a pytree; batched [S, ...] in a sweep).

    Attributes:
        ga: the SSGA state (population, fitness, terms, generation, key), or
            with ``[evolution] strategy`` an evosax strategy's
            (``strategy.ESState``: the archive in those fields, plus ``es``).
        snap_genes: float32[3, 53] best genome at each snapshot generation.
        snap_fitness: float32[3] its fitness (WORST until reached).
        snap_terms: float32[3, 6] its terms.
        hof_genes, hof_fitness, hof_terms, hof_n: the hall of fame
            (``[physics] hall_of_fame = H``, ``cpgevo.evolve.halloffame``):
            float32[H, G] genomes, float32[H] and [H, T] their fitness and
            terms summed over int32[H] draws; H = 0 without it.
    """

    ga: ssga.SSGAState | strategy.ESState
    snap_genes: jax.Array
    snap_fitness: jax.Array
    snap_terms: jax.Array
    hof_genes: jax.Array
    hof_fitness: jax.Array
    hof_terms: jax.Array
    hof_n: jax.Array

    def replace(self, **changes) -> RunState:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What a finished or interrupted run reports."""

    run_dir: Path
    status: str  # "finished" | "interrupted" | "stopped"
    generation: int
    best_fitness: float | list[float]
    exit_code: int
    message: str


def snapshot_generations(n_generations: int) -> tuple[int, int, int]:
    """Generations whose best genome Fig. 6 shows: 1/3, 2/3 and the end (the
    paper's 10000, 20000, 30000 of 30000)."""
    g = n_generations
    return (max(1, g // 3), max(1, (2 * g) // 3), g)


def default_evaluator(cfg: config.RunConfig | None = None) -> Evaluator:
    """The run's evaluator: the planar walker's fitness, or with ``[physics]
    kind = "3d"`` the 3-D one (``fitness3d.evaluator``: its K starts drawn
    from the run's seed; a sweep's from its base config's seed)."""
    if cfg is not None and cfg.physics is not None and cfg.physics.three_d:
        from cpgevo.body import fitness3d

        return fitness3d.evaluator(cfg.physics, cfg.evolution.seed)
    return _fitness_evaluator


def _fitness_evaluator(genes, fparams, fitness_config, osc):
    result = fitness.evaluate(genes, fparams, fitness_config, osc)
    return result.fitness, result.terms


def fitness_params(fp: config.FitnessWeights):
    """The ``cpgevo.planar.fitness.FitnessParams`` pytree of a config's weights
    (``fp`` is a ``cpgevo.planar.fitness.FitnessWeights``: no field is dropped)."""
    return fp.to_params()


# --- the jitted pieces ---------------------------------------------------------


def _ga_config(cfg: config.RunConfig) -> ssga.SSGAConfig:
    ev = cfg.evolution
    return ssga.SSGAConfig(
        n_generations=ev.generations,
        n_children=ev.children,
        alpha=ev.alpha,
        beta=ev.beta,
        r_max=ev.r_max,
    )


def _search(cfg: config.RunConfig):
    """``(init, generation)`` of the run's search (``[evolution] strategy``):
    ``init(key, genes, fitness, terms) -> state`` and ``generation(state,
    evaluate) -> (state, metrics)``, the SSGA's or an evosax strategy's."""
    low, high = (jnp.asarray(b) for b in cfg.gene_bounds())
    es_cfg = strategy.from_evolution(cfg.evolution)
    if es_cfg is None:
        ga_cfg = _ga_config(cfg)
        return ssga.init, lambda ga, evaluate: ssga.generation(
            ga, evaluate, ga_cfg, low, high
        )
    return (
        lambda key, g, f, t: strategy.init(key, g, f, t, es_cfg, low, high),
        lambda ga, evaluate: strategy.generation(ga, evaluate, es_cfg, low, high),
    )


@functools.lru_cache(maxsize=16)
def _initial_fn(
    cfg: config.RunConfig, evaluator: Evaluator, batched: bool, seeded: bool = False
):
    """``init(key, fparams[, genes0]) -> RunState``, jitted: the population
    (sampled, or ``genes0[N, 53]`` when ``seeded``) evaluated as generation 0.
    A 3-D population is evaluated ``children`` genomes at a time (its walks'
    working set), the planar one in one batch."""
    n, worst = cfg.evolution.population, fitness.WORST_FITNESS
    mesh = _mesh(cfg)
    group = cfg.evolution.children if cfg.physics.three_d else n

    def evaluate_all(genes, fparams):
        return evaluator(genes, fparams, cfg.fitness, cfg.oscillator)

    if not batched:  # a sweep splits its runs instead (below)
        evaluate_all = _split(cfg)(evaluate_all, mesh)

    def evaluate(genes, fparams):
        return _grouped(lambda g: evaluate_all(g, fparams), genes, group)

    def init(key, fparams, genes0=None):
        key_pop, key_ga = jax.random.split(key)
        genes = genes0 if seeded else genome.sample_in(key_pop, n, *cfg.gene_bounds())
        fit, terms = evaluate(genes, fparams)
        fit = jnp.where(jnp.isfinite(fit), fit, worst).astype(jnp.float32)
        ga = _search(cfg)[0](key_ga, genes, fit, terms)
        h = cfg.hall_size
        return RunState(
            ga=ga,
            snap_genes=jnp.zeros((3, genes.shape[1]), jnp.float32),
            snap_fitness=jnp.full((3,), worst, jnp.float32),
            snap_terms=jnp.zeros((3, terms.shape[1]), jnp.float32),
            hof_genes=jnp.zeros((h, genes.shape[1]), jnp.float32),
            hof_fitness=jnp.zeros((h,), jnp.float32),
            hof_terms=jnp.zeros((h, terms.shape[1]), jnp.float32),
            hof_n=jnp.zeros((h,), jnp.int32),
        )

    # The state comes out replicated (whole on every device and process).
    out = sharding.replicated(mesh)
    if batched:
        init = _split(cfg)(
            jax.vmap(init), mesh, (0, 1, 2) if seeded else (0, 1)
        )
    if not seeded:
        return jax.jit(lambda key, fparams: init(key, fparams), out_shardings=out)
    return jax.jit(init, out_shardings=out)


def _chunk_mesh(cfg: config.RunConfig, batched: bool):
    """The devices a chunk runs on: one device for a k = 1 run (one child per
    generation cannot be split), else the run's mesh (:func:`_mesh`)."""
    if not batched and cfg.evolution.children == 1:
        return sharding.local_mesh()
    return _mesh(cfg)


def _host_walks(cfg: config.RunConfig) -> bool:
    """A 3-D run in MuJoCo C: its walks are host calls, so it runs on one
    device per process (``sharding.process_mesh``, whatever ``run.devices``
    says), each process walking its own rows (``sharding.local_batch``) on
    every core it may use (MuJoCo C's threads). Several devices of one
    process would only split the JAX scoring, and their host calls at once
    hang XLA:CPU (docs/scaling.md)."""
    ph = cfg.physics
    return ph is not None and ph.three_d and physics.resolve_impl(ph.impl) == "c"


def _split(cfg: config.RunConfig):
    """How a run's batches are split over its mesh: ``sharding.local_batch``
    for :func:`_host_walks`, else ``sharding.sharded_batch``."""
    return sharding.local_batch if _host_walks(cfg) else sharding.sharded_batch


def _mesh(cfg: config.RunConfig):
    """The mesh a run's batches are split over (``run.devices``; one device
    per process for :func:`_host_walks`)."""
    if _host_walks(cfg):
        return sharding.process_mesh()
    return sharding.make_mesh(cfg.run.devices)


def _speculative_width(cfg: config.RunConfig, batched: bool) -> int:
    """Children proposed per batch by the speculative k = 1 loop, or 0 for the
    generation-by-generation one: a sweep (vmapped), a batched k > 1 run, a
    strategy and a 3-D run keep that; a batch never spans more than one chunk."""
    ev = cfg.evolution
    three_d = cfg.physics is not None and cfg.physics.three_d
    sequential = batched or three_d or ev.strategy != "ssga" or ev.children != 1
    if sequential or not ev.speculative:
        return 0
    return min(ev.speculative_batch, cfg.run.chunk)


def _redraw_every(cfg: config.RunConfig) -> int:
    """R of a 3-D run's fresh draws (``physics.redraw_every``), 0 for none."""
    ph = cfg.physics
    return ph.redraw_every if ph is not None and ph.three_d else 0


def _last_draw(cfg: config.RunConfig) -> int:
    """The draw the hall of fame is walked on after the last generation: the
    one after the run's last block (no generation walked on it)."""
    return -(-cfg.evolution.generations // _redraw_every(cfg))


def _grouped(evaluate, genes, group: int):
    """``evaluate`` over ``genes[N, G]`` ``group`` rows at a time (the last
    group padded with the last genome): ``(fitness[N], terms[N, .])``."""
    n = genes.shape[0]
    if group >= n:
        return evaluate(genes)
    groups = -(-n // group)
    padded = jnp.concatenate(
        [genes, jnp.repeat(genes[-1:], groups * group - n, axis=0)]
    ).reshape(groups, group, -1)
    fit, terms = jax.lax.map(evaluate, padded)
    return fit.reshape(-1)[:n], terms.reshape(groups * group, -1)[:n]


def _chunk_plan(cfg: config.RunConfig, gen: int, stop: int) -> tuple[int, int, bool]:
    """``(stop, draw, fresh)`` of the chunk that starts at generation ``gen``:
    with fresh draws every R generations (``physics.redraw_every``) a chunk
    ends at the next multiple of R, walks draw ``gen // R``, and begins by
    walking the whole population again on it when ``gen`` starts a block
    (``fresh``). A resumed run plans the same chunks from its generation."""
    r = _redraw_every(cfg)
    if not r:
        r = _planar_restart_every(cfg)
        if not r:
            return stop, 0, False
        # A planar run's restart checks: at each multiple of restart_after.
        return min(stop, (gen // r + 1) * r), 0, gen > 0 and gen % r == 0
    return min(stop, (gen // r + 1) * r), gen // r, gen > 0 and gen % r == 0


def _planar_restart_every(cfg: config.RunConfig) -> int:
    """Generations between a planar run's restart checks (``[evolution]
    restart_after`` when ``restart_below`` is set), 0 for none; a 3-D run's
    restarts are the strategy's, at its blocks of fresh draws."""
    ev = cfg.evolution
    return 0 if cfg.physics.three_d or not ev.restart_below else ev.restart_after


def _stands_in_plane(fitness, terms, desired_speed, cfg: config.RunConfig):
    """Whether a planar run starts afresh at this check (``[evolution]
    restart_below`` r): its best individual (lowest ``fitness[..., N]``)
    barely walks, its mean |d_v - speed| (``terms[..., N, T]``) at least
    ``(1 - r) d_v``. numpy or jnp (jnp's result)."""
    err = jnp.asarray(terms)[..., cfg.term_names.index("speed_error")]
    best = jnp.argmin(jnp.asarray(fitness), axis=-1)
    err = jnp.take_along_axis(err, best[..., None], axis=-1)[..., 0]
    return err >= (1.0 - cfg.evolution.restart_below) * jnp.asarray(desired_speed)


def _stands(terms, desired_speed, counter, cfg: config.RunConfig):
    """Whether the strategy restarts at this block of fresh draws
    (``[evolution] restart_below``): the archive's best (row 0 of
    ``terms[..., N, T]``) does not walk (it is slower than ``restart_below``
    of d_v, or it falls from every start), and the strategy has run
    ``restart_after`` generations or more (its ``generation_counter``).
    numpy or jnp."""
    ev, names = cfg.evolution, cfg.term_names
    v = terms[..., 0, names.index("forward_speed")]
    falls = terms[..., 0, names.index("upright_fraction")] == 0
    slow = (v < ev.restart_below * desired_speed) | falls
    return slow & (counter >= ev.restart_after)


@functools.lru_cache(maxsize=16)
def _chunk_fn(cfg: config.RunConfig, evaluator: Evaluator, batched: bool):
    """``chunk(state, fparams, stop, draw, fresh, last) -> (state,
    metrics[chunk])``, jitted.

    Generations at or past ``stop`` are no-ops with ``valid`` false, so the same
    compiled chunk serves a final partial chunk and a resumed run. With fresh
    draws (``physics.redraw_every``, :func:`_chunk_plan`) every walk of the
    chunk is on draw ``draw``, and when ``fresh`` the population is first
    walked again on it (``children`` genomes at a time) and its fitness and
    terms replaced; with a hall of fame (``physics.hall_of_fame``) its members
    are walked on the new draw too and the block's best join it
    (``halloffame.update``), and when ``last`` (the chunk ends the run) the
    hall and the population are walked on one more draw (``_last_draw``)
    after the chunk's generations. A planar run with ``[evolution]
    restart_below`` starts afresh when ``fresh`` (a multiple of
    ``restart_after``) and its best barely walks (:func:`_stands_in_plane`):
    a new random population, walked and begun as generation 0's is, at the
    run's generation. With
    ``[evolution] speculative`` a k = 1 run (``_speculative_width``) makes and
    walks the children of the coming generations as one batch and keeps them
    while they are the sequential run's (``ssga.propose``): the same states
    and metrics, bit for bit where the fitness gives a genome the same bits in
    a batch as alone (docs/evolution.md, "Speculative k = 1").
    """
    ga_cfg, (init_search, search_step) = _ga_config(cfg), _search(cfg)
    three_d = cfg.physics.three_d
    low, high = (jnp.asarray(b) for b in cfg.gene_bounds())
    snaps = jnp.asarray(snapshot_generations(cfg.evolution.generations), jnp.int32)
    log_every, worst = cfg.run.log_every, fitness.WORST_FITNESS
    mesh = _chunk_mesh(cfg, batched)
    width, length = _speculative_width(cfg, batched), cfg.run.chunk
    redraw, hall = _redraw_every(cfg), cfg.hall_size
    es_cfg, ev = strategy.from_evolution(cfg.evolution), cfg.evolution
    restart_below, sigma = ev.restart_below, ev.restart_sigma

    def record(rs: RunState, ga: ssga.SSGAState, m: dict):
        """The generation just done: its snapshots and its metrics line."""
        best = m.pop("best_index")
        hit = ga.generation == snaps
        rs = rs.replace(
            ga=ga,
            snap_genes=jnp.where(hit[:, None], ga.genes[best][None, :], rs.snap_genes),
            snap_fitness=jnp.where(hit, ga.fitness[best], rs.snap_fitness),
            snap_terms=jnp.where(hit[:, None], ga.terms[best][None, :], rs.snap_terms),
        )
        m["diversity"] = jax.lax.cond(
            ga.generation % log_every == 0,
            ssga.diversity,
            lambda g: jnp.zeros((), jnp.float32),
            ga.genes,
        )
        m["generation"] = ga.generation
        m["valid"] = jnp.ones((), bool)
        return rs, m

    def chunk(rs: RunState, fparams, stop, draw, fresh, last):
        def on(draw):
            """The evaluator on ``draw`` (the run's one draw without redraws)."""

            def evaluate_k(genes, fparams, draw):
                drawn = {"draw": draw} if redraw else {}
                fit, terms = evaluator(genes, fparams, cfg.fitness, cfg.oscillator,
                                       **drawn)  # fmt: skip
                return jnp.where(jnp.isfinite(fit), fit, worst), terms

            # The k children are split over the devices; a sweep splits its runs.
            split = evaluate_k if batched else _split(cfg)(evaluate_k, mesh)
            return lambda genes: split(genes, fparams, draw)

        def walk_all(evaluate, rs):
            """The population and the hall of fame walked on one draw: the
            population's ``(fitness, terms)`` and the state with the hall
            updated."""
            k = cfg.evolution.children
            fit, terms = _grouped(evaluate, rs.ga.genes, k)
            if not hall:
                return fit, terms, rs
            hof = (rs.hof_genes, rs.hof_fitness, rs.hof_terms, rs.hof_n)
            slots = halloffame.placeholders(rs.hof_genes, rs.hof_n, rs.ga.genes)
            walked = _grouped(evaluate, slots, k)
            old = (rs.ga.fitness, rs.ga.terms)
            g, f, t, n = halloffame.update(hof, walked, rs.ga.genes, old, (fit, terms))
            return fit, terms, rs.replace(hof_genes=g, hof_fitness=f, hof_terms=t,
                                          hof_n=n)  # fmt: skip

        evaluate = on(draw)
        if restart_below and not three_d:  # a planar run starts afresh

            def afresh(rs):
                key_pop, key_ga = jax.random.split(rs.ga.key)
                n = rs.ga.fitness.shape[0]
                genes = genome.sample_in(key_pop, n, *cfg.gene_bounds())
                fit, terms = _grouped(evaluate, genes, n)
                ga = init_search(key_ga, genes, fit.astype(jnp.float32), terms)
                return rs.replace(ga=ga.replace(generation=rs.ga.generation))

            stands = _stands_in_plane(rs.ga.fitness, rs.ga.terms,
                                      fparams.desired_speed, cfg)  # fmt: skip
            rs = jax.lax.cond(fresh & stands, afresh, lambda rs: rs, rs)
        elif restart_below:  # a strategy's restart, decided on the last draw
            counter = rs.ga.es["generation_counter"]
            stands = _stands(rs.ga.terms, fparams.desired_speed, counter, cfg)

            def restarted(rs):
                return rs.replace(ga=strategy.restart(rs.ga, es_cfg, sigma, low, high))

            rs = jax.lax.cond(fresh & stands, restarted, lambda rs: rs, rs)
        if redraw:  # a new block: every genome walked again on its draw

            def again(rs):
                fit, terms, rs = walk_all(evaluate, rs)
                return rs.replace(ga=rs.ga.replace(fitness=fit, terms=terms))

            rs = jax.lax.cond(fresh, again, lambda rs: rs, rs)

        def step(rs):
            ga, m = search_step(rs.ga, evaluate)
            return record(rs, ga, m)

        shapes = jax.eval_shape(step, rs)[1]
        if width:
            return _speculative_chunk(
                rs, stop, evaluate, record, shapes, ga_cfg, low, high, width, length
            )

        def skip(rs):
            return rs, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        def body(rs, _):
            return jax.lax.cond(rs.ga.generation < stop, step, skip, rs)

        rs, lines = jax.lax.scan(body, rs, None, length=length)
        if hall:  # the end of the run: the hall on a draw no block used

            def closing(rs):
                return walk_all(on(jnp.int32(_last_draw(cfg))), rs)[2]

            rs = jax.lax.cond(last, closing, lambda rs: rs, rs)
        return rs, lines

    if batched:
        chunk = _split(cfg)(
            jax.vmap(chunk, in_axes=(0, 0, None, None, None, None)), mesh, (0, 1)
        )
    return jax.jit(chunk, out_shardings=sharding.replicated(mesh))


def _speculative_chunk(
    rs, stop, evaluate, record, shapes, ga_cfg, low, high, width, length
):
    """``length`` generations of a k = 1 run (those at or past ``stop`` no-ops,
    as in the scan) in batches: ``width`` children proposed from the state and
    walked together, then accepted in generation order while each is still
    the sequential run's child (``ssga.still_exact``); the first that is not
    ends the batch and the next batch starts at its generation. Returns
    ``(state, metrics[length])`` as the generation-by-generation scan does."""
    n = rs.ga.fitness.shape[0]
    lines = jax.tree.map(lambda s: jnp.zeros((length, *s.shape), s.dtype), shapes)

    def batch(carry):
        rs, lines, done = carry
        proposal = ssga.propose(rs.ga, ga_cfg, low, high, width)
        # The last batch of a chunk (or of the run) is cut short.
        room = jnp.minimum(jnp.minimum(length - done, stop - rs.ga.generation), width)
        fit, terms = evaluate(proposal.children)

        def more(c):
            _, _, i, _, exact = c
            return exact & (i < room)

        def take(c):
            rs, lines, i, written, _ = c
            ga, slot = ssga.accept(
                rs.ga,
                proposal,
                i,
                jax.lax.dynamic_slice_in_dim(fit, i, 1),
                jax.lax.dynamic_slice_in_dim(terms, i, 1),
            )
            rs, m = record(rs, ga, ssga.summary(ga))
            lines = jax.tree.map(lambda a, x: a.at[done + i].set(x), lines, m)
            written = written.at[slot].set(True)
            # Whether the next child is still the sequential run's.
            exact = ssga.still_exact(
                ga, proposal, jnp.minimum(i + 1, width - 1), written
            )
            return rs, lines, i + 1, written, exact

        start = (rs, lines, jnp.int32(0), jnp.zeros((n,), bool), jnp.bool_(True))
        rs, lines, taken, _, _ = jax.lax.while_loop(more, take, start)
        return rs, lines, done + taken

    def left(carry):
        rs, _, done = carry
        return (done < length) & (rs.ga.generation < stop)

    rs, lines, _ = jax.lax.while_loop(left, batch, (rs, lines, jnp.int32(0)))
    return rs, lines


# --- state <-> checkpoint ------------------------------------------------------


def state_to_tree(rs: RunState) -> dict[str, np.ndarray]:
    """Flat host arrays of a (possibly batched) RunState; the key as key data,
    an evosax strategy's state as ``es.<name>`` arrays."""
    ga, host = rs.ga, sharding.to_host
    es = strategy.tree(ga) if isinstance(ga, strategy.ESState) else {}
    return {
        "genes": host(ga.genes),
        "fitness": host(ga.fitness),
        "terms": host(ga.terms),
        "generation": host(ga.generation),
        "key_data": host(jax.random.key_data(ga.key)),
        "snap_genes": host(rs.snap_genes),
        "snap_fitness": host(rs.snap_fitness),
        "snap_terms": host(rs.snap_terms),
        **{k: host(v) for k, v in es.items()},
        **_hall_tree(rs),
    }


def _hall_tree(rs: RunState) -> dict[str, np.ndarray]:
    """The hall of fame's arrays, none without one (checkpoints of runs
    without a hall are as before)."""
    if rs.hof_n.shape[-1] == 0:
        return {}
    return {name: sharding.to_host(getattr(rs, name)) for name in HALL_FIELDS}


# The hall of fame's fields of a RunState and a checkpoint.
HALL_FIELDS = ("hof_genes", "hof_fitness", "hof_terms", "hof_n")


def tree_to_state(tree: dict[str, np.ndarray]) -> RunState:
    """The RunState of ``state_to_tree``'s arrays: a ``strategy.ESState``
    where there are ``es.<name>`` arrays, else an ``ssga.SSGAState``."""
    key_data = jnp.asarray(tree["key_data"])
    key = jax.random.wrap_key_data(key_data)
    fields = dict(
        genes=jnp.asarray(tree["genes"]),
        fitness=jnp.asarray(tree["fitness"]),
        terms=jnp.asarray(tree["terms"]),
        generation=jnp.asarray(tree["generation"]),
        key=key,
    )
    es = strategy.es_from_tree(tree)
    ga = strategy.ESState(**fields, es=es) if es else ssga.SSGAState(**fields)
    if "hof_n" in tree:
        hall = {name: jnp.asarray(tree[name]) for name in HALL_FIELDS}
    else:  # no hall: empty ones, batched as the population
        genes, terms = tree["genes"], tree["terms"]
        lead = genes.shape[:-2]
        hall = dict(
            hof_genes=jnp.zeros((*lead, 0, genes.shape[-1]), jnp.float32),
            hof_fitness=jnp.zeros((*lead, 0), jnp.float32),
            hof_terms=jnp.zeros((*lead, 0, terms.shape[-1]), jnp.float32),
            hof_n=jnp.zeros((*lead, 0), jnp.int32),
        )
    return RunState(
        ga=ga,
        snap_genes=jnp.asarray(tree["snap_genes"]),
        snap_fitness=jnp.asarray(tree["snap_fitness"]),
        snap_terms=jnp.asarray(tree["snap_terms"]),
        **hall,
    )


# --- signals -------------------------------------------------------------------


class _Stopper:
    """SIGINT / SIGTERM set a flag; the driver stops at the next chunk end.

    A second signal (for instance during the final checkpoint) is noted and
    ignored: the checkpoint is finished, never torn.
    """

    def __init__(self):
        self.signum: int | None = None
        self._old = {}

    def _handle(self, signum, frame):
        if self.signum is None:
            self.signum = signum
            print(
                f"\ncpgevo: got {signal.Signals(signum).name}; finishing the chunk "
                "and checkpointing (further signals are ignored)...",
                file=sys.stderr,
                flush=True,
            )
        else:
            print(
                "cpgevo: still checkpointing, please wait", file=sys.stderr, flush=True
            )

    def adopt(self) -> int | None:
        """The signal agreed by every process (``multihost.agree_signal``):
        a process that got none itself stops too."""
        agreed = multihost.agree_signal(self.signum)
        if agreed is not None and self.signum is None:
            self.signum = agreed
            print(
                f"\ncpgevo: another process got {signal.Signals(agreed).name}; "
                "finishing the chunk and checkpointing...",
                file=sys.stderr,
                flush=True,
            )
        return agreed

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


# --- the driver ----------------------------------------------------------------


def preflight(
    cfg: config.RunConfig,
    n_runs: int = 1,
    *,
    sweep: config.SweepConfig | None = None,
    new_dir: Path | None = None,
    same: tuple[str, Any] | None = None,
    init_from: str | os.PathLike | None = None,
    log: Callable[[str], None] | None = None,
    local: bool = False,
) -> tuple[np.ndarray | None, dict[str, Any] | None]:
    """What ``evolve``, ``run_sweep`` and ``resume`` check before anything is
    written, in this order (each failure a one-line ``CpgevoError``):

    1. the config's values (``config.validate``: a hand-built config too) and
       a ``sweep``'s members' fitness params;
    2. the devices (``run.devices``);
    3. the host memory of ``n_runs`` runs (``memory.check_memory``, process 0);
    4. that every process has the same ``same = (what, value)``;
    5. the run folder ``init_from`` that seeds the population
       (``runfolder.seed_population``; ``log`` says when it seeds from an older
       checkpoint than the newest);
    6. the new run folder ``new_dir`` (``runfolder.prepare_new``: not a run
       already, writable; created empty, on process 0).

    ``local``: the caller runs on process 0 alone (resume's reading of its
    folder): the memory is checked here. Returns the seed population and the
    record ``config.json`` keeps of it, or ``(None, None)``.
    """
    config.validate(cfg)
    if sweep is not None:
        n_runs = len(sweep.runs)
        for r in sweep.runs:
            config.validate_fitness_params(r.fitness_params, f"sweep.runs.{r.name}")
    sharding.resolve_devices(cfg.run.devices)
    if local:
        check_memory(cfg, n_runs)
    else:
        multihost.on_primary(check_memory, cfg, n_runs)
    if same is not None:
        multihost.check_same(*same)
    seed_genes, seed_record = None, None
    if init_from is not None:
        seed_genes, seed_record = runfolder.seed_population(
            Path(init_from),
            cfg.evolution.population,
            cfg.gene_bounds(),
            cfg.evolution.seed,
            log=log if multihost.is_primary() else None,
            start=cfg.gene_start(),
            physics=cfg.physics,
        )
        multihost.check_same("seed populations", seed_record)
        if multihost.is_primary():
            _notes_on_source(Path(init_from), cfg, log)
    if new_dir is not None:
        multihost.on_primary(runfolder.prepare_new, new_dir)
    return seed_genes, seed_record


def _notes_on_source(src: Path, cfg: config.RunConfig, log) -> None:
    """The notes on an ``--init-from`` source, its config.json read once."""
    try:
        record, src_cfg = runfolder.read_config(src)
    except CpgevoError:  # the seeding read it; here only the notes are lost
        log(f"note: --init-from {src}: its robot could not be read")
        return
    _note_other_robot(src, src_cfg, cfg, log)
    if cfg.physics.three_d:
        _note_standing_source(src, record, src_cfg, log)


def _note_other_robot(src: Path, src_cfg: config.RunConfig, cfg, log) -> None:
    """One line when ``--init-from`` seeds from a run on another robot."""
    try:
        src_fit = src_cfg.fitness
        ours = (cfg.fitness.model, cfg.fitness.joint_map)
        if (src_fit.model, src_fit.joint_map) != ours:
            log(
                f"note: --init-from {src} evolved on {src_fit.robot.label}; "
                f"this run walks {cfg.fitness.robot.label}"
            )
    except CpgevoError:  # the source's robot is gone: its genes still seed
        log(f"note: --init-from {src}: its robot could not be read")


# A planar best whose mean |d_v - speed| is at least this fraction of d_v barely
# walks: 2 of 15 quick runs (docs/results.md, "Gaits that keep walking").
STANDING_SPEED_ERROR = 0.9


def _note_standing_source(src: Path, record: dict, src_cfg, log) -> None:
    """One line when a 3-D run is seeded from a planar run whose best barely
    walks in the plane (the run goes on as asked)."""
    try:
        best = runfolder.best_file(src)
        if record.get("kind") == "sweep" or src_cfg.physics.three_d or best is None:
            return
        err = float(runfolder.read_json(best)["terms"]["speed_error"])
        d_v = float(src_cfg.fitness_params.desired_speed)
    except (CpgevoError, KeyError, TypeError, ValueError):
        return  # a note only: the seeding itself reports what matters
    if d_v > 0 and err >= STANDING_SPEED_ERROR * d_v:
        log(
            f"note: --init-from {src}: its best barely walks in the plane "
            f"(mean |d_v - speed| {err:.3f} of d_v {d_v:g} m/s); from the one "
            "such gait tried (quick, planar seed 2) 10 of 10 3-D stages stood, "
            'fell or walked backwards (docs/results.md, "Gaits that keep walking"): '
            "consider another planar --seed, or --preset quick_restart, which "
            "starts such a planar run afresh"
        )


def evolve(
    cfg: config.RunConfig,
    run_dir: str | os.PathLike,
    *,
    progress: bool = True,
    progress_fn: ProgressFn | None = None,
    until: int | None = None,
    evaluator: Evaluator | None = None,
    init_from: str | os.PathLike | None = None,
    log: Callable[[str], None] = print,
) -> RunResult:
    """Start a run of ``cfg`` in a new run folder.

    Args:
        cfg: a validated RunConfig.
        run_dir: the run folder (created; must not already hold a run).
        progress: show a tqdm progress bar on stderr.
        progress_fn: ``progress_fn(generation, metrics)`` after the initial
            population and every chunk (process 0; see ``ProgressFn``).
        until: stop (checkpointed, resumable) once this generation is reached;
            the run is then reported as ``stopped`` (tests, fault injection).
        evaluator: ``(genes, fparams, fitness_config, osc) -> (fitness, terms)``;
            default ``default_evaluator(cfg)``.
        init_from: a run folder whose newest checkpoint's population (best
            first) seeds this run's (``runfolder.seed_population``), e.g. a
            planar run seeding a 3-D one; recorded in ``config.json``.
        log: where one-line messages go.
    """
    run_dir = Path(run_dir)
    seed_genes, seed_record = preflight(
        cfg,
        new_dir=run_dir,
        same=("configs", config.to_dict(cfg)),
        init_from=init_from,
        log=log,
    )

    def setup():
        runfolder.prepare_new(run_dir)  # again: another process may have started it
        extra = None if seed_record is None else {"init_from": seed_record}
        record = runfolder.config_record("run", cfg, extra)
        runfolder.write_json(run_dir / CONFIG_FILE, record)

    with runfolder.primary_lock(run_dir, setup):
        members = [Member(None, run_dir, cfg)]
        return _drive(
            run_dir,
            cfg,
            members,
            None,
            None,
            progress=progress,
            progress_fn=progress_fn,
            until=until,
            evaluator=evaluator,
            log=log,
            seed_genes=seed_genes,
        )


def run_sweep(
    sweep: config.SweepConfig,
    out_dir: str | os.PathLike,
    *,
    progress: bool = True,
    progress_fn: ProgressFn | None = None,
    until: int | None = None,
    evaluator: Evaluator | None = None,
    init_from: str | os.PathLike | None = None,
    log: Callable[[str], None] = print,
) -> RunResult:
    """Start a sweep: S runs that differ in fitness params, as one vmapped batch;
    the arguments are those of ``evolve`` (``init_from`` seeds every run's
    population with the same genomes)."""
    out_dir = Path(out_dir)
    runs = [runfolder.sweep_run_dict(r) for r in sweep.runs]
    record = runfolder.config_record("sweep", sweep.base, {"runs": runs})
    seed_genes, seed_record = preflight(
        sweep.base,
        sweep=sweep,
        new_dir=out_dir,
        same=("sweep configs", [record["config"], record["runs"]]),
        init_from=init_from,
        log=log,
    )
    if seed_record is not None:
        record["init_from"] = seed_record

    def setup():
        runfolder.prepare_new(out_dir)  # again: another process may have started it
        runfolder.write_json(out_dir / CONFIG_FILE, record)
        runfolder.sweep_members(out_dir, sweep)

    with runfolder.primary_lock(out_dir, setup):
        members = runfolder.sweep_members(out_dir, sweep, write=False)
        return _drive(
            out_dir,
            sweep.base,
            members,
            sweep,
            None,
            progress=progress,
            progress_fn=progress_fn,
            until=until,
            evaluator=evaluator,
            log=log,
            seed_genes=seed_genes,
        )


def resume(
    run_dir: str | os.PathLike,
    *,
    cfg: config.RunConfig | None = None,
    generations: int | None = None,
    allow_change: Sequence[str] = (),
    devices: int | None = None,
    progress: bool = True,
    progress_fn: ProgressFn | None = None,
    until: int | None = None,
    evaluator: Evaluator | None = None,
    log: Callable[[str], None] = print,
) -> RunResult:
    """Continue a run or sweep from its newest good checkpoint.

    Args:
        run_dir: the run or sweep folder.
        cfg: a config to compare with the stored one (default: the stored one);
            differences are refused unless listed in ``allow_change`` and in
            ``config.RESUMABLE_CHANGES``.
        generations: shorthand for a new ``evolution.generations`` (allowed
            without listing it). Changing it changes the annealing horizon of
            Eq. (14), so the result is no longer that of the original run.
        devices: a new ``run.devices`` (free to change: the numbers stay).
    """
    run_dir = Path(run_dir)
    multihost.check_same(
        "resume arguments",
        [
            None if cfg is None else config.to_dict(cfg),
            generations,
            list(allow_change),
            devices,
        ],
    )

    def read() -> tuple[dict, config.RunConfig, config.RunConfig, list[str]]:
        record, stored = runfolder.read_config(run_dir)
        new = cfg if cfg is not None else stored
        allow = list(allow_change)
        if generations is not None:
            new = config.with_overrides(new, **{"evolution.generations": generations})
            allow.append("evolution.generations")
        if devices is not None:
            new = config.with_overrides(new, **{"run.devices": devices})
        # Another machine may have less memory than the one that started it.
        n_runs = len(record["runs"]) if record["kind"] == "sweep" else 1
        preflight(new, n_runs, local=True)
        return record, stored, new, allow

    got = multihost.on_primary(read)

    def prepare():
        record, stored, new, allow = got
        runfolder.check_resume_config(run_dir, record, new, allow)
        sweep = None
        if record["kind"] == "sweep":
            sweep = config.sweep_from_dict(new, {"runs": record["runs"]})
        elif record["kind"] != "run":
            raise CheckpointError(
                f"{run_dir} is a {record['kind']!r} folder; resume its sweep "
                f"({record.get('sweep')}) instead"
            )
        spec = runfolder.state_spec(new, None if sweep is None else len(sweep.runs))
        ckpt_dir = run_dir / CHECKPOINTS
        checkpoint.clean_partials(ckpt_dir)
        if not checkpoint.list_steps(ckpt_dir):
            log(f"cpgevo: {run_dir} has no checkpoint yet; starting from generation 0")
            restored = None
        else:
            gen, tree, _, skipped = checkpoint.restore(ckpt_dir, spec)
            for s, reason in skipped:
                log(f"cpgevo: checkpoint {s} is unusable ({reason}); kept, not used")
            if gen > new.evolution.generations:
                raise ConfigError(
                    f"{run_dir} is at generation {gen}; evolution.generations "
                    f"({new.evolution.generations}) must be at least that"
                )
            _check_extension(run_dir, stored, new, gen)
            done = gen == new.evolution.generations
            again = " (finished: writing best.json and the figures again)"
            log(f"cpgevo: resuming {run_dir} from generation {gen}" + again * done)
            restored = (gen, tree)
        # Only now, with every check passed, does the stored config change.
        if new != stored:
            runfolder.write_json(
                run_dir / CONFIG_FILE,
                runfolder.config_record(
                    record["kind"],
                    new,
                    {
                        k: v
                        for k, v in record.items()
                        if k
                        not in ("kind", "cpgevo_version", "layout_version", "config")
                    },
                ),
            )
        if sweep is not None:
            runfolder.sweep_members(run_dir, sweep)  # rewrites the members' config.json
        return {
            "config": config.to_dict(new),
            "runs": None if sweep is None else record["runs"],
        }, restored

    with runfolder.primary_lock(run_dir, prepare) as prepared:
        new, sweep, restored = _share_plan(prepared)
        if sweep is not None:
            members = runfolder.sweep_members(run_dir, sweep, write=False)
        else:
            members = [Member(None, run_dir, new)]
        seed_genes = None
        if restored is None:  # killed before generation 0
            src = runfolder.read_record(run_dir).get("init_from")
            if src:  # seeded again, from the same source
                seed_genes, _ = runfolder.seed_population(
                    Path(src["path"]),
                    new.evolution.population,
                    new.gene_bounds(),
                    new.evolution.seed,
                    log=log if multihost.is_primary() else None,
                    start=new.gene_start(),
                    physics=new.physics,
                )
        return _drive(
            run_dir,
            new,
            members,
            sweep,
            restored,
            progress=progress,
            progress_fn=progress_fn,
            until=until,
            evaluator=evaluator,
            log=log,
            seed_genes=seed_genes,
        )


def _check_extension(run_dir: Path, stored, new, gen: int) -> None:
    """A finished run with a hall of fame cannot go on for more generations:
    its last chunk walked the hall on draw ``_last_draw``, which the blocks
    after it would walk again (every member's sum counting that draw twice).
    An interrupted one can (its hall was not closed). ConfigError, one line."""
    total = stored.evolution.generations
    if new.hall_size and gen == total and new.evolution.generations > total:
        raise ConfigError(
            f"{run_dir} finished with a hall of fame (its last walk used draw "
            f"{_last_draw(stored)}, which generations after {total} would walk "
            f"again); start a longer run from it: cpgevo evolve --init-from {run_dir}"
        )


def _share_plan(prepared):
    """Process 0's resume plan on every process: ``(config, sweep or None,
    restored (generation, arrays) or None)``; with several processes the plan
    goes as JSON and the arrays bit for bit (``multihost``)."""
    plan, restored = prepared if multihost.is_primary() else (None, None)
    if multihost.count() > 1:
        gen = None if restored is None else restored[0]
        shared = multihost.broadcast_json({"plan": plan, "generation": gen})
        plan, gen = shared["plan"], shared["generation"]
    new = config.from_dict(plan["config"])
    sweep = None
    if plan["runs"] is not None:
        sweep = config.sweep_from_dict(new, {"runs": plan["runs"]})
    if multihost.count() > 1 and gen is not None:
        spec = runfolder.state_spec(new, None if sweep is None else len(sweep.runs))
        tree = None if restored is None else restored[1]
        restored = (gen, multihost.broadcast_arrays(tree, spec))
    return new, sweep, restored


def _drive(
    run_dir: Path,
    cfg: config.RunConfig,
    members: list[Member],
    sweep: config.SweepConfig | None,
    restored: tuple[int, dict] | None,
    *,
    progress: bool,
    progress_fn: ProgressFn | None,
    until: int | None,
    evaluator: Evaluator | None,
    log: Callable[[str], None],
    seed_genes: np.ndarray | None = None,
) -> RunResult:
    if not multihost.is_primary():  # process 0 reports for all
        progress, progress_fn, log = False, None, _quiet
    # Signals are caught from here on, so a Ctrl-C during the initial batch
    # also ends in a checkpoint rather than a traceback.
    with _Stopper() as stopper:
        return _loop(
            run_dir,
            cfg,
            members,
            sweep,
            restored,
            stopper,
            progress=progress,
            progress_fn=progress_fn,
            until=until,
            evaluator=evaluator or default_evaluator(cfg),
            log=log,
            seed_genes=seed_genes,
        )


def _quiet(message: str) -> None:
    pass


def _loop(
    run_dir,
    cfg,
    members,
    sweep,
    restored,
    stopper,
    *,
    progress,
    progress_fn,
    until,
    evaluator,
    log,
    seed_genes=None,
) -> RunResult:
    """The initial population (or the restored state), then chunks until the
    end, ``until`` or a signal; the run folder's files (process 0) and the
    reports (progress bar, ``progress_fn``) after each."""
    batched = sweep is not None
    names = cfg.term_names
    total = cfg.evolution.generations
    keep = cfg.run.keep_checkpoints

    if batched:
        fparams = jax.tree.map(
            lambda *xs: jnp.stack(xs),
            *[fitness_params(r.fitness_params) for r in sweep.runs],
        )
    else:
        fparams = fitness_params(cfg.fitness_params)

    def initial_files(tree):
        runfolder.log_initial(members, tree, names, batched)
        runfolder.save(run_dir, tree, 0, total, None, keep)

    def chunk_files(tree, metrics, gen, rate, checkpoint_now):
        runfolder.log_chunk(members, metrics, names, batched, cfg.run.log_every)
        if checkpoint_now:
            runfolder.save(run_dir, tree, gen, total, rate, keep)

    def report(tree, gen, rate):
        if progress_fn is not None:
            best = tree["fitness"].min(axis=-1)
            best = best.tolist() if batched else float(best)
            progress_fn(gen, {"best_fitness": best, "generations_per_s": rate})

    t0 = time.perf_counter()
    if restored is None:
        if batched:
            keys = jnp.stack([jax.random.key(r.seed) for r in sweep.runs])
        else:
            keys = jax.random.key(cfg.evolution.seed)
        init_mesh = _mesh(cfg)
        n_dev = init_mesh.devices.size
        platform = init_mesh.devices.flat[0].platform
        log(
            f"cpgevo: evaluating the initial population of {cfg.evolution.population}"
            + (f" x {len(members)} runs" if batched else "")
            + (f" on {n_dev} {platform} devices" if n_dev > 1 else "")
        )
        args = (keys, fparams)
        if seed_genes is not None:
            genes0 = jnp.asarray(seed_genes, jnp.float32)
            if batched:  # every run of the sweep from the same genomes
                genes0 = jnp.broadcast_to(genes0, (len(members), *genes0.shape))
            args += (genes0,)
        rs = _initial_fn(cfg, evaluator, batched, seed_genes is not None)(
            *sharding.put_on(args, init_mesh)
        )
        gen, tree = 0, state_to_tree(rs)
        multihost.on_primary(initial_files, tree)
        # From host arrays, so the chunk's devices need not be the initial's.
        rs = tree_to_state(tree)
    else:
        gen, tree = restored
        rs = tree_to_state(tree)
        multihost.on_primary(
            lambda: [
                runfolder.truncate_metrics(m.dir / METRICS_FILE, gen) for m in members
            ]
        )
    report(tree, gen, None)

    chunk = _chunk_fn(cfg, evaluator, batched)
    # Committed where the chunk runs (one device for k = 1), once per run.
    rs, fparams = sharding.put_on((rs, fparams), _chunk_mesh(cfg, batched))
    stop_at = total if until is None else min(total, until)
    bar = _progress_bar(total, gen) if progress else None
    done_since, t_run, first_chunk = gen, time.perf_counter(), True
    every = cfg.run.checkpoint_every
    # Every decision below uses the signal all processes agreed on, never the
    # local flag, so they all leave the loop after the same chunk.
    signum = stopper.adopt()
    while gen < stop_at and signum is None:
        stop, draw, fresh = _chunk_plan(cfg, gen, stop_at)
        # The chunk that ends the run (it does run.chunk generations or up
        # to ``stop``, whichever comes first) closes the hall of fame.
        last = min(stop, gen + cfg.run.chunk) >= total
        if fresh and cfg.evolution.restart_below:
            _note_restarts(tree, fparams, cfg, members, gen, log)
        rs, metrics = chunk(rs, fparams, jnp.int32(stop), jnp.int32(draw),
                            jnp.bool_(fresh), jnp.bool_(last))  # fmt: skip
        metrics = jax.tree.map(sharding.to_host, metrics)
        tree = state_to_tree(rs)
        new_gen = int(tree["generation"].reshape(-1)[0])
        if bar is not None:
            bar.update(new_gen - gen)
            bar.set_postfix(best=f"{float(np.min(tree['fitness'])):.4g}")
        rate = (new_gen - done_since) / max(time.perf_counter() - t_run, 1e-9)
        if first_chunk:  # it includes the compile: measure speed from here on
            first_chunk, done_since, t_run = False, new_gen, time.perf_counter()
        crossed = new_gen // every > gen // every
        gen = new_gen
        signum = stopper.adopt()
        now = crossed or gen >= stop_at or signum is not None
        multihost.on_primary(chunk_files, tree, metrics, gen, rate, now)
        report(tree, gen, rate)
        if now and signum is None:  # a signal while that checkpoint was written
            signum = stopper.adopt()  # stops here: nothing left to save
    if bar is not None:
        bar.close()
    status, exit_code = "finished", EXIT_OK
    if gen < total:
        status = "stopped"
        if signum is not None:
            status = "interrupted"
            exit_code = EXIT_SIGINT if signum == signal.SIGINT else EXIT_SIGTERM
    else:
        snaps = snapshot_generations(total)
        multihost.on_primary(
            artifacts.write_results, run_dir, members, tree, sweep, snaps, log
        )
    best = tree["fitness"].min(axis=-1)
    best_out = best.tolist() if batched else float(best)
    elapsed = time.perf_counter() - t0
    if status == "finished":
        message = (
            f"cpgevo: finished {total} generations in {elapsed:.1f} s; see {run_dir}"
        )
    else:
        message = (
            f"cpgevo: {status} at generation {gen} of {total} (checkpoint saved); "
            f"continue with: cpgevo resume {run_dir}"
        )
    log(message)
    return RunResult(run_dir, status, gen, best_out, exit_code, message)


def _note_restarts(tree, fparams, cfg: config.RunConfig, members, gen: int, log):
    """One line per run that restarts at generation ``gen`` (the chunk decides
    it from the same state: :func:`_stands` for a 3-D run's strategy,
    :func:`_stands_in_plane` for a planar run's population)."""
    d_v = np.asarray(sharding.to_host(fparams.desired_speed))
    terms, ev = np.asarray(tree["terms"]), cfg.evolution
    if cfg.physics.three_d:
        counter = np.asarray(tree["es.generation_counter"])
        stands = np.atleast_1d(_stands(terms, d_v, counter, cfg))
        speed = np.atleast_1d(terms[..., 0, cfg.term_names.index("forward_speed")])
        where = {"start": "the run's start", "best": "the best"}[ev.restart_from]

        def why(i):
            return (
                f"the best does not walk ({speed[i]:.3f} m/s, < "
                f"{ev.restart_below:g} d_v, or it falls from every start); the "
                f"strategy restarts at {where} with sigma {ev.restart_sigma:g}"
            )
    else:
        fit = np.asarray(tree["fitness"])
        stands = np.atleast_1d(np.asarray(_stands_in_plane(fit, terms, d_v, cfg)))
        err = terms[..., cfg.term_names.index("speed_error")]
        err = np.take_along_axis(err, fit.argmin(-1)[..., None], -1)[..., 0]
        err = np.atleast_1d(err)
        d_v = np.broadcast_to(d_v, stands.shape)

        def why(i):
            return (
                f"the best barely walks in the plane (mean |d_v - speed| "
                f"{err[i]:.3f} of d_v {d_v[i]:g} m/s, >= {1 - ev.restart_below:g} "
                "d_v); the population starts afresh (evolution.restart_below)"
            )

    for i in np.flatnonzero(stands):
        name = f" {members[i].name}" if len(members) > 1 else ""
        log(f"cpgevo{name}: generation {gen}: {why(i)}")


def _progress_bar(total: int, start: int) -> tqdm:
    return tqdm(
        total=total, initial=start, unit="gen", dynamic_ncols=True, smoothing=0.3
    )
