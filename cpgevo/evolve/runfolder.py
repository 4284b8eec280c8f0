"""The run folder: what a run or sweep keeps on disk, and the checks to resume it.

::

    <run>/
        config.json       the config, cpgevo version, state layout version
        .lock             fcntl lock of the writing process (holds its PID)
        checkpoints/      orbax step folders, see cpgevo.evolve.checkpoint
        metrics.jsonl     one line per log_every generations (and generation 0)
        status.json       progress and speed, rewritten at each checkpoint

A sweep keeps these once for the whole batch (one stacked checkpoint) and a
``config.json`` and ``metrics.jsonl`` per member under ``<sweep>/runs/<name>/``.
What a finished run adds (``best.json``, figures, summaries) is
``cpgevo.evolve.artifacts``. This module is also the one reader of a run folder
for the analyses and for seeding (``read_config``, ``best_files``,
``read_population``: screen, connections, balance, ``--init-from``), and it
names the files (``CONFIG_FILE``, ``BEST_FILE``, ``CHECKPOINTS``, ...).
Every write is atomic (temporary file, fsync, rename) or
an append of whole lines, so a kill leaves either the old file or the new one;
a torn last metrics line is dropped on resume. With several processes the
driver calls these on process 0 alone (``multihost.on_primary``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import cpgevo
from cpgevo.cpg import command, genome
from cpgevo.errors import CheckpointError, ConfigError, MissingPathError
from cpgevo.evolve import checkpoint, config, halloffame, multihost, ssga, strategy

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
STATUS_FILE = "status.json"
BEST_FILE = "best.json"
SUMMARY_FILE = "summary.json"
CHECK_FILE = "walk_check.json"  # a 3-D run's MuJoCo C check of its best
CHECKPOINTS = "checkpoints"


@dataclasses.dataclass
class Member:
    """One run of a run folder: the run itself, or a member of a sweep."""

    name: str | None  # the sweep member's name; None for a plain run
    dir: Path
    cfg: config.RunConfig


# --- files ---------------------------------------------------------------------


def atomic_write(path: Path, text: str) -> None:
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


def write_json(path: Path, data: Any) -> None:
    atomic_write(path, json.dumps(data, indent=1) + "\n")


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise MissingPathError(f"not found: {path}") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is unreadable: {err}") from None


def config_record(kind: str, cfg: config.RunConfig, extra=None) -> dict:
    """What ``config.json`` holds: kind ("run", "sweep", "sweep-member"), the
    versions, the config, a 3-D run's physics options and where each comes
    from, and ``extra`` (a sweep's runs, a member's sweep)."""
    record = {
        "kind": kind,
        "cpgevo_version": cpgevo.__version__,
        "layout_version": checkpoint.LAYOUT_VERSION,
        "config": config.to_dict(cfg),
    }
    if cfg.physics is not None and cfg.physics.three_d:
        from cpgevo.body import fitness3d

        # Which physics options the walks use: the run's, the model's own or
        # the project's (humanoid.HumanoidConfig.options_record).
        record["physics_options"] = fitness3d.env_config(cfg.fitness).options_record()
    record.update(extra or {})
    return record


def read_record(run_dir: Path) -> dict:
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


def save(run_dir: Path, tree: dict, gen: int, total: int, rate, keep: int) -> None:
    """Checkpoint ``tree`` at generation ``gen`` and rewrite ``status.json``."""
    checkpoint.save(
        run_dir / CHECKPOINTS,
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
    write_json(run_dir / STATUS_FILE, status)


# --- metrics.jsonl -------------------------------------------------------------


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
    atomic_write(path, "".join(f"{line}\n" for line in kept))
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


def metrics_row(generation, best, mean, terms, diversity, names) -> dict:
    row = {
        "generation": int(generation),
        "best": float(best),
        "mean": float(mean),
        "terms": {n: float(v) for n, v in zip(names, terms, strict=True)},
    }
    if diversity is not None:
        row["diversity"] = float(diversity)
    return row


def log_initial(members: list[Member], tree: dict, names, batched: bool) -> None:
    """Start each member's ``metrics.jsonl`` with generation 0 of the state's
    host arrays (``evolution.state_to_tree``)."""
    for m in members:
        (m.dir / METRICS_FILE).unlink(missing_ok=True)
    state = [jnp.asarray(tree[k]) for k in ("genes", "fitness", "terms")]
    for i, m in enumerate(members):
        genes, fit, terms = [a[i] for a in state] if batched else state
        fit = np.asarray(fit)
        b = int(np.argmin(fit))
        div = float(ssga.diversity(genes))
        row = metrics_row(0, fit[b], fit.mean(), np.asarray(terms)[b], div, names)
        _append(m, [row])


def log_chunk(
    members: list[Member], metrics: dict, names, batched: bool, log_every: int
) -> None:
    """Append a chunk's metrics (host arrays ``[S,] chunk``) every ``log_every``
    generations to each member's ``metrics.jsonl``."""
    for i, m in enumerate(members):
        rows = []
        mt = jax.tree.map(lambda a, i=i: np.asarray(a[i] if batched else a), metrics)
        for j in np.nonzero(mt["valid"])[0]:
            g = int(mt["generation"][j])
            if g % log_every:
                continue
            rows.append(
                metrics_row(
                    g,
                    mt["best"][j],
                    mt["mean"][j],
                    mt["best_terms"][j],
                    mt["diversity"][j],
                    names,
                )
            )
        _append(m, rows)


