"""What a finished run leaves for a reader, and the summary of a run folder.

At the end of a run (or a resume of a finished one) the driver calls
``write_results`` with the final state's host arrays; it writes, per run::

    best.json         genes, W, mu, fitness, terms, generation, snapshots
    fig6_gen<g>.png   the best genome's walk at 1/3, 2/3 and the end (Fig. 6)
    fig7_structure.png, fig8_fitness.png

and for a sweep ``summary.json``, ``summary.md`` and ``tradeoff.png`` beside
its members. A figure that cannot be drawn is a warning, never a lost run.
``describe`` is ``cpgevo show``: progress, best and figures of a run or sweep.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from cpgevo.body import feedback
from cpgevo.cpg import genome
from cpgevo.errors import (
    CheckpointError,
    ConfigError,
    InputFileError,
    MissingPathError,
)
from cpgevo.evolve import checkpoint, halloffame
from cpgevo.evolve.runfolder import (
    BEST_FILE,
    CHECK_FILE,
    CHECKPOINTS,
    CONFIG_FILE,
    METRICS_FILE,
    STATUS_FILE,
    SUMMARY_FILE,
    Member,
    atomic_write,
    read_json,
    read_metrics,
    read_record,
    sweep_run_dict,
    write_json,
)
from cpgevo.planar import fitness, walker2d
from cpgevo.plots import evolution as plots
from cpgevo.plots.gait import plot_fig6


def write_results(
    run_dir: Path, members: list[Member], tree: dict, sweep, snaps, log
) -> None:
    """best.json, figures and (for a sweep) the summary, from the final state's
    host arrays (``evolution.state_to_tree``, batched for a sweep); ``snaps``
    are the generations of the snapshots (``evolution.snapshot_generations``)."""
    names = members[0].cfg.term_names
    summary = []
    for i, m in enumerate(members):
        one = {k: v[i] for k, v in tree.items()} if sweep else tree
        genes, fit_b, terms_b, hall = _chosen(one, names, log)
        gait_genes, fb, K = split_genes(genes, m.cfg.physics)
        W, mu = genome.decode(jnp.asarray(gait_genes))
        best = {
            "generation": int(one["generation"]),
            "fitness": fit_b,
            "terms": {n: float(v) for n, v in zip(names, terms_b, strict=True)},
            "genes": [float(g) for g in genes],
            **hall,
            "W": np.asarray(W).tolist(),
            "mu": np.asarray(mu).tolist(),
            **_feedback_record(fb, m.cfg.physics.n_feedback_genes),
            **command_record(K, m.cfg.physics),
            "robot": robot_record(m.cfg.fitness),
            "snapshots": [
                {
                    "generation": int(g),
                    "fitness": float(one["snap_fitness"][k]),
                    "genes": [float(x) for x in one["snap_genes"][k]],
                }
                for k, g in enumerate(snaps)
            ],
        }
        write_json(m.dir / BEST_FILE, best)
        if m.cfg.physics.three_d:
            _check_3d(m.dir, m.cfg, gait_genes, fb, log)
        if m.cfg.run.figures:
            _figures(m.dir, m.cfg, one, snaps, log, genes)
        summary.append(
            {"name": m.name, "fitness": best["fitness"], "terms": best["terms"]}
        )
    if sweep is not None:
        _write_summary(run_dir, sweep, summary, names, log)


def _chosen(one: dict, names, log):
    """``(genes, fitness, terms, record)`` of the genome best.json holds: the
    population's best on its last draw, or with a hall of fame
    (``physics.hall_of_fame``) the hall's best mean over the draws it was
    walked on; ``record`` is best.json's ``hall_of_fame`` key then (the
    draws, and the population's best on the last draw beside it)."""
    fit = one["fitness"]
    b = int(np.argmin(fit))
    order, means = halloffame.ranked(one.get("hof_fitness", []), one.get("hof_n", []))
    if not len(order):
        return one["genes"][b], float(fit[b]), one["terms"][b], {}
    n = one["hof_n"]
    h = int(order[0])
    record = {
        "hall_of_fame": {
            "draws": int(n[h]),
            "members": [
                {"draws": int(n[i]), "fitness": float(f)}
                for i, f in zip(order, means, strict=True)
            ],
            "last_draw_best": {
                "fitness": float(fit[b]),
                "terms": {k: float(v) for k, v in zip(names, one["terms"][b],
                                                       strict=True)},  # fmt: skip
                "genes": [float(g) for g in one["genes"][b]],
            },
        }
    }
    log(
        f"hall of fame: best.json is the best mean fitness {means[0]:.4g} over "
        f"{int(n[h])} draws (the population's best on the last draw alone: "
        f"{float(fit[b]):.4g})"
    )
    return one["hof_genes"][h], float(means[0]), one["hof_terms"][h] / n[h], record


def robot_record(fconfig) -> dict:
    """Which robot a gait is for (best.json's ``robot``): the model file and
    its joint map as the run named them (``""``: the package's robot, the
    model's own map)."""
    return {"model": fconfig.model, "joint_map": fconfig.joint_map}


