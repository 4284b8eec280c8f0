"""What ``cpgevo connections`` runs: the genomes of run folders, genes files or
the paper, each with the fitness it was evolved with, through
``cpgevo.analysis.connections`` (ablation, pruning, structure across runs), written as
``connections.md`` / ``connections.json``, the pruned genomes and figures:
Fig. 7 by importance, the pruned network's Fig. 7 and Fig. 6, a heat map.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from cpgevo.analysis.connections import (
    DEFAULT_TOLERANCE,
    LAG_NAMES,
    N_CONNECTIONS,
    Ablation,
    Evaluation,
    Pruning,
    Structure,
    ablate,
    check_tolerance,
    concat_ablations,
    connection_labels,
    connection_pairs,
    present,
    prune,
    stack_params,
    structure,
    to_matrix,
)
from cpgevo.cpg import genome
from cpgevo.errors import CheckpointError, ConfigError, InputFileError, MissingPathError
from cpgevo.planar import fitness, walker2d


def _defaults():
    from cpgevo.cpg import oscillator

    return (
        fitness.default_params(),
        fitness.default_config(),
        oscillator.default_params(),
    )


# --- sources: genes files, the paper, run folders -------------------------------


@dataclasses.dataclass(frozen=True)
class Source:
    """Genomes to analyse with the fitness they were evolved with.

    ``genes[K, 53]`` best first; ``labels[K]``; ``config`` a FitnessConfig,
    ``params`` FitnessParams and ``osc`` OscillatorParams.
    """

    name: str
    genes: np.ndarray
    labels: list[str]
    config: Any
    params: Any
    osc: Any


def _on_robot(config, robot: dict | None):
    """The default fitness config on the robot ``robot`` (``model``,
    ``joint_map``; None: the package's robot)."""
    return config if not robot else dataclasses.replace(config, **robot)


def paper_source(robot: dict | None = None) -> Source:
    """The paper's Table IV genome with the default fitness (on ``robot``)."""
    params, config, osc = _defaults()
    config = _on_robot(config, robot)
    return Source("Table IV", genome.paper_genome()[None], ["Table IV"], config,
                  params, osc)  # fmt: skip


def genes_source(path, robot: dict | None = None) -> Source:
    """A genes file (``genome.load_genes``) with the default fitness (on
    ``robot``)."""
    params, config, osc = _defaults()
    config = _on_robot(config, robot)
    genes = genome.load_genes(path)
    return Source(str(path), genes[None], [str(path)], config, params, osc)


def _read_config(run_dir: Path) -> tuple[dict, Any]:
    from cpgevo.evolve import runfolder

    return runfolder.read_config(run_dir)


def _population(run_dir: Path):
    """``(genes[N, 53], fitness[N])`` of the newest good checkpoint of a run
    (a sweep member's slice of its sweep's, ``runfolder.read_population``), or
    None."""
    from cpgevo.evolve import runfolder

    pop = runfolder.read_population(run_dir)
    if pop is None:
        return None
    genes, fit = pop.genes, pop.fitness
    if genes.ndim != 2 or genes.shape[-1] != genome.N_GENES:
        # A sweep member's checkpoint is its sweep's: name the folder read.
        found = runfolder.sweep_member(run_dir)
        ckpt_dir = (run_dir if found is None else found[0]) / runfolder.CHECKPOINTS
        raise CheckpointError(f"{ckpt_dir}: unexpected genes shape {genes.shape}")
    return genes, fit


def _run_source(run_dir: Path, cfg, top_k: int | None) -> Source:
    from cpgevo.evolve import evolution, runfolder

    best = runfolder.best_file(run_dir)
    name = str(run_dir)
    if top_k is None and best is not None:
        genes, labels = genome.load_genes(best)[None], [name]
    else:
        pop = _population(run_dir)
        if pop is None and top_k is not None:
            raise MissingPathError(
                f"{run_dir} has no checkpoint (--top-k reads its final population)"
            )
        if pop is None:
            raise MissingPathError(f"{run_dir} has neither best.json nor a checkpoint")
        genes, fit = pop
        k = 1 if top_k is None else top_k
        if k > len(genes):
            raise ConfigError(
                f"--top-k {k} exceeds the population ({len(genes)}) of {run_dir}"
            )
        idx = np.argsort(fit, kind="stable")[:k]
        genes = genes[idx]
        labels = [name] if top_k is None else [f"{name}#{r + 1}" for r in range(k)]
    return Source(
        name,
        np.asarray(genes, np.float32),
        labels,
        cfg.fitness,
        evolution.fitness_params(cfg.fitness_params),
        cfg.oscillator,
    )


def load_sources(run_dir, top_k: int | None = None) -> list[Source]:
    """The genomes of a run folder, a sweep member, or every member of a sweep.

    Without ``top_k``: the run's ``best.json`` (else the best of its newest
    checkpoint). With ``top_k``: the best K of the newest checkpoint's
    population. Each with the run's own fitness config, params, oscillator.
    Raises ``MissingPathError`` / ``CheckpointError`` (config.json, checkpoint)
    / ``InputFileError`` / ``ConfigError``.
    """
    if top_k is not None and (isinstance(top_k, bool) or top_k < 1):
        raise ConfigError(f"--top-k must be >= 1, got {top_k}")
    run_dir = Path(run_dir)
    record, cfg = _read_config(run_dir)
    if record.get("kind") == "sweep":
        runs = record.get("runs")
        if not isinstance(runs, list) or not runs:
            raise InputFileError(f"{run_dir}: a sweep config.json without runs")
        sources = []
        for r in runs:
            member = run_dir / "runs" / str(r.get("name"))
            _, m_cfg = _read_config(member)
            sources.append(_run_source(member, m_cfg, top_k))
        return sources
    return [_run_source(run_dir, cfg, top_k)]


def collect_sources(
    dirs: Sequence = (),
    genes_files: Sequence = (),
    paper: bool = False,
    top_k: int | None = None,
    robot: dict | None = None,
) -> list[Source]:
    """Every genome ``cpgevo connections`` analyses, each read and checked
    before anything is computed or written: the run folders' (``load_sources``),
    the genes files', and the paper's (``paper``, or when nothing else is
    given). ``top_k`` needs a run folder (it reads the final population).
    ``robot`` (``model``, ``joint_map``) is the robot of the genes files and
    the paper's genome; a run folder's genomes walk on their run's robot."""
    if top_k is not None and (isinstance(top_k, bool) or top_k < 1):
        raise ConfigError(f"--top-k must be >= 1, got {top_k}")
    if top_k is not None and not dirs:
        raise ConfigError("--top-k needs a RUN_DIR (it reads the final population)")
    sources = [s for d in dirs for s in load_sources(d, top_k)]
    sources += [genes_source(path, robot) for path in genes_files]
    if paper or not sources:
        sources.append(paper_source(robot))
    return sources


def _group_key(src: Source):
    leaves = jax.tree.leaves(src.osc)
    return (
        src.config,
        jax.tree.structure(src.osc),
        tuple(np.asarray(x).tobytes() for x in leaves),
    )


def _grouped(sources: Sequence[Source], rows: Sequence[np.ndarray], fn):
    """Run ``fn(genes, params_batched, config, osc)`` once per group of sources
    that share a fitness config and oscillator; results in source order."""
    groups: dict[Any, list[int]] = {}
    for i, s in enumerate(sources):
        groups.setdefault(_group_key(s), []).append(i)
    out: list[Any] = [None] * len(sources)
    for idx in groups.values():
        genes = np.concatenate([rows[i] for i in idx])
        params = stack_params(
            [sources[i].params for i in idx for _ in range(len(rows[i]))]
        )
        result = fn(genes, params, sources[idx[0]].config, sources[idx[0]].osc)
        start = 0
        for i in idx:
            out[i] = (result, start, start + len(rows[i]))
            start += len(rows[i])
    return out


# --- the report ----------------------------------------------------------------


def _walk_dict(ev: Evaluation, i) -> dict:
    d = {
        "distance_m": float(ev.distance[i]),
        "steps": int(ev.steps[i]),
        "walks": bool(ev.walks[i]),
    }
    if ev.period is not None:
        d["period_s"] = _num(ev.period[i])
        d["lag"] = {n: _num(v) for n, v in zip(LAG_NAMES, ev.lags[i], strict=True)}
    return d


def _num(x) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None


def _fmt(x, spec=".3f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(float(x), spec)


def _walk_text(w: dict) -> str:
    lags = w.get("lag", {})
    lag = "/".join(_fmt(lags.get(n), ".2f") for n in LAG_NAMES)
    return (
        f"{w['distance_m']:+.3f} m, {w['steps']} steps, period "
        f"{_fmt(w.get('period_s'), '.2f')} s, lag {lag}"
    )


def genome_records(ab: Ablation, labels: Sequence[str]) -> list[dict]:
    """JSON records of an ablation, one per genome, connections by importance."""
    names, clabels = list(fitness.TERM_NAMES), connection_labels()
    pairs = connection_pairs()
    out = []
    for i, label in enumerate(labels):
        conns = []
        for g in np.nonzero(ab.present[i])[0]:
            conns.append(
                {
                    "gene": int(g) + 1,
                    "label": clabels[g],
                    "weights": pairs[g].tolist(),
                    "value": float(ab.genes[i, g]),
                    "importance": float(ab.importance[i, g]),
                    "relative_importance": float(ab.relative_importance[i, g]),
                    "fitness": float(ab.removed.fitness[i, g]),
                    "delta_terms": dict(
                        zip(names, map(float, ab.delta_terms[i, g]), strict=True)
                    ),
                    "walk": _walk_dict(ab.removed.take(i), g),
                }
            )
        conns.sort(key=lambda c: -c["importance"])
        out.append(
            {
                "label": label,
                "fitness": float(ab.full.fitness[i]),
                "terms": dict(zip(names, map(float, ab.full.terms[i]), strict=True)),
                "walk": _walk_dict(ab.full, i),
                "n_connections": int(ab.present[i].sum()),
                "genes": [float(x) for x in ab.genes[i]],
                "connections": conns,
            }
        )
    return out


def pruning_records(pr: Pruning, labels, fall=None) -> list[dict]:
    clabels = connection_labels()
    out = []
    for i, label in enumerate(labels):
        f0, f1 = float(pr.full.fitness[i]), float(pr.final.fitness[i])
        rec = {
            "label": label,
            "tolerance": pr.tolerance,
            "n_full": int(pr.n_full[i]),
            "n_pruned": int(pr.n_pruned[i]),
            "fitness_full": f0,
            "fitness_pruned": f1,
            "relative_change": (f1 - f0) / max(abs(f0), 1e-12),
            "walk_full": _walk_dict(pr.full, i),
            "walk_pruned": _walk_dict(pr.final, i),
            "removed": [
                {"gene": g + 1, "label": clabels[g], "fitness": f}
                for g, f in pr.order[i]
            ],
            "kept": [clabels[g] for g in np.nonzero(present(pr.pruned[i]))[0]],
            "genes_pruned": [float(x) for x in pr.pruned[i]],
        }
        if fall is not None:
            rec["fall_3d_s_full"] = _num(fall[0][i])
            rec["fall_3d_s_pruned"] = _num(fall[1][i])
        out.append(rec)
    return out


def structure_record(st: Structure) -> dict:
    clabels = connection_labels()
    paper = present(genome.paper_genome())
    return {
        "labels": st.labels,
        "walks": st.walks.tolist(),
        "tolerance": st.tolerance,
        "present": st.present.astype(int).tolist(),
        "relative_importance": st.relative_importance.tolist(),
        "connections": [
            {
                "gene": g + 1,
                "label": clabels[g],
                "frequency": float(st.frequency[g]),
                "mean_relative_importance": _num(st.mean_importance[g]),
                "table_iv": bool(paper[g]),
            }
            for g in range(N_CONNECTIONS)
        ],
        "shared": [g + 1 for g in st.shared],
        "core": [g + 1 for g in st.core],
        "core_in_table_iv": [g + 1 for g in st.core if paper[g]],
    }


def markdown(report: dict) -> str:
    """``connections.md`` from the JSON report."""
    names = report["term_names"]
    lines = ["# Connections", ""]
    lines.append(
        "Importance = fitness increase (Eq. 13, minimised) when the connection "
        "alone is removed (its weight gene set to 0); % of |fitness|. "
        "Walk: forward distance over the scored window, steps, hip-pitch period, "
        "right-behind-left lag of hip pitch/roll/knee (fraction of a period)."
    )
    for g in report["genomes"]:
        lines += [
            "",
            f"## {g['label']}",
            "",
            f"fitness {g['fitness']:.5f}, {g['n_connections']} connections; "
            f"walk: {_walk_text(g['walk'])}",
            "",
            "| connection | weight | importance | % | "
            + " | ".join(f"d {n}" for n in names)
            + " | walk without it |",
            "|" + " --- |" * (5 + len(names)),
        ]
        for c in g["connections"]:
            terms = " | ".join(f"{c['delta_terms'][n]:+.4f}" for n in names)
            walk = _walk_text(c["walk"]) + ("" if c["walk"]["walks"] else " (no walk)")
            lines.append(
                f"| {c['label']} | {c['value']:.2f} | {c['importance']:+.5f} | "
                f"{100 * c['relative_importance']:+.1f} | {terms} | {walk} |"
            )
    if report.get("pruning"):
        tol = 100 * report["pruning"][0]["tolerance"]
        screened = any("fall_3d_s_full" in p for p in report["pruning"])
        lines += [
            "",
            f"## Pruning (fitness within {tol:g} % of the full network's)",
            "",
            "| genome | connections | fitness full | pruned | change | "
            "walk full | walk pruned |"
            + (" 3-D first fall full / pruned (s) |" if screened else ""),
            "|" + " --- |" * (8 if screened else 7),
        ]
        for p in report["pruning"]:
            fall = ""
            if screened:
                fall = (
                    f" {_fmt(p.get('fall_3d_s_full'), '.2f')} / "
                    f"{_fmt(p.get('fall_3d_s_pruned'), '.2f')} |"
                )
            lines.append(
                f"| {p['label']} | {p['n_full']} -> {p['n_pruned']} | "
                f"{p['fitness_full']:.5f} | {p['fitness_pruned']:.5f} | "
                f"{100 * p['relative_change']:+.1f} % | {_walk_text(p['walk_full'])} "
                f"| {_walk_text(p['walk_pruned'])} |{fall}"
            )
        for p in report["pruning"]:
            lines += ["", f"{p['label']}: kept " + ", ".join(p["kept"])]
    st = report.get("across")
    if st:
        n = len(st["labels"])
        lines += [
            "",
            f"## Across {n} genomes",
            "",
            f"Walking: {sum(st['walks'])} of {n}. Shared by every walking gait: "
            + (", ".join(map(str, st["shared"])) or "none")
            + f". Core (removal costs > {100 * st['tolerance']:g} % in every "
            "walking gait): "
            + (", ".join(map(str, st["core"])) or "none")
            + "; of these in Table IV: "
            + (", ".join(map(str, st["core_in_table_iv"])) or "none")
            + ".",
            "",
            "| connection | present in | mean % where present | Table IV |",
            "| --- | --- | --- | --- |",
        ]
        for c in sorted(
            st["connections"],
            key=lambda c: (-c["frequency"], -(c["mean_relative_importance"] or 0)),
        ):
            if c["frequency"] == 0:
                continue
            mean = c["mean_relative_importance"]
            lines.append(
                f"| {c['label']} | {round(c['frequency'] * n)}/{n} | "
                f"{_fmt(None if mean is None else 100 * mean, '+.1f')} | "
                f"{'yes' if c['table_iv'] else ''} |"
            )
    return "\n".join(lines) + "\n"


def _write(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as err:
        raise ConfigError(f"cannot write {path}: {err.strerror}") from None


def _slug(label: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "_" for c in label)
    return keep.strip("_")[-60:] or "genome"


def time_to_fall_3d(genes: np.ndarray, seconds: float):
    """``cpgevo.analysis.screen.time_to_fall(genes[N, 53], seconds)``, or None when the
    3-D screening module is not available."""
    try:
        from cpgevo.analysis import screen

        fn = screen.time_to_fall
    except (ImportError, AttributeError):
        return None
    return np.asarray(fn(np.asarray(genes, np.float32), seconds), np.float64)


def analyse(
    sources: Sequence[Source],
    out_dir,
    tolerance: float = DEFAULT_TOLERANCE,
    *,
    prune_genomes: bool = True,
    screen_seconds: float | None = None,
    figures: bool = True,
    log: Callable[[str], None] = print,
) -> dict:
    """Ablation of every genome, pruning of each source's best, the structure
    across sources (or across a single source's K genomes), written to
    ``out_dir``: ``connections.json``, ``connections.md``, figures, and the
    pruned genomes as ``pruned_<name>.json``. Returns the JSON report.
    """
    tolerance = check_tolerance(tolerance)
    out_dir = Path(out_dir)
    labels = [lab for s in sources for lab in s.labels]

    def run_ablate(genes, params, config, osc):
        return ablate(genes, params, config, osc)

    parts = _grouped(sources, [s.genes for s in sources], run_ablate)
    ab = concat_ablations([_slice_ablation(r, a, b) for r, a, b in parts])
    report: dict[str, Any] = {
        "term_names": list(fitness.TERM_NAMES),
        "tolerance": tolerance,
        "genomes": genome_records(ab, labels),
    }
    bests = np.cumsum([0] + [len(s.genes) for s in sources])[:-1]
    pr = None
    if prune_genomes:

        def run_prune(genes, params, config, osc):
            return prune(genes, tolerance, params, config, osc)

        parts = _grouped(sources, [s.genes[:1] for s in sources], run_prune)
        prs = [_slice_pruning(r, a, b) for r, a, b in parts]
        pr = _concat_prunings(prs)
        fall = None
        if screen_seconds is not None:
            both = np.concatenate([pr.genes, pr.pruned])
            fall = time_to_fall_3d(both, screen_seconds)
            if fall is None:
                log(
                    "cpgevo: 3-D screening unavailable "
                    "(no cpgevo.analysis.screen); skipped"
                )
            else:
                fall = (fall[: len(pr.genes)], fall[len(pr.genes) :])
        report["pruning"] = pruning_records(pr, [s.labels[0] for s in sources], fall)
    rows = bests if len(sources) > 1 else np.arange(len(labels))
    st = None
    if len(rows) > 1:
        sub = _take_ablation(ab, rows)
        st = structure(sub, [labels[i] for i in rows], tolerance)
        report["across"] = structure_record(st)
    written = [out_dir / "connections.json", out_dir / "connections.md"]
    _write(written[0], json.dumps(report, indent=1) + "\n")
    _write(written[1], markdown(report))
    if pr is not None:
        for s, genes in zip(sources, pr.pruned, strict=True):
            path = out_dir / f"pruned_{_slug(s.name)}.json"
            _write(path, json.dumps({"genes": [float(x) for x in genes]}) + "\n")
            written.append(path)
    if figures:
        written += _figures(sources, ab, bests, pr, st, out_dir)
    report["files"] = [str(p) for p in written]
    return report


def _slice_ablation(ab: Ablation, a: int, b: int) -> Ablation:
    return _take_ablation(ab, np.arange(a, b))


def _take_ablation(ab: Ablation, idx) -> Ablation:
    return Ablation(ab.genes[idx], ab.present[idx], ab.full.take(idx),
                    ab.removed.take(idx))  # fmt: skip


def _slice_pruning(pr: Pruning, a: int, b: int) -> Pruning:
    s = slice(a, b)
    return dataclasses.replace(
        pr, genes=pr.genes[s], pruned=pr.pruned[s], limit=pr.limit[s],
        order=pr.order[s], full=pr.full.take(s), final=pr.final.take(s),
    )  # fmt: skip


def _concat_prunings(prs: Sequence[Pruning]) -> Pruning:
    cat = concat_ablations(
        [Ablation(p.genes, present(p.genes), p.full, p.final) for p in prs]
    )
    return Pruning(
        genes=cat.genes,
        pruned=np.concatenate([p.pruned for p in prs]),
        tolerance=prs[0].tolerance,
        limit=np.concatenate([p.limit for p in prs]),
        order=[o for p in prs for o in p.order],
        full=cat.full,
        final=cat.removed,
        rounds=max(p.rounds for p in prs),
    )


def _figures(sources, ab: Ablation, bests, pr, st, out_dir: Path) -> list[Path]:
    """Fig. 7 by importance per source's best; the pruned network's Fig. 7
    (by its own importance) and Fig. 6; the heat map across genomes."""
    from cpgevo.plots import connections as plots
    from cpgevo.plots.gait import plot_fig6

    paths = []
    for s, i in zip(sources, bests, strict=True):
        slug = _slug(s.name)
        W, _ = genome.decode(ab.genes[i])
        paths.append(
            plots.plot_importance(
                np.asarray(W),
                to_matrix(ab.importance[i]),
                out_dir / f"fig7_importance_{slug}.png",
                title=f"{s.labels[0]}: edge width by importance",
            )
        )
    if pr is not None:
        pab = concat_ablations(
            [
                _slice_ablation(r, a, b)
                for r, a, b in _grouped(
                    sources,
                    [p[None] for p in pr.pruned],
                    lambda g, p, c, o: ablate(g, p, c, o),
                )
            ]
        )
        for n, s in enumerate(sources):
            slug = _slug(s.name)
            W, _ = genome.decode(pr.pruned[n])
            paths.append(
                plots.plot_importance(
                    np.asarray(W),
                    to_matrix(pab.importance[n]),
                    out_dir / f"fig7_pruned_{slug}.png",
                    title=f"{s.labels[0]} pruned: {int(pr.n_pruned[n])} of "
                    f"{int(pr.n_full[n])} connections",
                )
            )
            total = s.config.warmup_steps + s.config.n_steps
            trace = walker2d.simulate_walk(
                pr.pruned[n], total, s.osc, settings=s.config.walk
            )
            paths.append(
                plot_fig6(
                    trace,
                    out_dir / f"fig6_pruned_{slug}.png",
                    title=f"pruned {s.labels[0]}: {int(pr.n_pruned[n])} connections",
                )
            )
    if st is not None:
        paths.append(
            plots.plot_heatmap(
                st.relative_importance,
                st.present,
                st.labels,
                [str(g + 1) for g in range(N_CONNECTIONS)],
                out_dir / "importance_heatmap.png",
            )
        )
    return paths


def summary(report: dict, most: int = 5) -> str:
    """A few lines of the report for the terminal."""
    lines = []
    for g in report["genomes"]:
        top = ", ".join(
            f"{c['gene']} ({100 * c['relative_importance']:+.0f} %)"
            for c in g["connections"][:most]
        )
        walks = g["walk"]["walks"]
        lines.append(
            f"{g['label']}: fitness {g['fitness']:.5f}, {g['n_connections']} "
            f"connections, walk {_walk_text(g['walk'])}"
            f"{'' if walks else ' (does not walk)'}"
        )
        stops = sum(not c["walk"]["walks"] for c in g["connections"])
        stop_text = (
            f"; removing {stops} of {g['n_connections']} alone stops the walk"
            if walks
            else ""
        )
        lines.append(f"  most important: {top or 'none'}{stop_text}")
    for p in report.get("pruning", []):
        line = (
            f"pruned {p['label']}: {p['n_full']} -> {p['n_pruned']} connections, "
            f"fitness {p['fitness_full']:.5f} -> {p['fitness_pruned']:.5f} "
            f"({100 * p['relative_change']:+.1f} %), walk "
            f"{_walk_text(p['walk_pruned'])}"
        )
        if "fall_3d_s_full" in p:
            line += (
                f"; 3-D first fall {_fmt(p['fall_3d_s_full'], '.2f')} s -> "
                f"{_fmt(p['fall_3d_s_pruned'], '.2f')} s"
            )
        lines.append(line)
    st = report.get("across")
    if st:
        lines.append(
            f"across {len(st['labels'])} genomes ({sum(st['walks'])} walk): shared "
            f"{st['shared'] or 'none'}, core {st['core'] or 'none'} "
            f"(in Table IV: {st['core_in_table_iv'] or 'none'})"
        )
    if report.get("files"):
        lines.append(f"report: {report['files'][1]}, {report['files'][0]}")
    return "\n".join(lines)
