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

Writes steer_eval.json and steer_eval.md in --out (default RUN_DIR). With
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
import json
import sys
import time
from pathlib import Path

import numpy as np

from cpgevo.analysis import steer_run
from cpgevo.body import walk3d
from cpgevo.errors import ConfigError, CpgevoError

SPEEDS = (0.05, 0.10, 0.15, 0.20)
TURNS = (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3)
SPEED_TOL, TURN_TOL = 0.03, 0.1
PUSH_AT_S = 7.5  # s: --push's first push (the second 5 s window starts at 7 s)


def pushes(n: int, impulse: float) -> tuple | None:
    """``--push``: robot i pushed ``impulse`` N*s for 0.1 s at 7.5 s plus a
    tenth of a second per i mod 4 (the second window, four phases of a
    stride), to the left (+y, the world frame) for even i, right for odd;
    None without a push."""
    if impulse == 0:
        return None
    return tuple(
        walk3d.Disturbance(
            push=impulse,
            push_angle=np.pi / 2 if i % 2 == 0 else -np.pi / 2,
            push_start=PUSH_AT_S + 0.1 * (i % 4),
        )
        for i in range(n)
    )


def _group(gait, plan, seconds, starts, seed, impulse=0.0):
    trace = steer_run.walk(
        gait, plan, seconds, starts, 0.02, seed, keep_qpos=False,
        disturbances=pushes(starts, impulse),
    )  # fmt: skip
    m = steer_run.measure(trace, seconds)
    m["let_go"] = trace["speed_let_go"]
    return m


def _row(name, cmd, m, key, tol):
    robots = m["robots"]
    got, within = steer_run.windows_within(robots, key, tol)
    up = [r for r in robots if r["fell_s"] is None]
    return {
        "name": name,
        "command": cmd,
        "stay_up": len(up),
        "robots": len(robots),
        "windows": len(within),
        "within": int(sum(within)),
        "measured_mean": float(np.mean(got)) if got else None,
        "measured_min": float(np.min(got)) if got else None,
        "measured_max": float(np.max(got)) if got else None,
        "heading_drift_deg_max": max(
            (abs(r["heading_drift_deg"]) for r in up), default=None
        ),
        # robots the speed loop let go of (None: no speed loop)
        "speed_let_go": None if m["let_go"] is None else int(sum(m["let_go"])),
    }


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
    if not (np.isfinite(a.push) and 0 <= a.push <= 10):
        raise ConfigError(f"--push must be 0..10 N*s, got {a.push}")
    track = {
        "track_turn": not a.open_loop,
        "track_speed": not (a.open_loop or a.no_speed_loop),
        "speed_give_up": not a.no_give_up,
        "speed_take_back": not a.no_take_back,
    }
    t0 = time.perf_counter()
    gait = steer_run.load(a.run, fixed=a.fixed, prior=a.prior, v_ref=a.v_ref)
    out = Path(a.out or a.run)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for v in SPEEDS:
        plan = steer_run.Plan("fixed", speed=v, turn=0.0, **track)
        steer_run.check_plan(plan, gait)
        m = _group(gait, plan, a.seconds, a.starts, a.seed, a.push)
        rows.append(_row("speed", [v, 0.0], m, "speed", SPEED_TOL))
        print(rows[-1], file=sys.stderr, flush=True)
    for w in TURNS:
        plan = steer_run.Plan("fixed", speed=0.1, turn=w, **track)
        steer_run.check_plan(plan, gait)
        m = _group(gait, plan, a.seconds, a.starts, a.seed, a.push)
        rows.append(_row("turn", [0.1, w], m, "turn", TURN_TOL))
        print(rows[-1], file=sys.stderr, flush=True)
    plan = steer_run.Plan(
        "waypoints", speed=0.1, waypoints=steer_run.square(1.0), **track
    )
    trace = steer_run.walk(
        gait, plan, a.square_seconds, a.square_starts, 0.02, a.seed,
        keep_qpos=False, disturbances=pushes(a.square_starts, a.push),
    )  # fmt: skip
    sq = steer_run.measure(trace, a.square_seconds)
    square = {
        "closed": sq["summary"].get("closed"),
        "robots": len(sq["robots"]),
        "closest_m": [r["closest_m"] for r in sq["robots"]],
        "reached_s": [r["reached_s"] for r in sq["robots"]],
        "fell_s": [r["fell_s"] for r in sq["robots"]],
        "speed_let_go": trace["speed_let_go"],
    }
    rec = {
        "run": str(a.run),
        "seconds": a.seconds,
        "starts": a.starts,
        "seed": a.seed,
        "push_Ns": a.push,
        "gains": dict(zip(steer_run.GENE_NAMES, map(float, gait.K), strict=True)),
        "v_ref": gait.physics.command_v_ref,
        "loops": track,
        "rows": rows,
        "square": square,
        "wall_s": time.perf_counter() - t0,
    }
    (out / "steer_eval.json").write_text(json.dumps(rec, indent=1) + "\n")
    lines = [
        "| test | command (v, w) | stay up | windows within tol "
        "| measured mean (min..max) | heading drift max |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        mean = (
            "-"
            if r["measured_mean"] is None
            else f"{r['measured_mean']:+.3f} "
            f"({r['measured_min']:+.3f}..{r['measured_max']:+.3f})"
        )
        drift = (
            "-"
            if r["heading_drift_deg_max"] is None
            else f"{r['heading_drift_deg_max']:.0f} deg"
        )
        lines.append(
            f"| {r['name']} | {r['command'][0]:.2f}, {r['command'][1]:+.1f} | "
            f"{r['stay_up']}/{r['robots']} | {r['within']}/{r['windows']} | {mean} "
            f"| {drift} |"
        )
    worst = [max(c) for c in square["closest_m"]]
    lines.append("")
    lines.append(
        f"square 1 m at 0.1 m/s: closed by {square['closed']} of {square['robots']}; "
        f"worst closest approach per robot {', '.join(f'{x:.2f}' for x in worst)} m"
    )
    (out / "steer_eval.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"steer_eval: {rec['wall_s']:.0f} s; {out / 'steer_eval.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