def describe_check(c: dict) -> str:
    """One line of ``fitness3d.check_walk``'s result (``walk_check.json``)."""
    s, p = c["standing"], c["perturbed"]
    stand = (
        f"walks {s['seconds']:g} s at {s['forward_speed']:.3f} m/s"
        if not s["fell"]
        else f"falls at {s['first_fall_s']:.2f} s"
    )
    speeds = ""
    if p["stay_up"]:
        speeds = (
            f" (speed min {p['speed_up_min']:.3f}, median "
            f"{p['speed_up_median']:.3f} m/s)"
        )
    return (
        f"MuJoCo C check: from standing {stand}; {p['stay_up']} of {p['starts']} "
        f"perturbed starts ({p['joint_noise_rad']:g} rad) stay up {p['seconds']:g} s"
        + speeds
    )


def split_genes(genes, physics):
    """A run's genome -> ``(gait genes[53], feedback with its gains set,
    command gains[4] or None)`` (the layout: 53, feedback gains, command gains)."""
    from cpgevo.body import steer

    genes, K = steer.split(genes, physics)
    gait_genes, fb = feedback.split(genes, physics.feedback_config)
    return gait_genes, fb, K


def command_record(K, physics) -> dict:
    """best.json's command keys of a steering run (``cpgevo steer``)."""
    if K is None:
        return {}
    from cpgevo.cpg import command

    return {
        "command_genes": command.N_GENES,
        "commands": {
            **dict(zip(command.GENE_NAMES, map(float, K), strict=True)),
            "v_ref": physics.command_v_ref,
            "speed_range": list(physics.speed_range),
            "turn_range": list(physics.turn_range),
        },
    }


def _feedback_record(fb, n_evolved: int) -> dict:
    """best.json's feedback keys: the spec with the evolved gains set (what
    ``cpgevo balance`` walks with) and how many of the genes follow the 53."""
    if not fb.terms:
        return {}
    return {"feedback": fb.describe(), "feedback_genes": n_evolved}


def _check_3d(run_dir: Path, cfg, genes, fb, log) -> None:
    """A 3-D run's best in MuJoCo C beyond its horizon (``walk_check.json``),
    then with ``[run] check = "quick"`` or ``"full"`` the robustness report
    (``cpgevo check``, no video)."""
    from cpgevo.body import check as body_check
    from cpgevo.body import fitness3d

    try:
        check = fitness3d.check_walk(genes, cfg.fitness, fb=fb)
        write_json(run_dir / CHECK_FILE, check)
        log("cpgevo: " + describe_check(check))
    except Exception as err:  # a check must not lose a finished run
        log(f"cpgevo: warning: the MuJoCo C check of the best failed: {err}")
    if cfg.run.check == "walk":
        log(f"cpgevo: pushes, model errors, slopes: cpgevo check {run_dir}")
        return
    try:
        quick = cfg.run.check == "quick"
        c = body_check.run_check(genes, cfg.fitness, fb=fb, quick=quick, log=log)
        c["robot"] = robot_record(cfg.fitness)
        body_check.write(run_dir, c)
        log(body_check.summary(c))
    except Exception as err:  # as above: the run is kept
        log(f"cpgevo: warning: cpgevo check of the best failed: {err}")


def check_run(
    run_dir, *, log=print, video: bool = True, video_options: dict | None = None,
    model: str | None = None, joint_map: str | None = None, **options,
) -> tuple[dict, list[Path]]:  # fmt: skip
    """``cpgevo check``: a finished 3-D run's best (with its evolved feedback)
    through ``body.check.run_check`` (``options``: seconds, starts, seed,
    quick), written into the run folder; then, with ``video``, the video of
    it pushed (``body.check.push_video``, ``video_options``: seconds, size,
    fps), which adds ``video`` or ``video_error`` to the check and
    check.json. A sweep, a planar run or a run without best.json is a
    one-line error before anything is walked."""
    from cpgevo.body import check
    from cpgevo.evolve.runfolder import best_file, read_config

    run_dir = Path(run_dir)
    record, cfg = read_config(run_dir)
    if record["kind"] == "sweep":
        raise ConfigError(f"{run_dir} is a sweep: check one of its runs/<name>")
    if not cfg.physics.three_d:
        raise ConfigError(
            f"{run_dir} is a planar run: cpgevo check walks 3-D runs "
            '([physics] kind = "3d")'
        )
    best = best_file(run_dir)
    if best is None:
        raise MissingPathError(f"{run_dir} has no best.json (not finished)")
    data = read_json(best)
    genes = data.get("genes") if isinstance(data, dict) else None
    if not isinstance(genes, list):
        raise InputFileError(f"{best} has no genes")
    gait_genes, fb, _ = split_genes(genes, cfg.physics)
    fconfig = cfg.fitness
    if model is not None or joint_map is not None:
        fconfig = dataclasses.replace(
            fconfig, model=model or fconfig.model, joint_map=joint_map or ""
        )
        ours = (cfg.fitness.model, cfg.fitness.joint_map)
        if (fconfig.model, fconfig.joint_map) != ours:
            log(
                "cpgevo check: note: the gait was evolved for "
                f"{cfg.fitness.robot.label}; walking it on {fconfig.robot.label}"
            )
    c = check.run_check(gait_genes, fconfig, fb=fb, log=log, **options)
    c["robot"] = robot_record(fconfig)
    paths = check.write(run_dir, c)  # first: a failed video loses no report
    if video:
        log("cpgevo check: the video of the pushes")
        check.push_video(
            run_dir, c, gait_genes, fconfig, fb=fb, **(video_options or {})
        )
    return c, paths


