"""``cpgevo steer RUN_DIR --targets``: a steering gait against issue 23's
targets (beyond the paper).

MuJoCo C (float64), walks from unseen perturbed starts (``noise`` rad on
every joint, the check's stream from ``seed``), measured over
``steer_run.WINDOW_S`` windows after ``steer_run.SETTLE_S`` s
(:func:`steer_run.measure`):

1. speed: commands :data:`SPEEDS` m/s with no turn, ``starts`` walks each;
   windows within :data:`SPEED_TOL`, robots up, heading drift;
2. yaw rate: :data:`TURNS` rad/s at 0.1 m/s, ``starts`` walks each; windows
   within :data:`TURN_TOL`;
3. waypoints: a 1 m square to the left at 0.1 m/s from ``square_starts``
   starts (``square_seconds`` at most): each corner within
   ``steer_run.REACH``, closed without a fall.

The commands go through the plan's loops (``steer_run.Plan``: the heading
loop for the yaw rate, the speed loop on the CoM's speed) unless the
``loops`` switch them off. ``push`` (N*s) pushes every robot once, sideways
for 0.1 s, :data:`PUSH_AT_S` s into its walk plus a tenth of a second per
robot mod 4 (four phases of a stride), left and right in turn (the square's
walks too). Every command is checked against the run's evolved ranges
before anything is walked; :func:`write` puts the record (JSON) and its
table (Markdown) in a folder. ``experiments/steer_eval.py`` is the same
evaluation with the research switches (the fixed gait, the hand-set gains,
another neutral speed, the loops' variants).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cpgevo.analysis import steer_run
from cpgevo.body import walk3d
from cpgevo.errors import ConfigError

SPEEDS = (0.05, 0.10, 0.15, 0.20)  # m/s, no turn
TURNS = (-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3)  # rad/s at TURN_SPEED
TURN_SPEED = 0.1  # m/s during the yaw-rate rows and the square
SPEED_TOL, TURN_TOL = 0.03, 0.1  # m/s, rad/s: a window within it tracks
SQUARE_SIDE = 1.0  # m
PUSH_AT_S = 7.5  # s: the first push (the second 5 s window starts at 7 s)
MAX_PUSH = 10.0  # N*s
FILES = ("targets.json", "targets.md")


def commands() -> list[tuple[str, float, float, str, float]]:
    """The rows: ``(name, speed, yaw rate, measured key, tolerance)``."""
    rows = [("speed", v, 0.0, "speed", SPEED_TOL) for v in SPEEDS]
    return rows + [("turn", TURN_SPEED, w, "turn", TURN_TOL) for w in TURNS]


def pushes(n: int, impulse: float) -> tuple | None:
    """Robot i pushed ``impulse`` N*s for 0.1 s at :data:`PUSH_AT_S` plus a
    tenth of a second per i mod 4, to the left (+y, the world frame) for even
    i, right for odd; None without a push."""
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


def row_record(name: str, cmd, measured: dict, key: str, tol: float,
               let_go) -> dict:  # fmt: skip
    """One row's counts from :func:`steer_run.measure`'s ``measured``:
    robots up, windows within ``tol``, the measured ``key``'s mean and
    range, the heading drift of the robots up, how many the speed loop let go
    of (``let_go`` per robot; None: no speed loop)."""
    robots = measured["robots"]
    got, within = steer_run.windows_within(robots, key, tol)
    up = [r for r in robots if r["fell_s"] is None]
    return {
        "name": name,
        "command": [float(c) for c in cmd],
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
        "speed_let_go": None if let_go is None else int(sum(let_go)),
    }


def check(
    gait: steer_run.Gait,
    *,
    starts: int,
    square_starts: int,
    seconds: float,
    square_seconds: float,
    noise: float,
    push: float,
    loops: dict,
) -> list:
    """The plans of every row and the square, each command checked against
    the gait's evolved ranges and every number against its range
    (``ConfigError`` in one line): run before anything is walked."""
    for name, value, lo, hi in (
        ("--starts", starts, 1, 256),
        ("--square-starts", square_starts, 0, 256),
    ):
        ok = isinstance(value, int) and not isinstance(value, bool)
        if not (ok and lo <= value <= hi):
            raise ConfigError(
                f"{name} must be an integer in [{lo}, {hi}], got {value!r}"
            )
    for name, value, lo, hi in (
        ("--seconds", seconds, 1.0, 600.0),
        ("--square-seconds", square_seconds, 1.0, 600.0),
        ("--noise", noise, 0.0, 0.5),
        ("--push", push, 0.0, MAX_PUSH),
    ):
        if not (np.isfinite(value) and lo <= value <= hi):
            raise ConfigError(f"{name} must be in [{lo:g}, {hi:g}], got {value}")
    plans = []
    for _, v, w, _, _ in commands():
        plans.append(steer_run.Plan("fixed", speed=v, turn=w, **loops))
    plans.append(
        steer_run.Plan(
            "waypoints",
            speed=TURN_SPEED,
            waypoints=steer_run.square(SQUARE_SIDE),
            **loops,
        )
    )
    for plan in plans:
        steer_run.check_plan(plan, gait)
    return plans


def evaluate(
    gait: steer_run.Gait,
    *,
    starts: int = 32,
    square_starts: int = 8,
    seconds: float = 20.0,
    square_seconds: float = 90.0,
    noise: float = 0.02,
    seed: int = 1,
    push: float = 0.0,
    loops: dict | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Every row and the square (module docstring): the record
    :func:`write` writes. ``loops``: ``steer_run.Plan``'s ``track_turn``,
    ``track_speed``, ``speed_give_up``, ``speed_take_back`` (default: all
    on). ``log`` gets one line per row."""
    t0 = time.perf_counter()
    loops = dict(loops or {})
    plans = check(gait, starts=starts, square_starts=square_starts, seconds=seconds,
                  square_seconds=square_seconds, noise=noise, push=push,
                  loops=loops)  # fmt: skip
    rows = []
    for (name, v, w, key, tol), plan in zip(commands(), plans[:-1], strict=True):
        trace = steer_run.walk(
            gait, plan, seconds, starts, noise, seed, keep_qpos=False,
            disturbances=pushes(starts, push),
        )  # fmt: skip
        m = steer_run.measure(trace, seconds)
        rows.append(row_record(name, (v, w), m, key, tol, trace["speed_let_go"]))
        if log is not None:
            log(describe_row(rows[-1]))
    square = None
    if square_starts:
        trace = steer_run.walk(
            gait, plans[-1], square_seconds, square_starts, noise, seed,
            keep_qpos=False, disturbances=pushes(square_starts, push),
        )  # fmt: skip
        sq = steer_run.measure(trace, square_seconds)
        square = {
            "side_m": SQUARE_SIDE,
            "closed": sq["summary"].get("closed"),
            "robots": len(sq["robots"]),
            "closest_m": [r["closest_m"] for r in sq["robots"]],
            "reached_s": [r["reached_s"] for r in sq["robots"]],
            "fell_s": [r["fell_s"] for r in sq["robots"]],
            "speed_let_go": trace["speed_let_go"],
        }
    return {
        "robot": gait.label,
        "physics": "MuJoCo C (float64), arms at 0",
        "seconds": seconds,
        "square_seconds": square_seconds,
        "starts": starts,
        "joint_noise_rad": noise,
        "seed": seed,
        "push_Ns": push,
        "gains": dict(zip(steer_run.GENE_NAMES, map(float, gait.K), strict=True)),
        "v_ref": gait.physics.command_v_ref,
        "loops": {
            "track_turn": plans[0].track_turn,
            "track_speed": plans[0].track_speed,
            "speed_give_up": plans[0].speed_give_up,
            "speed_take_back": plans[0].speed_take_back,
        },
        "tolerance": {"speed": SPEED_TOL, "turn": TURN_TOL},
        "rows": rows,
        "square": square,
        "wall_s": time.perf_counter() - t0,
    }


