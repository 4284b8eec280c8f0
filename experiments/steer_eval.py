"""The steering targets of a steering run (docs/results.md, "Steering"; beyond
the paper): MuJoCo C (float64), 20 s walks from unseen perturbed starts
(0.02 rad on every joint, the check's stream), measured over 5 s windows
after 2 s of settling (cpgevo.analysis.steer_run).

1. speed: commands 0.05, 0.10, 0.15, 0.20 m/s (no turn), 32 starts each;
   within +-0.03 m/s, stays up, heading drift;
2. yaw rate: -0.3 .. +0.3 rad/s in 0.1 steps at 0.1 m/s, 32 starts each;
   within +-0.1 rad/s;
3. waypoints: a 1 m square to the left at 0.1 m/s from 8 starts (90 s at
   most): each corner within 0.15 m, closed without a fall.

    python experiments/steer_eval.py runs/steer_0 [--starts 32] [--out DIR]

The evaluation is ``cpgevo steer RUN_DIR --targets``
(cpgevo/analysis/steer_targets.py); this script adds the research switches
and writes steer_eval.json and steer_eval.md in --out (default RUN_DIR). With
--fixed, RUN is any 3-D run and its gait walks with every command gain at 0
(the fixed gait: one speed, one direction), for comparison. The commands
go through ``cpgevo steer``'s loops (the heading loop for the yaw rate, the
speed loop on the CoM's speed: ``cpgevo.body.steer.track_rate``,
``SpeedTracker``) unless --open-loop (both off) or --no-speed-loop;
--no-give-up keeps the speed loop on a gait that does not answer (the loop
before 2026-12-21); --no-take-back never takes back a robot it let go of
whose speed then crosses the command (the loop of 2026-12-21). --push P
pushes every robot once, P N*s sideways for 0.1 s
7.5-7.8 s into each walk (left and right in turn; the square's walks too).
"""

from __future__ import annotations

import argparse
import sys

from cpgevo.analysis import steer_targets
from cpgevo.errors import CpgevoError

SPEEDS, TURNS = steer_targets.SPEEDS, steer_targets.TURNS
SPEED_TOL, TURN_TOL = steer_targets.SPEED_TOL, steer_targets.TURN_TOL
FILES = ("steer_eval.json", "steer_eval.md")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a finished steering run folder")
    p.add_argument("--starts", type=int, default=32)
    p.add_argument("--square-starts", type=int, default=8)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--square-seconds", type=float, default=90.0)
    p.add_argument("--out")
    p.add_argument(
        "--fixed",
        action="store_true",
        help="RUN's gait with its command gains at 0 (any 3-D run): "
        "the fixed gait, for comparison",
    )
    p.add_argument(
        "--prior",
        action="store_true",
        help="RUN's gait with the hand-set command gains (command.GENE_START, "
        "any 3-D run): steering without a steering run",
    )
    p.add_argument(
        "--v-ref",
        type=float,
        help="m/s: the neutral speed command (default: the run's "
        "command_v_ref, 0.1): a gait evolved at another d_v steers about it",
    )
    p.add_argument(
        "--open-loop",
        action="store_true",
        help="send the commands as they are (no heading or speed loop)",
    )
    p.add_argument(
        "--no-speed-loop",
        action="store_true",
        help="the heading loop only: send the speed commands as they are",
    )
    p.add_argument(
        "--push",
        type=float,
        default=0.0,
        help="N*s: push every robot once, sideways, 7.5-7.8 s into each walk "
        "(left and right in turn; 0: no push)",
    )
    p.add_argument(
        "--no-give-up",
        action="store_true",
        help="the speed loop never lets go of a gait that does not answer "
        "(the loop before 2026-12-21)",
    )
    p.add_argument(
        "--no-take-back",
        action="store_true",
        help="a robot the speed loop let go of stays let go until the command "
        "changes, even once its speed crosses the command (the loop of "
        "2026-12-21)",
    )
    a = p.parse_args(argv)
    try:
        return _run(a)
    except CpgevoError as err:
        print(f"steer_eval: {err}", file=sys.stderr)
        return 2


def _run(a) -> int:
    loops = {
        "track_turn": not a.open_loop,
        "track_speed": not (a.open_loop or a.no_speed_loop),
        "speed_give_up": not a.no_give_up,
        "speed_take_back": not a.no_take_back,
    }
    rec, paths = steer_targets.evaluate_run(
        a.run, out=a.out or a.run, files=FILES, fixed=a.fixed, prior=a.prior,
        v_ref=a.v_ref, starts=a.starts, square_starts=a.square_starts,
        seconds=a.seconds, square_seconds=a.square_seconds, seed=a.seed,
        push=a.push, loops=loops, log=lambda line: print(line, file=sys.stderr),
    )  # fmt: skip
    print(steer_targets.table(rec))
    print(f"steer_eval: {rec['wall_s']:.0f} s; {paths[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
