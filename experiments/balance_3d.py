"""Section V.B: the evolved gait in 3-D, with and without the arm learner.

Flags and printing around :func:`cpgevo.analysis.balance_run.run_balance` (the same
experiment as ``cpgevo balance``): the MJX humanoid walks with the oscillator's
legs while the arm-balance network of Eqs. (15)-(20) learns online, beside a
frozen baseline. What it measures and writes into ``--out`` (summary.json,
Figs. 10 and 11, rollout.npz, video.mp4) is described in
``cpgevo/analysis/balance_run.py`` and docs/balance.md.

    python experiments/balance_3d.py --out runs/balance --seconds 60 --robots 2
"""

from __future__ import annotations

import argparse
import sys

from cpgevo import jaxcache
from cpgevo.analysis.balance_run import format_summary, run_balance


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--genes", help="JSON genes file")
    src.add_argument("--paper", action="store_true", help="Table IV (default)")
    src.add_argument("--run", help="a cpgevo evolve run folder (its best.json)")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--robots", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/balance")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--devices", type=int, default=0, help="0 = all local devices")
    args = p.parse_args(argv)
    summary = run_balance(
        args.out, genes=args.genes, run_dir=args.run, seconds=args.seconds,
        robots=args.robots, seed=args.seed, baseline=not args.no_baseline,
        video=not args.no_video, progress=True, devices=args.devices,
    )  # fmt: skip
    print(format_summary(summary))
    return 0


if __name__ == "__main__":
    jaxcache.setup()
    sys.exit(main())