def _append(m: Member, rows: list[dict]) -> None:
    if not rows:
        return
    try:
        with open(m.dir / METRICS_FILE, "a") as f:
            f.write("".join(json.dumps(r) + "\n" for r in rows))
    except OSError as err:
        raise CheckpointError(
            f"cannot write {m.dir / METRICS_FILE}: {err}; the run folder "
            "stays resumable from its last checkpoint"
        ) from err


# --- new runs, sweeps, the lock ------------------------------------------------


def prepare_new(run_dir: Path) -> None:
    """Create ``run_dir`` for a new run: refused if it holds one or is not
    writable (a ConfigError, before anything compiles)."""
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


def sweep_run_dict(r: config.SweepRun) -> dict:
    d = dataclasses.asdict(r.fitness_params)
    d["weights"] = list(d["weights"])
    return {"name": r.name, "seed": r.seed, **d}


def sweep_members(
    out_dir: Path, sweep: config.SweepConfig, write: bool = True
) -> list[Member]:
    """The members of a sweep (their own config: fitness params and seed),
    with their folders and ``config.json`` written unless ``write`` is false."""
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
            record = config_record("sweep-member", cfg, {"sweep": str(out_dir)})
            write_json(d / CONFIG_FILE, record)
        members.append(Member(r.name, d, cfg))
    return members


@contextlib.contextmanager
def primary_lock(run_dir: Path, setup: Callable[[], Any]):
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


# --- resume checks -------------------------------------------------------------


def state_spec(cfg: config.RunConfig, n_runs: int | None) -> dict[str, list]:
    """Expected checkpoint shapes, so a run folder of another layout is refused;
    with an evosax strategy its state's ``es.<name>`` arrays too."""
    lead = [] if n_runs is None else [n_runs]
    n, g, t = cfg.evolution.population, cfg.n_genes, len(cfg.term_names)
    key_shape = list(jax.random.key_data(jax.random.key(0)).shape)
    es_cfg = strategy.from_evolution(cfg.evolution)
    es = {} if es_cfg is None else strategy.spec(es_cfg, g, lead)
    h = cfg.hall_size
    hall = {} if not h else {
        "hof_fitness": [lead + [h], "<f4"],
        "hof_genes": [lead + [h, g], "<f4"],
        "hof_n": [lead + [h], "<i4"],
        "hof_terms": [lead + [h, t], "<f4"],
    }  # fmt: skip
    return {
        **es,
        **hall,
        "fitness": [lead + [n], "<f4"],
        "generation": [lead, "<i4"],
        "genes": [lead + [n, g], "<f4"],
        "key_data": [lead + key_shape, "<u4"],
        "snap_fitness": [lead + [3], "<f4"],
        "snap_genes": [lead + [3, g], "<f4"],
        "snap_terms": [lead + [3, t], "<f4"],
        "terms": [lead + [n, t], "<f4"],
    }