def describe_row(r: dict) -> str:
    """One line of a row: command, robots up, windows within tolerance."""
    v, w = r["command"]
    mean = "" if r["measured_mean"] is None else f", mean {r['measured_mean']:+.3f}"
    return (
        f"{r['name']} {v:.2f} m/s, {w:+.1f} rad/s: {r['stay_up']}/{r['robots']} up, "
        f"{r['within']}/{r['windows']} windows within tolerance{mean}"
    )


def table(rec: dict) -> str:
    """The record as a Markdown table and the square's line."""
    lines = [
        "| test | command (v, w) | stay up | windows within tol "
        "| measured mean (min..max) | heading drift max |",
        "|---|---|---|---|---|---|",
    ]
    for r in rec["rows"]:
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
    sq = rec["square"]
    if sq is not None:
        worst = [max(c) for c in sq["closest_m"]]
        lines.append("")
        lines.append(
            f"square {sq['side_m']:g} m at {TURN_SPEED:g} m/s: closed by "
            f"{sq['closed']} of {sq['robots']}; worst closest approach per robot "
            f"{', '.join(f'{x:.2f}' for x in worst)} m"
        )
    return "\n".join(lines)


def write(rec: dict, out, files: tuple[str, str] = FILES) -> list[Path]:
    """The record as JSON and its :func:`table` as Markdown in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / files[0], out / files[1]]
    paths[0].write_text(json.dumps(rec, indent=1) + "\n")
    paths[1].write_text(table(rec) + "\n")
    return paths


def evaluate_run(
    run_dir,
    *,
    out=None,
    files: tuple[str, str] = FILES,
    fixed: bool = False,
    prior: bool = False,
    v_ref: float | None = None,
    model: str | None = None,
    joint_map: str | None = None,
    log: Callable[[str], None] | None = None,
    **kwargs,
) -> tuple[dict, list[Path]]:
    """Load a run's gait (``steer_run.load``: ``fixed``, ``prior``,
    ``v_ref``, another robot), check everything, :func:`evaluate` it
    (``kwargs``) and :func:`write` the record in ``out`` (default
    ``RUN_DIR/steer``). Nothing is walked or written before every input is
    checked."""
    gait = steer_run.load(run_dir, model, joint_map, fixed=fixed, prior=prior,
                          v_ref=v_ref)  # fmt: skip
    rec = {"run": str(Path(run_dir)), **evaluate(gait, log=log, **kwargs)}
    out = Path(run_dir) / "steer" if out is None else Path(out)
    return rec, write(rec, out, files)
