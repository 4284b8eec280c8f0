"""A short 3-D refinement of screened gaits, and their validation (an extra).

**Not the paper's pipeline**, whose GA is 2-D only. After ``cpgevo.screen``:

1. ``refine``: ``cpgevo.ssga`` (its pure ``init`` / ``ask`` / ``tell``) with an
   MJX fitness (:func:`fitness_3d`: survival to the first fall, then forward
   progress), the population seeded with screened genomes plus mutants,
   ``k`` children per generation as one vmapped MJX rollout;
2. ``validate``: the survivors over a longer horizon;
3. ``robustness``: one genome from ``n`` perturbed starts (the env's own
   ``init_noise``).

``experiments/screen_3d.py`` is the command line around it.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo import genome, humanoid, ssga
from cpgevo.oscillator import CONTROL_PERIOD_S
from cpgevo.screen import evaluate_padded, make_evaluator

DT = CONTROL_PERIOD_S
DESIRED_SPEED = 0.1  # m/s, the paper's desired walking speed (Table III)
DISTANCE_WEIGHT = 0.2  # of the forward term in fitness_3d


# The screening (candidates, MJX and MuJoCo C rollouts, the correlation) lives
# in cpgevo.screen (`cpgevo screen`); this script adds the 3-D refinement.


def robustness(genes, seconds: float, n: int, noise: float, seed: int = 0,
               fb=None) -> dict:  # fmt: skip
    """The genome from ``n`` perturbed starts: ``init_noise = noise`` rad on
    every joint at each reset (the env's own option), arms at 0, with
    sensory feedback ``fb`` (a ``feedback.FeedbackConfig``, none if None).
    Returns the per-robot metrics and their summary."""
    cfg = humanoid.default_config().replace(init_noise=float(noise))
    if fb is not None:
        cfg = cfg.replace(feedback=fb)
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
