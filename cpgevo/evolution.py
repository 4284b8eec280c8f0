"""The run driver: the SSGA (Eq. 14) wired to the fitness (Eqs. 8-13).

A run is a frozen :class:`~cpgevo.config.RunConfig` and a run folder::

    <run>/
        config.json       the config, cpgevo version, state layout version
        .lock             fcntl lock of the writing process (holds its PID)
        checkpoints/      orbax step folders, see cpgevo.checkpoint
        metrics.jsonl     one line per log_every generations (and generation 0)
        status.json       progress and speed, rewritten at each checkpoint
        best.json         at the end: genes, W, mu, fitness, terms, generation
        fig6_gen<g>.png   the best genome's walk at 1/3, 2/3 and the end
        fig7_structure.png, fig8_fitness.png

How it runs: the initial population (``genome.sample`` over the bounds) is
evaluated in one batch and checkpointed as generation 0. Then jitted chunks of
``run.chunk`` generations, each a ``lax.scan`` of the pure
``ssga.generation`` with no host round trip inside; a generation past the end
is a no-op (``lax.cond``), so one compiled chunk serves every chunk. Between
chunks the host writes metrics, updates the progress bar, and every
``run.checkpoint_every`` generations checkpoints the whole state (population,
fitness, terms, generation, PRNG key data, the best genomes kept for Fig. 6).

Resume restores the newest good checkpoint, truncates ``metrics.jsonl`` to it
and continues with the same compiled chunk, so the result is bit-for-bit the
run never interrupted. SIGINT / SIGTERM finish the chunk, checkpoint and return
``status="interrupted"``; further signals while that checkpoint is written are
noted and ignored.

A sweep (``run_sweep``) is ``jax.vmap`` of the same chunk over S members that
differ in their :class:`~cpgevo.fitness.FitnessParams` (and seeds): one process,
one stacked checkpoint in ``<sweep>/checkpoints``, one folder per member under
``<sweep>/runs/<name>/`` and a summary (``summary.json``, ``summary.md``,
``tradeoff.png``).

Devices (``run.devices``, docs/scaling.md): the initial population, the ``k``
children of a batched generation and the S members of a sweep are split over a
1-D mesh of devices (``cpgevo.sharding``, padded to a multiple of the device
count); the rest of the state is replicated. A ``k = 1`` run is one child per
generation: it runs on one device. The walks do not depend on the
device count; XLA:CPU rounds a few numbers of the replicated SSGA step and of
Eq. (13)'s sum differently in a partitioned program (docs/scaling.md).

Several processes (``jax.distributed``, one per host; ``cpgevo.multihost``):
every process runs the same driver and the same programs; process 0 alone
touches the run folder (lock, config, metrics, checkpoints, figures) and
shares what it read, the others hold no files. A file step that fails on
process 0, and a signal that reaches any process, stop all of them at the same
point.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import cpgevo
from cpgevo import checkpoint, config, multihost, sharding, ssga
from cpgevo.errors import CheckpointError, ConfigError, MissingPathError

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
STATUS_FILE = "status.json"
BEST_FILE = "best.json"
SUMMARY_FILE = "summary.json"
CHECKPOINTS = "checkpoints"

# Exit codes of `cpgevo evolve / resume / sweep` (documented in docs/evolution.md).
EXIT_OK = 0
EXIT_USER_ERROR = 2
EXIT_SIGINT = 130
EXIT_SIGTERM = 143

# evaluate(genes[N, 53], fitness_params) -> (fitness[N], terms[N, 5])
Evaluator = Callable[[jax.Array, Any], tuple[jax.Array, jax.Array]]


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["ga", "snap_genes", "snap_fitness", "snap_terms"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class RunState:
    """The whole state of a run (a pytree; batched [S, ...] in a sweep).

    Attributes:
        ga: the SSGA state (population, fitness, terms, generation, key).
        snap_genes: float32[3, 53] best genome at each snapshot generation.
        snap_fitness: float32[3] its fitness (WORST until reached).
        snap_terms: float32[3, 5] its terms.
    """

    ga: ssga.SSGAState
    snap_genes: jax.Array
    snap_fitness: jax.Array
    snap_terms: jax.Array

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


def default_evaluator() -> Evaluator:
    return _fitness_evaluator


def _fitness_evaluator(genes, fparams, fitness_config, osc):
    from cpgevo import fitness

    result = fitness.evaluate(genes, fparams, fitness_config, osc)
    return result.fitness, result.terms


def fitness_params(fp: config.FitnessWeights):
    """The ``cpgevo.fitness.FitnessParams`` pytree of a config's weights."""
    from cpgevo import fitness

    base = fitness.default_params()
    return base.replace(
        **{
            f.name: jnp.asarray(getattr(fp, f.name), jnp.float32)
            for f in dataclasses.fields(fp)
            if hasattr(base, f.name)
        }
    )


def _term_names() -> tuple[str, ...]:
    try:
        from cpgevo import fitness

        return tuple(fitness.TERM_NAMES)
    except (ImportError, AttributeError):
        return tuple(f"term{i}" for i in range(config.N_TERMS))


