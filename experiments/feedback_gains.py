"""Can feedback alone make a fixed gait walk in 3-D? (beyond the paper)

Random gains for the evolved terms of a feedback spec, the gait's 53 genes
held fixed: each draw is scored by the 3-D evaluator (``cpgevo.body.fitness3d``,
closed loop in MuJoCo C, the quick3d preset's 8 starts x 8 s), the best
printed. Draw 0 is every gain at 0 (the gait alone).

    python experiments/feedback_gains.py --genes runs/quick0/best.json --draws 256
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from cpgevo import jaxcache
from cpgevo.body import fitness3d, physics
from cpgevo.cpg import genome

SPEC = "roll:hip_roll:evolve,pitch:hip_pitch:evolve,contact:hip_pitch:evolve"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--genes", required=True, help="genes file or best.json")
    p.add_argument("--spec", default=SPEC, help="feedback spec, gains 'evolve'")
    p.add_argument("--draws", type=int, default=256)
    p.add_argument("--max-gain", type=float, default=2.0)
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--starts", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=16)
    args = p.parse_args(argv)
    gait = genome.load_genes(args.genes)
    ph = physics.PhysicsConfig(kind="3d", impl="c", seconds=args.seconds,
                               starts=args.starts, feedback=args.spec)  # fmt: skip
    e = ph.n_feedback_genes
    if e == 0:
        raise SystemExit("--spec has no 'evolve' gain")
    gains = np.random.default_rng(args.seed).uniform(0, args.max_gain, (args.draws, e))
    gains[0] = 0.0
    genes = np.concatenate([np.tile(gait, (args.draws, 1)), gains], 1)
    t0, rows = time.time(), []
    for i in range(0, args.draws, args.batch):
        m = fitness3d.walk_metrics(genes[i : i + args.batch].astype(np.float32), ph)
        rows += [dict(zip(m, v, strict=True)) for v in zip(*m.values(), strict=True)]
    names = [t.split(":")[0] for t in args.spec.split(",") if t.endswith("evolve")]
    print(f"{args.draws} draws x {args.starts} starts x {args.seconds:g} s in "
          f"{time.time() - t0:.0f} s; gains of {', '.join(names)}")  # fmt: skip
    print("| gains | fitness | starts up | survival (s) | forward speed (m/s) |")
    print("| --- | --- | --- | --- | --- |")
    order = sorted(range(args.draws), key=lambda i: rows[i]["fitness"])
    for i in [0] + [j for j in order[:10] if j != 0]:
        r = rows[i]
        print(
            f"| {', '.join(f'{g:.3f}' for g in gains[i])} | {r['fitness']:.3f} | "
            f"{r['upright_fraction'] * args.starts:.0f} of {args.starts} | "
            f"{r['survival_s']:.2f} | {r['forward_speed']:.3f} |"
        )
    up = sum(r["upright_fraction"] == 1.0 for r in rows)
    print(f"draws with every start up: {up} of {args.draws}")
    return 0


if __name__ == "__main__":
    jaxcache.setup()
    sys.exit(main())
