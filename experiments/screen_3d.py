"""Which of our gaits can walk in 3-D? Screening and a short 3-D refinement.

**Not the paper's pipeline.** The paper evolves the gait on the planar walker
only (Sections III-IV); this script asks how our 2-D-evolved genomes do on the
MJX humanoid, and then (step 2, an *extra*, labelled as such everywhere it is
reported) refines them with the SSGA using a fitness measured in MJX.

1. ``cpgevo.screen.screen`` (the package's screening, ``cpgevo screen``):
   candidate genomes (the ``best.json`` of run folders, the top-K of their
   checkpointed final populations, genes files, the paper's Table IV) walk in
   MJX for ``seconds`` with the arms held at 0, all in one vmapped rollout.
   Writes ``screening.json`` / ``screening.md``.
2. ``refine``: ``cpgevo.ssga`` (its pure ``init`` / ``generation``) with an
   MJX fitness (:func:`fitness_3d`), the population seeded with the screened
   candidates plus mutants, ``k`` children per generation evaluated as one
   vmapped MJX rollout. Writes ``refine.json`` (config, wall time, curve) and
   ``best_3d.json``.

Physics as ``cpgevo.humanoid`` has it: free-floating robot, no external force,
the env's fall thresholds, ``init_noise`` 0 (the rollouts are deterministic).

    python experiments/screen_3d.py --out runs/screen3d \
        --runs runs/paper runs/sweep3d --genes tests/fixtures/walking_genome.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo import genome, humanoid, jaxcache, screen, ssga
from cpgevo.oscillator import CONTROL_PERIOD_S
from cpgevo.screen import evaluate_padded, make_evaluator

DT = CONTROL_PERIOD_S
DESIRED_SPEED = 0.1  # m/s, the paper's desired walking speed (Table III)
DISTANCE_WEIGHT = 0.2  # of the forward term in fitness_3d


# The screening (candidates, MJX and MuJoCo C rollouts, the correlation) lives
# in cpgevo.screen (`cpgevo screen`); this script adds the 3-D refinement.


def robustness(genes, seconds: float, n: int, noise: float, seed: int = 0) -> dict:
    """The genome from ``n`` perturbed starts: ``init_noise = noise`` rad on
    every joint at each reset (the env's own option), arms at 0. Returns the
    per-robot metrics and their summary."""
    cfg = humanoid.default_config().replace(init_noise=float(noise))
    f, s = make_evaluator(seconds, cfg, keyed=True)
    g = jnp.tile(jnp.asarray(genes, jnp.float32), (n, 1))
    keys = jax.random.split(jax.random.key(seed), n)
    m = {k: np.asarray(v) for k, v in jax.device_get(f(g, keys)).items()}
    return {
        "seconds": s,
        "init_noise_rad": float(noise),
        "robots": n,
        "no_fall": int(np.sum(m["falls"] == 0)),
        "first_fall_s_median": float(np.median(m["first_fall_s"])),
        "first_fall_s_min": float(np.min(m["first_fall_s"])),
        "forward_m_mean": float(np.mean(m["forward_m"])),
        "forward_m_min": float(np.min(m["forward_m"])),
        "forward_m_max": float(np.max(m["forward_m"])),
        "per_robot": {k: v.tolist() for k, v in m.items()},
    }


def fitness_3d(metrics: dict, seconds: float) -> jax.Array:
    """The 3-D fitness, lower is better::

        -(t_first_fall / S) - 0.2 * clip(x_fwd / (0.1 m/s * S), -1, 1)

    Survival to the first fall dominates (a gait that never falls in S gets -1);
    the forward term (up to 0.2, reached walking the paper's 0.1 m/s before the
    first fall) breaks ties toward walking forward rather than marching in
    place, and is too small for a forward lunge-and-fall to pay: falling 0.5 s
    earlier costs more than any distance can give.
    """
    surv = metrics["first_fall_s"] / seconds
    fwd = jnp.clip(metrics["forward_m"] / (DESIRED_SPEED * seconds), -1.0, 1.0)
    return -surv - DISTANCE_WEIGHT * fwd


TERMS = ("first_fall_s", "falls", "forward_m", "distance_m", "lateral_m")


def _terms(metrics: dict):
    return jnp.stack([jnp.asarray(metrics[k], jnp.float32) for k in TERMS], -1)


# -- validation tables ------------------------------------------------------------


def _rank(rows):
    return sorted(rows, key=lambda r: (-r["first_fall_s"], r["falls"], -r["forward_m"]))


def validation_table(rows, seconds: float, top: int | None = None) -> str:
    lines = [
        f"| rank | genome | first fall (s) | falls in {seconds:g} s "
        "| mean time to fall (s) | forward before 1st fall (m) | distance (m) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows[:top]:
        lines.append(
            f"| {r['rank']} | {r['label']} | {r['first_fall_s']:.2f} | "
            f"{r['falls']} | {r['mean_time_to_fall_s']:.2f} | "
            f"{r['forward_m']:+.3f} | {r['distance_m']:+.3f} |"
        )
    return "\n".join(lines)


# -- 2. 3-D refinement (an extra: the paper's pipeline is 2-D only) ------------------


def refine(
    seeds: np.ndarray,
    out_dir,
    generations: int = 20,
    population: int = 64,
    children: int = 32,
    seconds: float = 4.0,
    sigma: float = 0.2,
    alpha: float = 0.1,
    beta: float = 0.1,
    seed: int = 0,
    evaluator=None,
    progress: bool = False,
) -> dict:
    """SSGA with the MJX fitness :func:`fitness_3d`.

    The population: the ``seeds`` (best first), then mutants of them
    (round-robin, Gaussian ``sigma`` on every gene, clipped to the bounds)
    up to ``population``; all evaluated in batches of ``children``. Then
    ``generations`` of ``ssga.generation`` with ``k = children``, each child
    batch one vmapped MJX rollout (one compiled shape for everything).
    ``alpha``/``beta``: Eq. (14)'s mutation scales (the paper's 0.01 suits
    30 000 generations; a 20-generation run needs larger steps).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    f, s = evaluator or make_evaluator(seconds)
    bounds = genome.GenomeBounds()
    low, high = jnp.asarray(bounds.low()), jnp.asarray(bounds.high())
    rng = np.random.default_rng(seed)
    seeds = np.asarray(seeds, np.float32)[:population]
    n_mut = population - len(seeds)
    parents = seeds[np.arange(n_mut) % len(seeds)]
    mutants = parents + sigma * rng.standard_normal(parents.shape).astype(np.float32)
    mutants = np.clip(mutants, bounds.low(), bounds.high())
    pop = np.concatenate([seeds, mutants]) if n_mut > 0 else seeds

    t0 = time.time()
    m = evaluate_padded(f, pop, children)
    fit0 = np.asarray(fitness_3d(m, s))
    terms0 = np.asarray(_terms(m))
    state = ssga.init(jax.random.key(seed), pop, fit0, terms0)
    cfg = ssga.SSGAConfig(
        n_generations=generations, n_children=children, alpha=alpha, beta=beta
    )

    # ssga.generation(state, evaluate, ...) is ask -> evaluate -> tell; it is
    # written out here so the MJX rollout stays its own compiled program (the
    # one the screening compiled) instead of being compiled again inside a
    # jitted generation. ask / tell are ssga's pure operators, jitted.
    ask = jax.jit(lambda st: ssga.ask(st, cfg, low, high))
    tell = jax.jit(ssga.tell)
    curve = [_curve_row(0, state, time.time() - t0)]
    for g in range(generations):
        kids, worst, state = ask(state)
        mm = f(kids)
        state = tell(state, kids, fitness_3d(mm, s), _terms(mm), worst)
        curve.append(_curve_row(g + 1, state, time.time() - t0))
        if progress:
            c = curve[-1]
            print(
                f"  gen {g + 1:3d}: best {c['best']:+.3f} (first fall "
                f"{c['best_first_fall_s']:.2f} s) mean {c['mean']:+.3f} "
                f"{c['wall_s']:6.1f} s",
                file=sys.stderr,
            )
    wall = time.time() - t0
    fit = np.asarray(state.fitness)
    order = np.argsort(fit)
    best = int(order[0])
    terms = np.asarray(state.terms)
    record = {
        "label": "3-D refinement (extra: not in the paper, whose GA is 2-D only)",
        "fitness": "-(first_fall_s / S) - 0.2 * clip(forward_m / (0.1 * S), -1, 1)",
        "seconds": s,
        "population": int(len(pop)),
        "children": children,
        "generations": generations,
        "evaluations": int(len(pop) + generations * children),
        "alpha": alpha,
        "beta": beta,
        "seed_sigma": sigma,
        "n_seeds": int(len(seeds)),
        "seed": seed,
        "wall_s": round(wall, 1),
        "curve": curve,
        "best": {
            "fitness_3d": float(fit[best]),
            **{k: float(terms[best, i]) for i, k in enumerate(TERMS)},
            "genes": np.asarray(state.genes[best]).tolist(),
        },
        "top": [
            {
                "fitness_3d": float(fit[i]),
                **{k: float(terms[i, j]) for j, k in enumerate(TERMS)},
                "genes": np.asarray(state.genes[i]).tolist(),
            }
            for i in order[: min(8, len(order))]
        ],
    }
    (out / "refine.json").write_text(json.dumps(record, indent=1) + "\n")
    (out / "best_3d.json").write_text(
        json.dumps({"genes": record["best"]["genes"], "fitness_3d": float(fit[best])})
        + "\n"
    )
    return record