def _worst() -> float:
    try:
        from cpgevo import fitness

        return float(fitness.WORST_FITNESS)
    except (ImportError, AttributeError):
        return float(np.finfo(np.float32).max)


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


@functools.lru_cache(maxsize=16)
def _initial_fn(cfg: config.RunConfig, evaluator: Evaluator, batched: bool):
    from cpgevo import genome

    n, worst = cfg.evolution.population, _worst()
    mesh = sharding.make_mesh(cfg.run.devices)

    def evaluate(genes, fparams):
        return evaluator(genes, fparams, cfg.fitness, cfg.oscillator)

    if not batched:  # a sweep splits its runs instead (below)
        evaluate = sharding.sharded_batch(evaluate, mesh)

    def init(key, fparams):
        key_pop, key_ga = jax.random.split(key)
        genes = genome.sample(key_pop, n, cfg.bounds)
        fit, terms = evaluate(genes, fparams)
        fit = jnp.where(jnp.isfinite(fit), fit, worst).astype(jnp.float32)
        ga = ssga.init(key_ga, genes, fit, terms)
        return RunState(
            ga=ga,
            snap_genes=jnp.zeros((3, genes.shape[1]), jnp.float32),
            snap_fitness=jnp.full((3,), worst, jnp.float32),
            snap_terms=jnp.zeros((3, terms.shape[1]), jnp.float32),
        )

    # The state comes out replicated (whole on every device and process).
    out = sharding.replicated(mesh)
    if batched:
        init = sharding.sharded_batch(jax.vmap(init), mesh, (0, 1))
    return jax.jit(init, out_shardings=out)


def _chunk_mesh(cfg: config.RunConfig, batched: bool):
    """The devices a chunk runs on: one device for a k = 1 run (one child per
    generation cannot be split), else ``run.devices`` of them."""
    if not batched and cfg.evolution.children == 1:
        return sharding.local_mesh()
    return sharding.make_mesh(cfg.run.devices)