def _figures(run_dir: Path, cfg, one: dict, snaps, log, best_genes) -> None:
    """Figs. 6, 7 (of ``best_genes``, best.json's) and 8; one that cannot be
    drawn is reported, not fatal."""
    rows = read_metrics(run_dir / METRICS_FILE)
    try:
        plots.plot_fitness(rows, run_dir / "fig8_fitness.png")
        if cfg.physics.three_d:
            plots.plot_fitness_3d(
                rows, run_dir / "fig8_3d.png", cfg.fitness_params.desired_speed
            )
        W, _ = genome.decode(jnp.asarray(best_genes[: genome.N_GENES]))
        plots.plot_structure(
            np.asarray(W),
            run_dir / "fig7_structure.png",
            title=f"best at generation {int(one['generation'])}",
        )
    except Exception as err:  # figures must not lose a finished run
        log(f"cpgevo: warning: could not draw Fig. 7 / Fig. 8: {err}")
    for k, g in enumerate(snaps):
        if float(one["snap_fitness"][k]) >= fitness.WORST_FITNESS:
            continue
        try:
            n_steps = cfg.fitness.warmup_steps + cfg.fitness.n_steps
            trace = walker2d.simulate_walk(
                jnp.asarray(one["snap_genes"][k][: genome.N_GENES]),
                n_steps=n_steps,
                osc=cfg.oscillator,
            )
            plot_fig6(trace, run_dir / f"fig6_gen{g}.png", title=f"generation {g}")
        except Exception as err:
            log(f"cpgevo: warning: Fig. 6 at generation {g} failed: {err}")


def _write_summary(out_dir: Path, sweep, summary, names, log) -> None:
    for row, r in zip(summary, sweep.runs, strict=True):
        row["fitness_params"] = sweep_run_dict(r)
    write_json(out_dir / SUMMARY_FILE, {"term_names": list(names), "runs": summary})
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
    atomic_write(out_dir / "summary.md", "\n".join(lines) + "\n")
    try:
        plots.plot_tradeoff(
            [r["name"] for r in summary],
            np.array([[r["terms"][n] for n in names] for r in summary]),
            names,
            out_dir / "tradeoff.png",
        )
    except Exception as err:
        log(f"cpgevo: warning: could not draw the trade-off plot: {err}")


# --- cpgevo show ------------------------------------------------------------------


def describe(run_dir: str | os.PathLike) -> str:
    """A human summary of a run or sweep folder: progress, best, figures."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG_FILE).is_file():
        if not run_dir.exists():
            raise MissingPathError(f"run folder not found: {run_dir}")
        raise MissingPathError(f"{run_dir} is not a run folder (no {CONFIG_FILE})")
    record = read_record(run_dir)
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
        summary = _read_part(run_dir / SUMMARY_FILE, _summary_lines, lines, rebuild)
        if summary is not None:
            lines += summary
            lines.append(
                f"summary: {run_dir / 'summary.md'}, {run_dir / 'tradeoff.png'}"
            )
        else:
            for r in record.get("runs", []):
                lines.append(f"  {r['name']}: {run_dir / 'runs' / r['name']}")
        return "\n".join(lines)
    best = _read_part(run_dir / BEST_FILE, _best_line, lines, rebuild)
    if best is not None:
        lines.append(best)
        lines.append(f"best genome: {run_dir / BEST_FILE}")
        check = _read_part(run_dir / CHECK_FILE, describe_check, lines, rebuild)
        if check is not None:
            lines.append(check)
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
        + (f"; feedback {best['feedback']}" if best.get("feedback") else "")
    )


def _summary_lines(summary: Any) -> list[str]:
    lines = []
    for r in summary["runs"]:
        terms = ", ".join(f"{k} {float(v):.4g}" for k, v in r["terms"].items())
        lines.append(f"  {r['name']}: best {float(r['fitness']):.6g} ({terms})")
    return lines


def _read_part(path: Path, parse, lines: list[str], rebuild: str):
    """``parse(json of path)``, None if the file is missing; a malformed one
    adds a line to ``lines`` saying how to rebuild it and gives None."""
    if not path.is_file():
        return None
    try:
        return parse(read_json(path))
    except _MALFORMED as err:
        lines.append(_unreadable(path, err, rebuild))
        return None


def _unreadable(path: Path, err: BaseException, rebuild: str) -> str:
    why = str(err) if isinstance(err, CheckpointError) else f"{path} is malformed"
    return f"{why}; `{rebuild}` rebuilds it from the latest checkpoint"