def _curve_row(g, state, wall):
    fit = np.asarray(state.fitness)
    b = int(np.argmin(fit))
    t = np.asarray(state.terms[b])
    return {
        "generation": g,
        "best": float(fit[b]),
        "mean": float(np.mean(fit)),
        "best_first_fall_s": float(t[0]),
        "best_forward_m": float(t[2]),
        "wall_s": round(wall, 1),
    }


# -- 3. validation: the survivors over a longer horizon -----------------------------


def validate(entries, seconds: float, batch: int, out_dir, evaluator=None) -> list:
    """Walk ``entries`` (``[{"label", "genes"}]``) for ``seconds``, arms frozen;
    ranked rows written to ``out_dir/validation.json`` / ``validation.md``.

    The refinement's fitness sees only its horizon (a gait that survives it
    may fall just after); this is the check that it walks on."""
    out = Path(out_dir)
    f, s = evaluator or make_evaluator(seconds)
    genes = np.stack([np.asarray(e["genes"], np.float32) for e in entries])
    t0 = time.time()
    m = evaluate_padded(f, genes, batch)
    wall = time.time() - t0
    rows = []
    for i, e in enumerate(entries):
        row = {"label": e["label"], "source": e.get("source", "")}
        row.update({k: float(np.asarray(m[k])[i]) for k in m})
        row["falls"] = int(row["falls"])
        row["genes"] = genes[i].tolist()
        rows.append(row)
    rows = _rank(rows)
    for r, row in enumerate(rows):
        row["rank"] = r + 1
    record = {"seconds": s, "arms": "frozen at 0", "wall_s": round(wall, 1),
              "rows": rows}  # fmt: skip
    (out / "validation.json").write_text(json.dumps(record, indent=1) + "\n")
    (out / "validation.md").write_text(validation_table(rows, s) + "\n")
    return rows