@functools.lru_cache(maxsize=16)
def _chunk_fn(cfg: config.RunConfig, evaluator: Evaluator, batched: bool):
    """``chunk(state, fparams, stop) -> (state, metrics[chunk])``, jitted.

    Generations at or past ``stop`` are no-ops with ``valid`` false, so the same
    compiled chunk serves a final partial chunk and a resumed run.
    """
    ga_cfg = _ga_config(cfg)
    low = jnp.asarray(cfg.bounds.low())
    high = jnp.asarray(cfg.bounds.high())
    snaps = jnp.asarray(snapshot_generations(cfg.evolution.generations), jnp.int32)
    log_every, worst = cfg.run.log_every, _worst()
    mesh = _chunk_mesh(cfg, batched)

    def chunk(rs: RunState, fparams, stop):
        def evaluate_k(genes):
            fit, terms = evaluator(genes, fparams, cfg.fitness, cfg.oscillator)
            return jnp.where(jnp.isfinite(fit), fit, worst), terms

        # The k children are split over the devices; a sweep splits its runs.
        evaluate = evaluate_k if batched else sharding.sharded_batch(evaluate_k, mesh)

        def step(rs):
            ga, m = ssga.generation(rs.ga, evaluate, ga_cfg, low, high)
            best = m.pop("best_index")
            hit = ga.generation == snaps
            rs = rs.replace(
                ga=ga,
                snap_genes=jnp.where(
                    hit[:, None], ga.genes[best][None, :], rs.snap_genes
                ),
                snap_fitness=jnp.where(hit, ga.fitness[best], rs.snap_fitness),
                snap_terms=jnp.where(
                    hit[:, None], ga.terms[best][None, :], rs.snap_terms
                ),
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

        shapes = jax.eval_shape(step, rs)[1]

        def skip(rs):
            return rs, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        def body(rs, _):
            return jax.lax.cond(rs.ga.generation < stop, step, skip, rs)

        return jax.lax.scan(body, rs, None, length=cfg.run.chunk)

    if batched:
        chunk = sharding.sharded_batch(
            jax.vmap(chunk, in_axes=(0, 0, None)), mesh, (0, 1)
        )
    return jax.jit(chunk, out_shardings=sharding.replicated(mesh))


# --- state <-> checkpoint ------------------------------------------------------


def state_to_tree(rs: RunState) -> dict[str, np.ndarray]:
    """Flat host arrays of a (possibly batched) RunState; the key as key data."""
    ga, host = rs.ga, sharding.to_host
    return {
        "genes": host(ga.genes),
        "fitness": host(ga.fitness),
        "terms": host(ga.terms),
        "generation": host(ga.generation),
        "key_data": host(jax.random.key_data(ga.key)),
        "snap_genes": host(rs.snap_genes),
        "snap_fitness": host(rs.snap_fitness),
        "snap_terms": host(rs.snap_terms),
    }


def tree_to_state(tree: dict[str, np.ndarray]) -> RunState:
    key_data = jnp.asarray(tree["key_data"])
    key = jax.random.wrap_key_data(key_data)
    ga = ssga.SSGAState(
        genes=jnp.asarray(tree["genes"]),
        fitness=jnp.asarray(tree["fitness"]),
        terms=jnp.asarray(tree["terms"]),
        generation=jnp.asarray(tree["generation"]),
        key=key,
    )
    return RunState(
        ga=ga,
        snap_genes=jnp.asarray(tree["snap_genes"]),
        snap_fitness=jnp.asarray(tree["snap_fitness"]),
        snap_terms=jnp.asarray(tree["snap_terms"]),
    )


def _state_spec(cfg: config.RunConfig, n_runs: int | None) -> dict[str, list]:
    """Expected checkpoint shapes, so a run folder of another layout is refused."""
    from cpgevo import genome

    lead = [] if n_runs is None else [n_runs]
    n, g, t = cfg.evolution.population, genome.N_GENES, config.N_TERMS
    key_shape = list(jax.random.key_data(jax.random.key(0)).shape)
    return {
        "fitness": [lead + [n], "<f4"],
        "generation": [lead, "<i4"],
        "genes": [lead + [n, g], "<f4"],
        "key_data": [lead + key_shape, "<u4"],
        "snap_fitness": [lead + [3], "<f4"],
        "snap_genes": [lead + [3, g], "<f4"],
        "snap_terms": [lead + [3, t], "<f4"],
        "terms": [lead + [n, t], "<f4"],
    }


# --- memory --------------------------------------------------------------------

# What a run holds per genome, measured once on XLA:CPU (the compiled programs'
# ``memory_analysis()``, N = 1000 and 8000, quick and paper presets: linear in
# N and independent of fitness.n_steps, since the walk's scan reduces as it
# goes). The initial evaluation (one batch of N, S x N in a sweep) needs about
# 1.83 kB of temporaries and 0.24 kB of outputs per genome; a chunk holds the
# state (genes, fitness, terms: 236 B per genome) about 5 times (its argument,
# result and temporaries, the host copy, the checkpoint being written). The
# peak RSS of `cpgevo evolve --preset quick` grew by 1.4 kB per genome from
# N = 2000 to 40000, so the estimate errs on the safe side.
EVAL_BYTES_PER_GENOME = 2100
STATE_COPIES = 5
RESERVE_BYTES = 512 * 2**20  # compiles, the interpreter, plots


def available_memory() -> int | None:
    """Bytes this process can still allocate on the host: ``MemAvailable`` of
    /proc/meminfo (else the physical memory), capped by a cgroup v2 limit;
    None where neither can be read."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, AttributeError):
            return None
    try:  # a container's limit, which MemAvailable does not show
        cg = Path("/sys/fs/cgroup")
        limit = (cg / "memory.max").read_text().strip()
        if limit != "max":
            used = int((cg / "memory.current").read_text())
            avail = min(avail, int(limit) - used)
    except (OSError, ValueError):
        pass
    return avail


def _memory_need(cfg: config.RunConfig, n_runs: int, n: int) -> int:
    """Estimated peak bytes of a run (or sweep of ``n_runs``) of population n:
    the larger of the initial evaluation and a chunk."""
    from cpgevo import genome

    state = (genome.N_GENES + 1 + config.N_TERMS) * 4  # genes, fitness, terms
    initial = n * (EVAL_BYTES_PER_GENOME + 2 * state)
    chunk = STATE_COPIES * n * state + cfg.evolution.children * EVAL_BYTES_PER_GENOME
    return n_runs * max(initial, chunk) + RESERVE_BYTES


def _gib(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:,.1f} GiB"


def check_memory(cfg: config.RunConfig, n_runs: int = 1) -> None:
    """ConfigError (one line, the largest population that fits) when the run,
    or a sweep of ``n_runs`` runs, needs more host memory than is available.

    The estimate is arithmetic on the array sizes (nothing is allocated): see
    ``EVAL_BYTES_PER_GENOME`` and ``STATE_COPIES`` for where it comes from.
    """
    avail = available_memory()
    if avail is None:
        return
    n = cfg.evolution.population
    need = _memory_need(cfg, n_runs, n)
    if need <= avail:
        return
    per_genome = _memory_need(cfg, n_runs, 1_000_000) - _memory_need(cfg, n_runs, 0)
    largest = int((avail - _memory_need(cfg, n_runs, 0)) / per_genome * 1e6)
    runs = f" x {n_runs} runs" if n_runs > 1 else ""
    fits = (
        f"the largest population that fits{runs} is about {largest:,}"
        if largest >= 2
        else "not even a population of 2 fits"
    )
    raise ConfigError(
        f"evolution.population = {n:,}{runs} needs about {_gib(need)} of memory "
        f"(genes, fitness, terms and the evaluation's working set) but this "
        f"machine has {_gib(avail)} available; {fits}"
    )


# --- files ---------------------------------------------------------------------


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"cannot write {path}: {err}") from err


def _write_json(path: Path, data: Any) -> None:
    _atomic_write(path, json.dumps(data, indent=1) + "\n")


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise MissingPathError(f"not found: {path}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is unreadable: {err}") from None


def _config_record(kind: str, cfg: config.RunConfig, extra=None) -> dict:
    record = {
        "kind": kind,
        "cpgevo_version": cpgevo.__version__,
        "layout_version": checkpoint.LAYOUT_VERSION,
        "config": config.to_dict(cfg),
    }
    record.update(extra or {})
    return record


def truncate_metrics(path: Path, generation: int) -> int:
    """Drop metrics lines past ``generation`` (and a torn last line); returns the
    number of lines kept."""
    if not path.exists():
        return 0
    kept = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            break  # a line torn by a kill: everything after it is suspect
        if row.get("generation", math.inf) <= generation:
            kept.append(line)
    _atomic_write(path, "".join(f"{line}\n" for line in kept))
    return len(kept)


def read_metrics(path: Path) -> list[dict]:
    rows = []
    if Path(path).exists():
        for line in Path(path).read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return rows


def _metrics_row(generation, best, mean, terms, diversity, names) -> dict:
    row = {
        "generation": int(generation),
        "best": float(best),
        "mean": float(mean),
        "terms": {n: float(v) for n, v in zip(names, terms, strict=True)},
    }
    if diversity is not None:
        row["diversity"] = float(diversity)
    return row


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
        import threading

        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


# --- the driver ----------------------------------------------------------------


@dataclasses.dataclass
class _Member:
    name: str | None
    dir: Path
    cfg: config.RunConfig


def _prepare_new(run_dir: Path) -> None:
    if (run_dir / CONFIG_FILE).exists():
        raise ConfigError(
            f"{run_dir} already holds a run; continue it with `cpgevo resume "
            f"{run_dir}` or choose another --out"
        )
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"cannot write the run folder {run_dir}: {err}") from None


def _read_record(run_dir: Path) -> dict:
    """``config.json``, checked for the fields the driver reads (a hand-edited
    or foreign file is a one-line error, not a KeyError)."""
    path = run_dir / CONFIG_FILE
    record = read_json(path)
    kind = record.get("kind") if isinstance(record, dict) else None
    if (
        kind not in ("run", "sweep", "sweep-member")
        or not isinstance(record.get("config"), dict)
        or (kind == "sweep" and not isinstance(record.get("runs"), list))
    ):
        raise CheckpointError(f"{path} is malformed (not a config.json of cpgevo)")
    return record


def _check_resume_config(
    run_dir: Path, record: dict, new_cfg: config.RunConfig, allow: Sequence[str]
) -> None:
    if record.get("layout_version") != checkpoint.LAYOUT_VERSION:
        raise CheckpointError(
            f"{run_dir} was written by cpgevo {record.get('cpgevo_version')} with "
            f"state layout {record.get('layout_version')}; this cpgevo "
            f"{cpgevo.__version__} reads layout {checkpoint.LAYOUT_VERSION}"
        )
    changes = [
        c
        for c in config.diff(record["config"], config.to_dict(new_cfg))
        if c[0] not in config.FREE_CHANGES
    ]
    refused = [c for c in changes if c[0] not in allow]
    if refused:
        bad = [c[0] for c in refused if c[0] not in config.RESUMABLE_CHANGES]
        hint = (
            f"; these fields cannot change on resume: {', '.join(bad)}"
            if bad
            else "; to accept, pass --allow-change " + " ".join(c[0] for c in refused)
        )
        raise ConfigError(
            f"{run_dir}: the config differs from the run's: "
            f"{config.format_diff(refused)}{hint}"
        )
    for field, _, _ in changes:
        if field not in config.RESUMABLE_CHANGES:
            raise ConfigError(f"{field} cannot change on resume")


def evolve(
    cfg: config.RunConfig,
    run_dir: str | os.PathLike,
    *,
    progress: bool = True,
    until: int | None = None,
    evaluator: Evaluator | None = None,
    log: Callable[[str], None] = print,
) -> RunResult:
    """Start a run of ``cfg`` in a new run folder.

    Args:
        cfg: a validated RunConfig.
        run_dir: the run folder (created; must not already hold a run).
        progress: show a tqdm progress bar on stderr.
        until: stop (checkpointed, resumable) once this generation is reached;
            the run is then reported as ``stopped`` (tests, fault injection).
        evaluator: ``(genes, fparams, fitness_config, osc) -> (fitness, terms)``;
            default ``cpgevo.fitness.evaluate``.
        log: where one-line messages go.
    """
    run_dir = Path(run_dir)
    config.validate(cfg)
    sharding.resolve_devices(cfg.run.devices)  # a ConfigError before any file
    multihost.on_primary(check_memory, cfg)
    multihost.check_same("configs", config.to_dict(cfg))

    def setup():
        _prepare_new(run_dir)  # again: another process may have started it
        _write_json(run_dir / CONFIG_FILE, _config_record("run", cfg))

    multihost.on_primary(_prepare_new, run_dir)
    with _primary_lock(run_dir, setup):
        members = [_Member(None, run_dir, cfg)]
        return _drive(
            run_dir, cfg, members, None, progress, until, evaluator, log, None
        )


def run_sweep(
    sweep: config.SweepConfig,
    out_dir: str | os.PathLike,
    *,
    progress: bool = True,
    until: int | None = None,
    evaluator: Evaluator | None = None,
    log: Callable[[str], None] = print,
) -> RunResult:
    """Start a sweep: S runs that differ in fitness params, as one vmapped batch."""
    out_dir = Path(out_dir)
    config.validate(sweep.base)  # as evolve does: a hand-built config too
    for r in sweep.runs:
        config.validate_fitness_params(r.fitness_params, f"sweep.runs.{r.name}")
    sharding.resolve_devices(sweep.base.run.devices)
    multihost.on_primary(check_memory, sweep.base, len(sweep.runs))
    record = _config_record(
        "sweep", sweep.base, {"runs": [_sweep_run_dict(r) for r in sweep.runs]}
    )
    multihost.check_same("sweep configs", [record["config"], record["runs"]])

    def setup():
        _prepare_new(out_dir)  # again: another process may have started it
        _write_json(out_dir / CONFIG_FILE, record)
        _sweep_members(out_dir, sweep)

    multihost.on_primary(_prepare_new, out_dir)
    with _primary_lock(out_dir, setup):
        members = _sweep_members(out_dir, sweep, write=False)
        return _drive(
            out_dir, sweep.base, members, sweep, progress, until, evaluator, log, None
        )


def _sweep_run_dict(r: config.SweepRun) -> dict:
    d = dataclasses.asdict(r.fitness_params)
    d["weights"] = list(d["weights"])
    return {"name": r.name, "seed": r.seed, **d}


def _sweep_members(
    out_dir: Path, sweep: config.SweepConfig, write: bool = True
) -> list[_Member]:
    members = []
    for r in sweep.runs:
        cfg = dataclasses.replace(
            sweep.base,
            fitness_params=r.fitness_params,
            evolution=dataclasses.replace(sweep.base.evolution, seed=r.seed),
        )
        d = out_dir / "runs" / r.name
        if write:
            d.mkdir(parents=True, exist_ok=True)
            record = _config_record("sweep-member", cfg, {"sweep": str(out_dir)})
            _write_json(d / CONFIG_FILE, record)
        members.append(_Member(r.name, d, cfg))
    return members


def resume(
    run_dir: str | os.PathLike,
    *,
    cfg: config.RunConfig | None = None,
    generations: int | None = None,
    allow_change: Sequence[str] = (),
    devices: int | None = None,
    progress: bool = True,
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
        if not run_dir.is_dir():
            raise MissingPathError(f"run folder not found: {run_dir}")
        if not (run_dir / CONFIG_FILE).is_file():
            raise MissingPathError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
        record = _read_record(run_dir)
        try:
            stored = config.from_dict(record["config"])
        except (KeyError, TypeError) as err:
            raise CheckpointError(
                f"{run_dir / CONFIG_FILE} is malformed: {err}"
            ) from None
        except ConfigError as err:
            raise CheckpointError(
                f"{run_dir / CONFIG_FILE} does not match this cpgevo's config: {err}"
            ) from None
        new = cfg if cfg is not None else stored
        allow = list(allow_change)
        if generations is not None:
            new = config.with_overrides(new, **{"evolution.generations": generations})
            allow.append("evolution.generations")
        if devices is not None:
            new = config.with_overrides(new, **{"run.devices": devices})
        sharding.resolve_devices(new.run.devices)
        # Another machine may have less memory than the one that started it.
        check_memory(new, len(record["runs"]) if record["kind"] == "sweep" else 1)
        return record, stored, new, allow

    got = multihost.on_primary(read)

    def prepare():
        record, stored, new, allow = got
        _check_resume_config(run_dir, record, new, allow)
        sweep = None
        if record["kind"] == "sweep":
            sweep = config.sweep_from_dict(new, {"runs": record["runs"]})
        elif record["kind"] != "run":
            raise CheckpointError(
                f"{run_dir} is a {record['kind']!r} folder; resume its sweep "
                f"({record.get('sweep')}) instead"
            )
        spec = _state_spec(new, None if sweep is None else len(sweep.runs))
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
            done = gen == new.evolution.generations
            again = " (finished: writing best.json and the figures again)"
            log(f"cpgevo: resuming {run_dir} from generation {gen}" + again * done)
            restored = (gen, tree)
        # Only now, with every check passed, does the stored config change.
        if new != stored:
            _write_json(
                run_dir / CONFIG_FILE,
                _config_record(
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
            _sweep_members(run_dir, sweep)  # rewrites the members' config.json
        return {
            "config": config.to_dict(new),
            "runs": None if sweep is None else record["runs"],
        }, restored

    with _primary_lock(run_dir, prepare) as prepared:
        new, sweep, restored = _share_plan(prepared)
        if sweep is not None:
            members = _sweep_members(run_dir, sweep, write=False)
        else:
            members = [_Member(None, run_dir, new)]
        return _drive(
            run_dir, new, members, sweep, progress, until, evaluator, log, restored
        )


@contextlib.contextmanager
def _primary_lock(run_dir: Path, setup: Callable[[], Any]):
    """Process 0 takes the run folder's lock and runs ``setup()`` under it;
    yields its result (None on the other processes). Every process raises if
    either failed on process 0 (``multihost.on_primary``)."""
    lock = checkpoint.RunLock(run_dir)

    def take():
        lock.acquire()
        try:
            return setup()
        except BaseException:
            lock.release()
            raise

    try:
        yield multihost.on_primary(take)
    finally:
        lock.release()  # a no-op where it was not taken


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
        spec = _state_spec(new, None if sweep is None else len(sweep.runs))
        tree = None if restored is None else restored[1]
        restored = (gen, multihost.broadcast_arrays(tree, spec))
    return new, sweep, restored


def _drive(
    run_dir: Path,
    cfg: config.RunConfig,
    members: list[_Member],
    sweep: config.SweepConfig | None,
    progress: bool,
    until: int | None,
    evaluator: Evaluator | None,
    log: Callable[[str], None],
    restored: tuple[int, dict] | None,
) -> RunResult:
    if not multihost.is_primary():  # process 0 reports for all
        progress, log = False, _quiet
    # Signals are caught from here on, so a Ctrl-C during the initial batch
    # also ends in a checkpoint rather than a traceback.
    with _Stopper() as stopper:
        return _drive_inner(
            run_dir,
            cfg,
            members,
            sweep,
            progress,
            until,
            evaluator,
            log,
            restored,
            stopper,
        )


def _quiet(message: str) -> None:
    pass


def _drive_inner(
    run_dir, cfg, members, sweep, progress, until, evaluator, log, restored, stopper
) -> RunResult:
    batched = sweep is not None
    evaluator = evaluator or default_evaluator()
    names = _term_names()
    total = cfg.evolution.generations
    ckpt_dir = run_dir / CHECKPOINTS
    keep = cfg.run.keep_checkpoints

    if batched:
        fparams = jax.tree.map(
            lambda *xs: jnp.stack(xs),
            *[fitness_params(r.fitness_params) for r in sweep.runs],
        )
    else:
        fparams = fitness_params(cfg.fitness_params)

    def save(tree: dict[str, np.ndarray], gen: int, rate: float | None) -> None:
        checkpoint.save(
            ckpt_dir,
            gen,
            tree,
            meta={"cpgevo_version": cpgevo.__version__},
            keep=keep,
        )
        status = {
            "generation": gen,
            "generations": total,
            "generations_per_s": rate,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        _write_json(run_dir / STATUS_FILE, status)

    def initial_files(tree):
        for m in members:
            (m.dir / METRICS_FILE).unlink(missing_ok=True)
        _log_rows(members, tree_to_state(tree), None, names, batched, initial=True)
        save(tree, 0, None)

    def chunk_files(tree, metrics, gen, rate, checkpoint_now):
        _log_rows(members, None, metrics, names, batched, log_every=cfg.run.log_every)
        if checkpoint_now:
            save(tree, gen, rate)

    t0 = time.perf_counter()
    if restored is None:
        if batched:
            keys = jnp.stack([jax.random.key(r.seed) for r in sweep.runs])
        else:
            keys = jax.random.key(cfg.evolution.seed)
        log(
            f"cpgevo: evaluating the initial population of {cfg.evolution.population}"
            + (f" x {len(members)} runs" if batched else "")
        )
        init_mesh = sharding.make_mesh(cfg.run.devices)
        rs = _initial_fn(cfg, evaluator, batched)(
            *sharding.put_on((keys, fparams), init_mesh)
        )
        gen, tree = 0, state_to_tree(rs)
        multihost.on_primary(initial_files, tree)
        # From host arrays, so the chunk's devices need not be the initial's.
        rs = tree_to_state(tree)
    else:
        gen, tree = restored
        rs = tree_to_state(tree)
        multihost.on_primary(
            lambda: [truncate_metrics(m.dir / METRICS_FILE, gen) for m in members]
        )

    chunk = _chunk_fn(cfg, evaluator, batched)
    # Committed where the chunk runs (one device for k = 1), once per run.
    rs, fparams = sharding.put_on((rs, fparams), _chunk_mesh(cfg, batched))
    stop_at = total if until is None else min(total, until)
    bar = _progress(progress, total, gen)
    done_since, t_run, first_chunk = gen, time.perf_counter(), True
    every = cfg.run.checkpoint_every
    # Every decision below uses the signal all processes agreed on, never the
    # local flag, so they all leave the loop after the same chunk.
    signum = stopper.adopt()
    while gen < stop_at and signum is None:
        rs, metrics = chunk(rs, fparams, jnp.int32(stop_at))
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
        multihost.on_primary(_finish, run_dir, cfg, members, tree, sweep, names, log)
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


def _progress(enabled: bool, total: int, start: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(
        total=total, initial=start, unit="gen", dynamic_ncols=True, smoothing=0.3
    )


def _log_rows(members, rs, metrics, names, batched, initial=False, log_every=1):
    """Append metrics lines (every ``log_every`` generations) to each member."""
    for i, m in enumerate(members):
        rows = []
        if initial:
            ga = jax.tree.map(lambda a, i=i: a[i], rs.ga) if batched else rs.ga
            fit = np.asarray(ga.fitness)
            b = int(np.argmin(fit))
            div = float(ssga.diversity(ga.genes))
            rows.append(
                _metrics_row(0, fit[b], fit.mean(), np.asarray(ga.terms)[b], div, names)
            )
        else:
            mt = jax.tree.map(
                lambda a, i=i: np.asarray(a[i] if batched else a), metrics
            )
            for j in np.nonzero(mt["valid"])[0]:
                g = int(mt["generation"][j])
                if g % log_every:
                    continue
                rows.append(
                    _metrics_row(
                        g,
                        mt["best"][j],
                        mt["mean"][j],
                        mt["best_terms"][j],
                        mt["diversity"][j],
                        names,
                    )
                )
        if rows:
            try:
                with open(m.dir / METRICS_FILE, "a") as f:
                    f.write("".join(json.dumps(r) + "\n" for r in rows))
            except OSError as err:
                raise CheckpointError(
                    f"cannot write {m.dir / METRICS_FILE}: {err}; the run folder "
                    "stays resumable from its last checkpoint"
                ) from err


def _finish(run_dir, cfg, members, tree, sweep, names, log) -> None:
    """best.json, figures and (for a sweep) the summary, from the final state's
    host arrays (``state_to_tree``)."""
    from cpgevo import genome

    snaps = snapshot_generations(cfg.evolution.generations)
    summary = []
    for i, m in enumerate(members):
        one = {k: v[i] for k, v in tree.items()} if sweep else tree
        fit = one["fitness"]
        b = int(np.argmin(fit))
        genes = one["genes"][b]
        W, mu = genome.decode(jnp.asarray(genes))
        best = {
            "generation": int(one["generation"]),
            "fitness": float(fit[b]),
            "terms": {n: float(v) for n, v in zip(names, one["terms"][b], strict=True)},
            "genes": [float(g) for g in genes],
            "W": np.asarray(W).tolist(),
            "mu": np.asarray(mu).tolist(),
            "snapshots": [
                {
                    "generation": int(g),
                    "fitness": float(one["snap_fitness"][k]),
                    "genes": [float(x) for x in one["snap_genes"][k]],
                }
                for k, g in enumerate(snaps)
            ],
        }
        _write_json(m.dir / BEST_FILE, best)
        if m.cfg.run.figures:
            _figures(m.dir, m.cfg, one, snaps, log)
        summary.append(
            {"name": m.name, "fitness": best["fitness"], "terms": best["terms"]}
        )
    if sweep is not None:
        _write_summary(run_dir, sweep, summary, names, log)


def _figures(run_dir: Path, cfg, one: dict, snaps, log) -> None:
    """Figs. 6, 7 and 8; a missing plotting dependency is reported, not fatal."""
    from cpgevo import genome
    from cpgevo.plots import evolution as plots

    rows = read_metrics(run_dir / METRICS_FILE)
    try:
        plots.plot_fitness(rows, run_dir / "fig8_fitness.png")
        b = int(np.argmin(one["fitness"]))
        W, _ = genome.decode(jnp.asarray(one["genes"][b]))
        plots.plot_structure(
            np.asarray(W),
            run_dir / "fig7_structure.png",
            title=f"best at generation {int(one['generation'])}",
        )
    except Exception as err:  # figures must not lose a finished run
        log(f"cpgevo: warning: could not draw Fig. 7 / Fig. 8: {err}")
    try:
        from cpgevo import walker2d
        from cpgevo.plots.gait import plot_fig6
    except ImportError as err:
        log(f"cpgevo: warning: Fig. 6 skipped ({err})")
        return
    for k, g in enumerate(snaps):
        if float(one["snap_fitness"][k]) >= _worst():
            continue
        try:
            n_steps = cfg.fitness.warmup_steps + cfg.fitness.n_steps
            trace = walker2d.simulate_walk(
                jnp.asarray(one["snap_genes"][k]), n_steps=n_steps, osc=cfg.oscillator
            )
            plot_fig6(trace, run_dir / f"fig6_gen{g}.png", title=f"generation {g}")
        except Exception as err:
            log(f"cpgevo: warning: Fig. 6 at generation {g} failed: {err}")


def _write_summary(out_dir: Path, sweep, summary, names, log) -> None:
    from cpgevo.plots import evolution as plots

    for row, r in zip(summary, sweep.runs, strict=True):
        row["fitness_params"] = _sweep_run_dict(r)
    _write_json(out_dir / SUMMARY_FILE, {"term_names": list(names), "runs": summary})
    head = "| run | weights | d_v | d_l | fitness | " + " | ".join(names) + " |"
    lines = [head, "|" + " --- |" * (5 + len(names))]
    for row in summary:
        fp = row["fitness_params"]
        w = ", ".join(f"{x:g}" for x in fp["weights"])
        terms = " | ".join(f"{row['terms'][n]:.4g}" for n in names)
        lines.append(
            f"| {row['name']} | {w} | {fp['desired_speed']:g} | "
            f"{fp['desired_step_length']:g} | {row['fitness']:.4g} | {terms} |"
        )
    _atomic_write(out_dir / "summary.md", "\n".join(lines) + "\n")
    try:
        plots.plot_tradeoff(
            [r["name"] for r in summary],
            np.array([[r["terms"][n] for n in names] for r in summary]),
            names,
            out_dir / "tradeoff.png",
        )
    except Exception as err:
        log(f"cpgevo: warning: could not draw the trade-off plot: {err}")


# --- show ----------------------------------------------------------------------


def describe(run_dir: str | os.PathLike) -> str:
    """A human summary of a run or sweep folder: progress, best, figures."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_FILE).is_file():
        if not run_dir.exists():
            raise MissingPathError(f"run folder not found: {run_dir}")
        raise MissingPathError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    record = _read_record(run_dir)
    cfg = record.get("config", {})
    ev = cfg.get("evolution", {})
    total = ev.get("generations")
    lines = [
        f"{record.get('kind', 'run')}: {run_dir}",
        f"preset {cfg.get('preset')}, population {ev.get('population')}, "
        f"children {ev.get('children')}, generations {total}, seed {ev.get('seed')}",
    ]
    steps = checkpoint.list_steps(run_dir / CHECKPOINTS)
    status = _read_optional(run_dir / STATUS_FILE)  # only the speed: {} if torn
    status = status if isinstance(status, dict) else {}
    # best.json and summary.json are rebuilt from the newest checkpoint by
    # `cpgevo resume` (of the sweep, for a member): say so, show the rest.
    rebuild = f"cpgevo resume {record.get('sweep') or run_dir}"
    if record.get("kind") == "sweep-member":
        lines.append(f"member of the sweep {record.get('sweep')}")
    elif steps:
        gen = steps[-1]
        rate = status.get("generations_per_s")
        speed = f", {rate:.1f} generations/s" if rate else ""
        lines.append(
            f"progress: generation {gen} of {total} "
            f"({100 * gen / max(total or 1, 1):.0f}%){speed}; checkpoints {steps}"
        )
    else:
        lines.append("progress: no checkpoint yet")
    if record.get("kind") == "sweep":
        summary = None
        if (run_dir / SUMMARY_FILE).is_file():
            try:
                summary = _summary_lines(read_json(run_dir / SUMMARY_FILE))
            except _MALFORMED as err:
                lines.append(_unreadable(run_dir / SUMMARY_FILE, err, rebuild))
        if summary is not None:
            lines += summary
            lines.append(
                f"summary: {run_dir / 'summary.md'}, {run_dir / 'tradeoff.png'}"
            )
        else:
            for r in record.get("runs", []):
                lines.append(f"  {r['name']}: {run_dir / 'runs' / r['name']}")
        return "\n".join(lines)
    best = None
    if (run_dir / BEST_FILE).is_file():
        try:
            best = _best_line(read_json(run_dir / BEST_FILE))
        except _MALFORMED as err:
            lines.append(_unreadable(run_dir / BEST_FILE, err, rebuild))
    if best is not None:
        lines.append(best)
        lines.append(f"best genome: {run_dir / BEST_FILE}")
    else:
        rows = read_metrics(run_dir / METRICS_FILE)
        if rows:
            last = rows[-1]
            finished = steps and total is not None and steps[-1] >= total
            lines.append(
                f"best fitness so far {last['best']:.6g} at generation "
                f"{last['generation']} (from {METRICS_FILE}"
                + ("" if finished else f"; not finished: cpgevo resume {run_dir}")
                + ")"
            )
    figs = sorted(p.name for p in run_dir.glob("*.png"))
    if figs:
        lines.append("figures: " + ", ".join(str(run_dir / f) for f in figs))
    return "\n".join(lines)


# Reading best.json / summary.json: torn or not JSON (CheckpointError), or JSON
# of another shape.
_MALFORMED = (CheckpointError, KeyError, TypeError, ValueError, AttributeError)


def _read_optional(path: Path) -> Any:
    """A JSON file that only adds detail: None if missing or unreadable."""
    try:
        return read_json(path) if path.is_file() else None
    except CheckpointError:
        return None


def _best_line(best: Any) -> str:
    terms = ", ".join(f"{k} {float(v):.4g}" for k, v in best["terms"].items())
    return (
        f"best fitness {float(best['fitness']):.6g} at generation "
        f"{int(best['generation'])} ({terms})"
    )


def _summary_lines(summary: Any) -> list[str]:
    lines = []
    for r in summary["runs"]:
        terms = ", ".join(f"{k} {float(v):.4g}" for k, v in r["terms"].items())
        lines.append(f"  {r['name']}: best {float(r['fitness']):.6g} ({terms})")
    return lines


def _unreadable(path: Path, err: BaseException, rebuild: str) -> str:
    why = str(err) if isinstance(err, CheckpointError) else f"{path} is malformed"
    return f"{why}; `{rebuild}` rebuilds it from the latest checkpoint"
