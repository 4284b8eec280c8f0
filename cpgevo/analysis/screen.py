"""Screening: does a gait that the planar walker likes stand up in 3-D?

**Beyond the paper.** The paper evolves on the planar walker and reports the
3-D robot for its one gait; this module asks the question for many genomes at
once, and measures how well the 2-D fitness predicts 3-D survival:

1. candidates: the ``best.json`` of run folders (a sweep's members too), the
   top-K of their checkpointed final populations, genes files, the paper's
   Table IV, and random genomes that walk forward on the walker;
2. each walks on the 3-D robot with the arms held at 0 from the standing
   start, walked by the backend (``cpgevo.body.walk3d``): in MJX (float32, one
   vmapped rollout of the env; a fallen robot is put back and the gait goes
   on, so ``falls`` counts them all) and in MuJoCo C (float64, the same
   model, options and controller, scored up to the first fall), the servo
   targets of the same oscillator, joint reading and crossing rule as the
   walker;
3. rows: the 2-D fitness and its six terms under the paper's weights and
   under the stable weights (``fitness.STABLE_WEIGHTS``), the 3-D time to the
   first fall, falls, forward distance before the first fall; and the
   Spearman rank correlation of 2-D goodness (``-fitness``) with the time to
   the first fall, for each physics and each weighting.

``cpgevo screen`` runs it and writes ``screening.json`` and ``screening.md``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.body import humanoid, walk3d
from cpgevo.cpg import genome, oscillator
from cpgevo.errors import ConfigError, InputFileError, MissingPathError
from cpgevo.evolve import runfolder
from cpgevo.planar import fitness, walker2d

DT = oscillator.CONTROL_PERIOD_S
PHYSICS = ("mjx", "c")


# -- candidates ----------------------------------------------------------------


def _population(run_dir: Path):
    """``[(member_name, genes[N, G], fitness[N])]`` of the newest checkpoint."""
    pop = runfolder.read_population(run_dir)
    return [] if pop is None else pop.members()


def check_sources(run_dirs=(), genes_files=()) -> None:
    """One-line errors for missing or unusable sources, before any work."""
    for rd in map(Path, run_dirs):
        if not rd.is_dir():
            raise MissingPathError(f"run folder not found: {rd}")
        if not runfolder.has_results(rd):
            raise InputFileError(f"{rd}: no best.json and no checkpoints: not a run")
    for gf in genes_files:
        genome.load_genes(gf)


def collect_candidates(
    run_dirs=(), genes_files=(), top_k: int = 8, paper: bool = True, min_dist=1e-3
) -> list[dict]:
    """``[{"label", "source", "genes"}]``, duplicates (max |gene difference|
    below ``min_dist``) dropped.

    From each run folder: ``best.json`` (a sweep's per-member ``*/best.json``
    too) and the ``top_k`` of every checkpointed population by its stored 2-D
    fitness.
    """
    out: list[dict] = []

    def add(label, source, genes):
        genes = np.asarray(genes, np.float32)
        if genes.shape != (genome.N_GENES,) or not np.all(np.isfinite(genes)):
            return
        for c in out:
            if np.max(np.abs(c["genes"] - genes)) < min_dist:
                return
        out.append({"label": label, "source": source, "genes": genes})

    for rd in map(Path, run_dirs):
        for member, best in runfolder.best_files(rd):
            label = f"{rd.name}/{member}" if member else rd.name
            add(f"{label}:best", str(best), genome.load_genes(best))
        for name, genes, fit in _population(rd) if top_k else ():
            order = np.argsort(np.where(np.isfinite(fit), fit, np.inf))
            taken = 0
            for rank, i in enumerate(order):
                if taken >= top_k:
                    break
                n0 = len(out)
                label = f"{rd.name}{'/' + name if name else ''}:pop#{rank}"
                # The gait: the first 53 (feedback and command gains follow).
                add(label, str(rd / runfolder.CHECKPOINTS), genes[i][: genome.N_GENES])
                taken += len(out) > n0
    for gf in map(Path, genes_files):
        add(gf.stem, str(gf), genome.load_genes(gf))
    if paper:
        add("paper Table IV", "genome.paper_genome()", genome.paper_genome())
    return out


def random_walkers(
    n: int, seed: int = 0, min_forward: float = 0.1, config=None
) -> list[dict]:
    """Of ``n`` genomes drawn uniformly in the bounds, those that walk at
    least ``min_forward`` m forward in the scored part of a walk."""
    config = fitness.default_config() if config is None else config
    genes = genome.sample(jax.random.key(seed), n)
    fwd = np.asarray(walker2d.forward_distance(genes, config))
    keep = np.flatnonzero(fwd >= min_forward)
    return [
        {
            "label": f"random#{i}",
            "source": f"genome.sample(seed={seed})",
            "genes": np.asarray(genes[i]),
        }  # fmt: skip
        for i in keep
    ]


def time_to_fall(genes, seconds: float, physics: str = "c") -> np.ndarray:
    """Time (s) to the first fall of each of ``genes[N, 53]`` from the standing
    start, arms at 0 (``seconds`` if it does not fall), walked by the backend
    (``walk3d.c_first_fall`` or ``walk3d.mjx_walks``)."""
    if physics == "c":
        return walk3d.c_first_fall(genes, seconds)["first_fall_s"]
    if physics == "mjx":
        f, _ = walk3d.mjx_walks(seconds)
        genes = np.atleast_2d(np.asarray(genes, np.float32))
        return walk3d.evaluate_padded(f, genes, len(genes))["first_fall_s"]
    raise ConfigError(f"physics must be one of {PHYSICS}, got {physics!r}")


# -- statistics ------------------------------------------------------------------


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties sharing their mean rank."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        tie = x == v
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(a, b) -> float:
    """Spearman's rank correlation (NaN with fewer than 3 points or a
    constant input)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 3:
        return float("nan")
    ra, rb = _ranks(a), _ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


