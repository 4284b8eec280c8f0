"""Which of our gaits can walk in 3-D? Screening and a short 3-D refinement.

The command line around ``cpgevo.screen`` and ``cpgevo.refine3d``: arguments,
printing and the order of the steps.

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

import numpy as np

from cpgevo import jaxcache, screen
from cpgevo.refine3d import refine, robustness, validate, validation_table
from cpgevo.screen import make_evaluator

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