# -- command line --------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/screen3d")
    p.add_argument("--runs", nargs="*", default=["runs/paper"])
    p.add_argument("--genes", nargs="*", default=["tests/fixtures/walking_genome.json"])
    p.add_argument("--top-k", type=int, default=8)
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--batch", type=int, default=32, help="robots per rollout = k")
    p.add_argument("--generations", type=int, default=20)
    p.add_argument("--population", type=int, default=64)
    p.add_argument("--n-seeds", type=int, default=16)
    p.add_argument("--alpha", type=float, default=0.1)
    p.add_argument("--beta", type=float, default=0.1)
    p.add_argument("--sigma", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-refine", action="store_true")
    p.add_argument("--validate-seconds", type=float, default=20.0)
    p.add_argument(
        "--robust-robots",
        type=int,
        default=32,
        help="perturbed starts of the validated best (0: skip)",
    )
    p.add_argument("--robust-noise", type=float, nargs="*", default=[0.01, 0.03])
    p.add_argument(
        "--validate-only", action="store_true",
        help="read screening.json / refine.json from --out and only validate",
    )  # fmt: skip
    a = p.parse_args(argv)
    jaxcache.setup()
    t0 = time.time()
    if a.validate_only:
        _validate_main(a)
        print(f"total {time.time() - t0:.1f} s wall", file=sys.stderr)
        return 0
    cands = screen.collect_candidates(a.runs, a.genes, a.top_k)
    print(f"{len(cands)} candidates", file=sys.stderr)
    ev = make_evaluator(a.seconds)
    settings = screen.ScreenSettings(a.seconds, a.batch, physics=("mjx",))
    record = screen.screen(cands, settings, a.out)
    rows = record["rows"]
    print(screen.screening_table(record, top=20))
    print(f"screening: {time.time() - t0:.1f} s wall", file=sys.stderr)
    if not a.no_refine:
        seeds = np.asarray([r["genes"] for r in rows[: a.n_seeds]], np.float32)
        rec = refine(
            seeds, a.out, a.generations, a.population, a.batch, a.seconds,
            a.sigma, a.alpha, a.beta, a.seed, ev, progress=True,
        )  # fmt: skip
        b = rec["best"]
        print(
            f"refinement: best first fall {b['first_fall_s']:.2f} s, forward "
            f"{b['forward_m']:+.3f} m, {rec['wall_s']} s wall",
            file=sys.stderr,
        )
    if a.validate_seconds > 0:
        _validate_main(a)
    print(f"total {time.time() - t0:.1f} s wall", file=sys.stderr)
    return 0


def _validate_main(a) -> None:
    """The refined top 8 and every screened genome that survived the
    screening horizon (plus the 2-D fixture and Table IV for reference)."""
    out = Path(a.out)
    scr = json.loads((out / "screening.json").read_text())
    entries = []
    ref = out / "refine.json"
    if ref.is_file():
        for i, r in enumerate(json.loads(ref.read_text())["top"]):
            entries.append({"label": f"refined#{i}", "source": "3-D refinement",
                            "genes": r["genes"]})  # fmt: skip
    keep = [r for r in scr["rows"] if r["mjx"]["falls"] == 0]
    keep += [r for r in scr["rows"]
             if r["label"] in ("walking_genome", "paper Table IV")]  # fmt: skip
    entries += keep
    ev = make_evaluator(a.validate_seconds)
    rows = validate(entries, a.validate_seconds, a.batch, out, ev)
    print(validation_table(rows, ev[1]))
    best = rows[0]
    (out / "best_validated.json").write_text(
        json.dumps(
            {
                "label": best["label"],
                "genes": best["genes"],
                "first_fall_s": best["first_fall_s"],
                "forward_m": best["forward_m"],
            }
        )
        + "\n"  # fmt: skip
    )
    if a.robust_robots > 0:
        recs = []
        for noise in a.robust_noise:
            r = robustness(best["genes"], a.validate_seconds, a.robust_robots, noise)
            recs.append(r)
            print(
                f"robustness {best['label']}, init_noise {noise} rad: "
                f"{r['no_fall']}/{r['robots']} no fall in {r['seconds']:g} s, "
                f"first fall median {r['first_fall_s_median']:.2f} s, forward "
                f"{r['forward_m_mean']:+.2f} m [{r['forward_m_min']:+.2f}, "
                f"{r['forward_m_max']:+.2f}]",
                file=sys.stderr,
            )
        (out / "robustness.json").write_text(json.dumps(recs, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(main())