def check_resume_config(
    run_dir: Path, record: dict, new_cfg: config.RunConfig, allow: Sequence[str]
) -> None:
    """Refuse a resume whose config differs from the stored one (``record``)
    other than in ``config.FREE_CHANGES`` and the ``allow``ed resumable fields."""
    if record.get("layout_version") != checkpoint.LAYOUT_VERSION:
        raise CheckpointError(
            f"{run_dir} was written by cpgevo {record.get('cpgevo_version')} with "
            f"state layout {record.get('layout_version')}; this cpgevo "
            f"{cpgevo.__version__} reads layout {checkpoint.LAYOUT_VERSION}"
        )
    try:  # a section the run's cpgevo did not have yet takes its default
        stored = config.to_dict(config.from_stored(record["config"]))
    except ConfigError:
        stored = record["config"]
    changes = [
        c
        for c in config.diff(stored, config.to_dict(new_cfg))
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


# --- reading a run folder: best.json, the population -----------------------------


def read_config(run_dir: Path) -> tuple[dict, config.RunConfig]:
    """``config.json`` (``read_record``) and the config it holds (a section the
    run's cpgevo did not have yet takes its default). Raises
    ``MissingPathError`` (no folder, no config.json) or ``CheckpointError``
    (malformed, or not this cpgevo's config), one line each."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MissingPathError(f"run folder not found: {run_dir}")
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        raise MissingPathError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    record = read_record(run_dir)
    try:
        cfg = config.from_stored(record["config"])
    except (KeyError, TypeError) as err:
        raise CheckpointError(f"{path} is malformed: {err}") from None
    except ConfigError as err:
        raise CheckpointError(
            f"{path} does not match this cpgevo's config: {err}"
        ) from None
    return record, cfg


def best_file(run_dir: Path) -> Path | None:
    """The run's ``best.json``, None before it has finished."""
    path = Path(run_dir) / BEST_FILE
    return path if path.is_file() else None


def best_files(run_dir: Path) -> list[tuple[str, Path]]:
    """``[(member name, best.json)]`` of a run (name ``""``) and of a sweep's
    members (``runs/<name>/best.json``), in path order."""
    run_dir = Path(run_dir)
    paths = sorted([run_dir / BEST_FILE, *run_dir.glob(f"runs/*/{BEST_FILE}")])
    return [(p.parent.name if p.parent != run_dir else "", p) for p in paths
            if p.is_file()]  # fmt: skip


def has_results(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds something to read genomes from: a best.json
    (its own or a sweep member's) or a checkpoints folder."""
    return bool(best_files(run_dir)) or (Path(run_dir) / CHECKPOINTS).is_dir()


@dataclasses.dataclass(frozen=True)
class Population:
    """The population of a run folder's newest good checkpoint.

    Attributes:
        generation: the checkpoint's generation.
        genes: float32[N, G], or [S, N, G] for a sweep's stacked checkpoint.
        fitness: float32[N], or [S, N].
        names: a sweep's member names in checkpoint order (from its
            ``config.json``; their indices where it does not list them), None
            for a single run.
        skipped: ``(generation, reason)`` of each newer checkpoint that did not
            verify (``checkpoint.restore``).
        hall, hall_fitness: a single run's hall of fame (``physics.hall_of_fame``)
            with a member: its genomes float32[H', G] by mean fitness, best
            first, and those means; None otherwise.
    """

    generation: int
    genes: np.ndarray
    fitness: np.ndarray
    names: list[str] | None
    skipped: list[tuple[int, str]]
    hall: np.ndarray | None = None
    hall_fitness: np.ndarray | None = None

    def members(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """``[(member name, genes[N, G], fitness[N])]``; the name is ``""`` for
        a single run."""
        if self.names is None:
            return [("", self.genes, self.fitness)]
        return [(n, self.genes[i], self.fitness[i]) for i, n in enumerate(self.names)]


def read_population(run_dir: Path) -> Population | None:
    """The newest good checkpoint's population of a run or sweep folder, None
    where it has no checkpoint. A sweep member's folder gives its slice of its
    sweep's stacked checkpoint (``sweep_member``). A checkpoint folder whose
    every step is bad raises ``CheckpointError`` (one line)."""
    run_dir = Path(run_dir)
    found = sweep_member(run_dir)
    if found is not None:
        return _read_population(*found)
    return _read_population(run_dir, None)


# The checkpoint arrays that a sweep stacks per member (the hall's with it).
_MEMBER_KEYS = ("genes", "fitness", "hof_genes", "hof_fitness", "hof_n")


def _read_population(run_dir: Path, member: int | None) -> Population | None:
    ckpt = run_dir / CHECKPOINTS
    if not checkpoint.list_steps(ckpt):
        return None
    gen, tree, _, skipped = checkpoint.restore(ckpt)
    genes = np.asarray(tree.get("genes"), np.float32)
    names = None
    if member is not None:  # one member of a stacked checkpoint
        if genes.ndim != 3 or not 0 <= member < genes.shape[0]:
            raise CheckpointError(f"{ckpt} does not hold sweep member {member}")
        tree = {k: np.asarray(v)[member] for k, v in tree.items() if k in _MEMBER_KEYS}
        genes = np.asarray(tree["genes"], np.float32)
    fit = np.asarray(tree.get("fitness"), np.float32)
    if genes.ndim == 3:  # a sweep: members in config order
        names = [str(i) for i in range(genes.shape[0])]
        try:
            runs = read_json(run_dir / CONFIG_FILE).get("runs", [])
        except (CheckpointError, MissingPathError, AttributeError):
            runs = []
        if isinstance(runs, list) and len(runs) == genes.shape[0]:
            names = [
                str(r.get("name", i)) if isinstance(r, dict) else str(i)
                for i, r in enumerate(runs)
            ]
    hall = hall_fit = None
    if "hof_n" in tree and genes.ndim == 2:
        order, means = halloffame.ranked(tree["hof_fitness"], tree["hof_n"])
        if len(order):
            hall = np.asarray(tree["hof_genes"], np.float32)[order]
            hall_fit = means
    return Population(int(gen), genes, fit, names, list(skipped), hall, hall_fit)


def sweep_member(member_dir: Path) -> tuple[Path, int] | None:
    """``(sweep folder, member index)`` of a sweep member's folder, whose
    population lives in its sweep's stacked checkpoint; None for any other
    folder, or a member whose sweep folder is not found (its parent's parent,
    as the sweep writes it, or the path its ``config.json`` records)."""
    try:
        record = read_json(member_dir / CONFIG_FILE)
    except (CheckpointError, MissingPathError):
        return None
    if not isinstance(record, dict) or record.get("kind") != "sweep-member":
        return None
    for sweep_dir in (member_dir.parent.parent, Path(str(record.get("sweep", "")))):
        try:
            runs = read_json(sweep_dir / CONFIG_FILE).get("runs")
        except (CheckpointError, MissingPathError, AttributeError):
            continue
        if not isinstance(runs, list):
            continue
        names = [r.get("name") if isinstance(r, dict) else None for r in runs]
        if member_dir.name in names:
            return sweep_dir, names.index(member_dir.name)
    return None


# --- seeding a run from another -------------------------------------------------


def _layout(physics: dict, g: int) -> tuple[str, int, int]:
    """``(feedback spec, feedback genes, command genes)`` of a source's genome
    of ``g`` genes under its config.json's ``physics`` table; the feedback
    genes are what the width leaves (a negative count: a width the layout
    cannot hold, a hand-edited or foreign checkpoint)."""
    spec = str(physics.get("feedback", "none"))
    c = command.N_GENES if physics.get("commands") is True else 0
    return spec, g - genome.N_GENES - c, c


def seed_population(
    src: Path, n: int, bounds, seed: int, log: Callable[[str], None] | None = None,
    start=None, physics=None,
) -> tuple[np.ndarray, dict[str, Any]]:  # fmt: skip
    """The ``n`` best genomes of run folder ``src``'s newest good checkpoint
    (``--init-from``), best first, and what ``config.json`` records of them.

    ``bounds`` is the run's ``(low[G], high[G])`` (``RunConfig.gene_bounds``).
    A source with fewer than ``n`` genomes gives all of them; the rest are
    drawn uniformly within the bounds (``genome.sample_in`` with a key from
    ``seed``). The genes are copied by layout (``physics``, the run's
    ``PhysicsConfig``, against the source's config.json): the 53 gait genes
    always, the evolved feedback gains where both have the same feedback
    spec, the command gains where both steer; any other gene starts at 0
    (a feedback gain at 0 walks the gait open loop as it did; mutation moves
    it from there) or at ``start`` (``RunConfig.gene_start``: a steering
    run's command gains start at ``command.GENE_START``, which leave the gait
    at the neutral command as it was). Without ``physics`` the run is taken
    to have the source's feedback spec and no commands. A source with a hall
    of fame (``physics.hall_of_fame``) gives its members first, best mean
    first (best.json's genome leads), then its population. The source is
    a single run or one member of a sweep (``<sweep>/runs/<name>``: its
    slice of the sweep's stacked checkpoint, ``sweep_member``). Newer
    checkpoints that do not verify are passed over for the newest good one,
    and ``log`` says so in one line. Raises ``MissingPathError`` /
    ``ConfigError`` (one line) before anything is written.
    """
    low, high = (np.asarray(b, np.float32) for b in bounds)
    g_run = low.shape[0]
    if not src.is_dir():
        raise MissingPathError(f"--init-from: run folder not found: {src}")
    if not (src / CONFIG_FILE).is_file():
        raise ConfigError(f"--init-from: {src} is not a run folder (no {CONFIG_FILE})")
    try:
        record = read_record(src)
    except CheckpointError as err:
        raise ConfigError(f"--init-from: {err}") from None
    if record["kind"] == "sweep":
        raise ConfigError(
            f"--init-from: {src} is a 'sweep' folder; seed from a single run "
            f"(`cpgevo evolve`) or from one member ({src / 'runs'}/NAME)"
        )
    try:
        pop = read_population(src)
    except CheckpointError as err:
        raise ConfigError(f"--init-from: {err}") from None
    if pop is None:
        where = (
            " (a sweep member's population is in its sweep's checkpoint, "
            f"{src.parent.parent / CHECKPOINTS}: not found)"
            if record["kind"] == "sweep-member"
            else ""
        )
        raise ConfigError(f"--init-from: {src} has no checkpoint to seed from{where}")
    gen, genes, fit = pop.generation, pop.genes, pop.fitness
    g_src = genes.shape[1] if genes.ndim == 2 else -1
    src_ph = record["config"].get("physics")
    spec_s, f_s, c_s = _layout(src_ph if isinstance(src_ph, dict) else {}, g_src)
    if physics is None:
        spec_r, f_r, c_r = spec_s, g_run - genome.N_GENES, 0
    else:
        spec_r, f_r, c_r = (physics.feedback, physics.n_feedback_genes,
                            physics.n_command_genes)  # fmt: skip
    if genes.ndim != 2 or f_s < 0 or f_r < 0 or fit.shape != (genes.shape[0],):
        raise ConfigError(
            f"--init-from: {src}'s genomes have shape {list(genes.shape)}; this "
            f"run's have {g_run} genes"
        )
    order = np.argsort(fit, kind="stable")
    ranked, hall = genes[order], 0
    if pop.hall is not None:  # the hall's members lead, best mean first
        ranked, hall = np.concatenate([pop.hall, ranked]), len(pop.hall)
    take = min(n, len(ranked))
    chosen = ranked[:take]
    base = np.zeros(g_run, np.float32) if start is None else np.asarray(start)
    out = np.array(np.broadcast_to(base, (take, g_run)), np.float32)
    n0 = genome.N_GENES
    out[:, :n0] = chosen[:, :n0]
    kept = ["gait"]
    if f_s and f_s == f_r and spec_s == spec_r:
        out[:, n0 : n0 + f_r] = chosen[:, n0 : n0 + f_s]
        kept.append("feedback")
    if c_s and c_r:
        out[:, n0 + f_r :] = chosen[:, n0 + f_s :]
        kept.append("commands")
    if take < n:
        fill = genome.sample_in(jax.random.key(seed), n - take, low, high)
        out = np.concatenate([out, np.asarray(fill, np.float32)])
    record_out = {
        "path": str(src.resolve()),
        "generation": int(gen),
        "taken": int(take),
        "sampled": int(n - take),
        "source_best_fitness": float(
            pop.hall_fitness[0] if hall else fit[order[0]]
        ),
    }
    if hall:
        record_out["from_hall_of_fame"] = int(min(hall, take))
    if g_src != g_run or f_s != f_r or c_s != c_r:
        record_out["source_genes"] = int(g_src)
        record_out["genes_kept"] = kept
    if pop.skipped and log is not None:  # config.json records the generation
        newer = ", ".join(f"{s} ({why})" for s, why in pop.skipped)
        log(
            f"cpgevo: --init-from: {src}'s newer checkpoints are unusable: "
            f"{newer}; seeding from generation {gen}"
        )
    return out, record_out
