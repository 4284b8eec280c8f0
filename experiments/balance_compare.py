"""The paper's Section V.B beside the balance settings beyond it.

Flags and printing around :mod:`cpgevo.analysis.balance_compare`: three gaits (Table IV
under the default reading, the paper preset's best, a quick run's best), each
walked by ``--robots`` robots for ``--seconds`` with perturbed starts, in five
settings (frozen, the paper's arm learner, a learner reaching arms + ankles +
hips, feedback only, feedback + learner). Writes ``comparison.md`` / ``.json``
and each run's ``balance`` outputs (Figs. 10-11) under ``--out``.

    python experiments/balance_compare.py --quick-run runs/quick0 --out runs/compare
    python experiments/balance_compare.py --quick-run runs/quick0 \
        --feedback-run runs/quick0-3d-fb --gaits feedback_best --out runs/compare_fb
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from cpgevo import jaxcache
from cpgevo.analysis import balance_compare as bc
from cpgevo.body import feedback
from cpgevo.cpg import genome

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_FEEDBACK = "roll:hip_roll:1"  # chosen from the sweep in docs/balance.md


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick-run", required=True, help="a quick run folder (best.json)")
    p.add_argument(
        "--feedback-run",
        help="a 3-D run that evolved feedback gains (its best.json): the gait "
        "'feedback_best', whose feedback settings use its own evolved gains",
    )
    p.add_argument(
        "--paper-best",
        default=str(ROOT / "tests" / "fixtures" / "walking_genome.json"),
        help="the paper preset's best genes (default: the tests' fixture)",
    )
    p.add_argument("--feedback", default=DEFAULT_FEEDBACK, help="cpgevo balance's SPEC")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--robots", type=int, default=8)
    p.add_argument("--init-noise", type=float, default=0.02)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--gaits", nargs="+", default=["table_iv", "paper_best", "quick_best"]
    )
    p.add_argument("--out", default="runs/compare")
    p.add_argument(
        "--sweep",
        nargs="+",
        metavar="SPEC",
        help="instead: feedback alone for each SPEC ('none' too) on each gait, "
        "--seconds each, a table of falls",
    )
    args = p.parse_args(argv)
    fb = feedback.parse(args.feedback)
    gaits = {
        "table_iv": ("Table IV (reading section3a)", "paper", fb),
        "paper_best": ("paper preset's best", args.paper_best, fb),
        "quick_best": ("quick run's best", str(Path(args.quick_run) / "best.json"), fb),
    }
    if args.feedback_run:
        best = str(Path(args.feedback_run) / "best.json")
        _, spec = genome.load_gait(best)
        if spec is None:
            raise SystemExit(f"--feedback-run: {best} has no evolved feedback")
        label = f"3-D run's best with its evolved feedback ({spec})"
        gaits["feedback_best"] = (label, best, feedback.parse(spec))
    unknown = [g for g in args.gaits if g not in gaits]
    if unknown:
        raise SystemExit(
            f"--gaits: unknown {', '.join(unknown)} (of {', '.join(gaits)})"
        )
    if args.sweep:
        for key in args.gaits:
            label, genes, _ = gaits[key]
            print(f"{label}, feedback alone, {args.robots} robots x {args.seconds} s")
            print("| feedback | falls (mean) | never fell | first fall, median (s) |")
            print("| --- | --- | --- | --- |")
            for r in bc.feedback_sweep(genes, args.sweep, args.seconds, args.robots,
                                       args.init_noise, args.seed):  # fmt: skip
                print(
                    f"| {r['feedback']} | {r['falls_mean']:.2f} | {r['never_fell']} "
                    f"| {r['first_fall_median_s']:.2f} |",
                    flush=True,
                )
        return 0
    results, t0 = {}, time.time()
    for key in args.gaits:
        label, genes, gait_fb = gaits[key]
        print(f"{label}: {genes}", file=sys.stderr)
        summaries = bc.run_gait(
            Path(args.out) / key, genes, gait_fb, args.seconds, args.robots,
            args.init_noise, args.seed, progress=True,
        )  # fmt: skip
        results[label] = bc.gait_stats(summaries)
    meta = {
        "feedback": {gaits[k][0]: gaits[k][2].describe() for k in args.gaits},
        "seconds": args.seconds, "robots": args.robots,
        "init_noise": args.init_noise, "seed": args.seed,
        "wall_s": round(time.time() - t0, 1),
    }  # fmt: skip
    bc.write(args.out, results, meta)
    print(bc.table(results))
    print(f"wall {meta['wall_s']} s; {args.out}/comparison.md")
    return 0


if __name__ == "__main__":
    jaxcache.setup()
    sys.exit(main())