# -- the screening -----------------------------------------------------------------


def fitness_2d(genes, weights, config=None) -> tuple[np.ndarray, np.ndarray]:
    """2-D fitness ``[N]`` and terms ``[N, 6]`` under ``weights``."""
    params = fitness.default_params(weights=tuple(weights))
    res = fitness.evaluate_population(jnp.asarray(genes), config=config, params=params)
    return np.asarray(res.fitness), np.asarray(res.terms)


@dataclasses.dataclass(frozen=True)
class ScreenSettings:
    """What ``screen`` does: seconds simulated, MJX batch size, which
    physics (``PHYSICS``), and the walker settings of the 2-D fitness."""

    seconds: float = 5.0
    batch: int = 32
    physics: tuple[str, ...] = PHYSICS
    fitness_config: fitness.FitnessConfig = dataclasses.field(
        default_factory=fitness.default_config
    )

    def __post_init__(self):
        walk3d.n_steps(self.seconds)
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ConfigError(f"batch must be a positive integer, got {self.batch}")
        for p in self.physics:
            if p not in PHYSICS:
                raise ConfigError(f"physics must be among {PHYSICS}, got {p!r}")
        if not self.physics:
            raise ConfigError("physics: choose at least one of mjx, c")


def screen(candidates, settings: ScreenSettings, out_dir=None, log=None) -> dict:
    """Screen ``candidates`` (``collect_candidates`` rows) on the 3-D robot.

    Returns the record written to ``out_dir/screening.json`` (and the table to
    ``screening.md``) when ``out_dir`` is given: ``rows`` (one per candidate,
    ranked by C time to first fall, else MJX), ``spearman`` (per physics and
    weighting), and the settings.
    """
    if not candidates:
        raise ConfigError("nothing to screen: no candidate genomes")
    log = log or (lambda message: None)
    genes = np.stack([c["genes"] for c in candidates])
    cfg = settings.fitness_config
    f_paper, t_paper = fitness_2d(genes, fitness.PAPER_WEIGHTS, cfg)
    f_stable, _ = fitness_2d(genes, fitness.STABLE_WEIGHTS, cfg)
    fwd_2d = walker2d.forward_distance(genes, cfg)
    env_config = humanoid.default_config().replace(
        reading=cfg.reading, foot_clearance=cfg.foot_clearance,
        model_path=cfg.model or None, joint_map=cfg.joint_map or None,
    )  # fmt: skip
    results, wall = {}, {}
    if "mjx" in settings.physics:
        log(f"MJX: {len(genes)} genomes x {settings.seconds:g} s")
        t0 = time.time()
        f, _ = walk3d.mjx_walks(settings.seconds, env_config)
        results["mjx"] = walk3d.evaluate_padded(
            f, genes, min(settings.batch, len(genes))
        )
        wall["mjx"] = time.time() - t0
    if "c" in settings.physics:
        log(f"MuJoCo C: {len(genes)} genomes x {settings.seconds:g} s")
        t0 = time.time()
        results["c"] = walk3d.c_first_fall(genes, settings.seconds, env_config)
        wall["c"] = time.time() - t0
    rows = []
    for i, c in enumerate(candidates):
        row = {
            "label": c["label"],
            "source": c["source"],
            "fitness_2d_paper": float(f_paper[i]),
            "fitness_2d_stable": float(f_stable[i]),
            "terms_2d": dict(
                zip(fitness.TERM_NAMES, map(float, t_paper[i]), strict=True)
            ),
            "forward_2d_m": float(fwd_2d[i]),
        }
        for p, m in results.items():
            row[p] = {
                k: (int(v[i]) if k in ("falls", "fell") else float(v[i]))
                for k, v in m.items()
            }
        row["genes"] = c["genes"].tolist()
        rows.append(row)
    key = "c" if "c" in results else "mjx"
    rows.sort(key=lambda r: (-r[key]["first_fall_s"], -r[key]["forward_m"]))
    for rank, row in enumerate(rows):
        row["rank"] = rank + 1
    rho = {
        p: {
            w: spearman(
                [-r[f"fitness_2d_{w}"] for r in rows],
                [r[p]["first_fall_s"] for r in rows],
            )  # fmt: skip
            for w in ("paper", "stable")
        }
        for p in results
    }
    record = {
        "what": "3-D screening: arms at 0, standing start (beyond the paper)",
        "seconds": float(walk3d.n_steps(settings.seconds) * DT),
        "physics": list(results),
        "reading": cfg.reading,
        "foot_clearance": cfg.foot_clearance,
        "paper_weights": list(fitness.PAPER_WEIGHTS),
        "stable_weights": list(fitness.STABLE_WEIGHTS),
        "n_candidates": len(rows),
        "wall_s": {p: round(w, 1) for p, w in wall.items()},
        "spearman": rho,
        "rows": rows,
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "screening.json").write_text(json.dumps(record, indent=1) + "\n")
        (out / "screening.md").write_text(screening_table(record) + "\n")
    return record


def screening_table(record: dict, top: int | None = None) -> str:
    """The screening as markdown: the correlations, then one row per genome."""
    s = record["seconds"]
    phys = record["physics"]
    lines = [
        f"3-D screening, {s:g} s, arms at 0, standing start; reading "
        f"{record['reading']}; {record['n_candidates']} genomes.",
        "",
        "Spearman rank correlation of 2-D goodness (-fitness) with the time to "
        "the first fall:",
        "",
        "| physics | paper weights | stable weights |",
        "| --- | --- | --- |",
    ]
    for p in phys:
        r = record["spearman"][p]
        lines.append(f"| {p} | {r['paper']:+.2f} | {r['stable']:+.2f} |")
    head = (
        "| rank | genome | 2-D fitness (paper) | 2-D fitness (stable) | 2-D fwd (m) |"
    )
    sep = "| --- | --- | --- | --- | --- |"
    for p in phys:
        head += f" {p} first fall (s) | {p} fwd before fall (m) |"
        sep += " --- | --- |"
        if p == "mjx":
            head += f" mjx falls in {s:g} s |"
            sep += " --- |"
    lines += ["", head, sep]
    for r in record["rows"][:top]:
        line = (
            f"| {r['rank']} | {r['label']} | {r['fitness_2d_paper']:.4f} | "
            f"{r['fitness_2d_stable']:.4f} | {r['forward_2d_m']:+.3f} |"
        )
        for p in phys:
            line += f" {r[p]['first_fall_s']:.2f} | {r[p]['forward_m']:+.3f} |"
            if p == "mjx":
                line += f" {r[p]['falls']} |"
        lines.append(line)
    return "\n".join(lines)
