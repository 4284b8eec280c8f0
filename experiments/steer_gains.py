"""Tune a steering run's two speed gains by a grid, on training starts
(beyond the paper; docs/results.md, "Steering").

The evolution of ``experiments/steer.toml`` tunes the four command gains
for the commands sent as they are; from planar seed 0 it did not move them
from their prior (docs/results.md: the fitness's noise is larger than what
the gains change). This walks the run's gait in MuJoCo C (float64)
with ``cpgevo steer``'s loops on (the heading loop and the speed loop,
``cpgevo.analysis.steer_run``) at every pair of ``stride_per_speed`` x
``rate_per_speed`` on the grid (and of the turn gains ``stride_per_turn``
x ``yaw_per_turn`` with ``--asym`` / ``--yaw``; else they are kept), at the commands of
``steer_eval.py`` (0.05-0.20 m/s with no turn, -0.3..0.3 rad/s at 0.1
m/s: the speed loop runs in the turns too), from ``--starts`` perturbed
starts of the check's stream at ``--seed`` (7 by default: not
``steer_eval.py``'s 1, so the evaluation's starts stay unseen), and keeps
the pair with the most 5 s windows in tolerance (speed rows +-0.03 m/s,
turn rows +-0.1 rad/s) among those that keep at least 28 of 32 (the
target's share) of the robots up at every command; ties go to fewer falls,
then to the smaller gains.

    python experiments/steer_gains.py runs/steer_0 --out runs/steer_0_tuned
    python experiments/steer_eval.py runs/steer_0_tuned

Writes ``steer_gains.json`` (every pair's counts) and, in --out, a run
folder ``cpgevo steer`` and ``steer_eval.py`` read: the run's config.json
and its best.json with the chosen gains (``tuned`` says from where and
how; the evolution's snapshots dropped). Nothing is written when no pair
keeps enough robots up.

With ``--prior`` RUN is any 3-D run (a steering run or not) and the turn
gains are the hand-set ``command.GENE_START``'s; ``--v-ref V`` walks the
gait about the neutral speed V (a gait evolved at d_v = V). The folder
written is then a steering run's as ``cpgevo steer`` reads it: config.json
with ``commands`` on and ``command_v_ref``, best.json with the gains after
the gait's genes.

    python experiments/steer_gains.py runs/fast --prior --v-ref 0.2 \
        --stride 0,1,2 --rate 3,4,5 --out runs/fast_tuned
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

from cpgevo.analysis import steer_run, steer_targets
from cpgevo.cpg import command
from cpgevo.errors import ConfigError, CpgevoError
from cpgevo.evolve import artifacts, runfolder

STRIDE = (0.0, 0.5, 1.0, 1.5, 2.0)
RATE = (2.0, 3.0, 4.0)
UP_SHARE = 28 / 32  # the speed target's robots up, as a share


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers a,b,c: {text!r}") from None


def score(gait, K, starts: int, seed: int, seconds: float) -> dict:
    """One pair's counts over the targets' commands (``steer_targets``, loops on): the
    speed rows' windows within +-0.03 m/s, the turn rows' within +-0.1
    rad/s, and the robots up at each command."""
    g = dataclasses.replace(gait, K=np.asarray(K, np.float32))
    rows = [(v, w, key, tol) for _, v, w, key, tol in steer_targets.commands()]
    within = {"speed": 0, "turn": 0}
    windows = {"speed": 0, "turn": 0}
    up = []
    for v, w, key, tol in rows:
        plan = steer_run.Plan("fixed", speed=v, turn=w)
        m = steer_run.measure(
            steer_run.walk(g, plan, seconds, starts, 0.02, seed, keep_qpos=False),
            seconds,
        )
        ok = steer_run.windows_within(m["robots"], key, tol)[1]
        windows[key] += len(ok)
        within[key] += sum(ok)
        up.append(m["summary"]["stay_up"])
    return {
        "K": [float(x) for x in K],
        "within": within,
        "windows": windows,
        "stay_up": up,
        "robots": starts,
    }


def _total(r: dict) -> int:
    return r["within"]["speed"] + r["within"]["turn"]


def _describe(r: dict) -> str:
    w, n = r["within"], r["windows"]
    return (
        f"speed windows {w['speed']}/{n['speed']}, turn windows "
        f"{w['turn']}/{n['turn']} in tolerance"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a finished steering run folder")
    p.add_argument("--out", required=True, help="the tuned run folder to write")
    p.add_argument("--starts", type=int, default=16)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument(
        "--stride", type=_floats, default=STRIDE, help="stride_per_speed values, a,b,c"
    )
    p.add_argument(
        "--rate", type=_floats, default=RATE, help="rate_per_speed values, a,b,c"
    )
    p.add_argument(
        "--asym",
        type=_floats,
        help="stride_per_turn values, a,b,c (default: the run's; a negative "
        "first value as --asym=-1,1)",
    )
    p.add_argument(
        "--yaw", type=_floats, help="yaw_per_turn values, a,b,c (default: the run's)"
    )
    p.add_argument(
        "--prior",
        action="store_true",
        help="RUN is any 3-D run: the turn gains are command.GENE_START's",
    )
    p.add_argument(
        "--v-ref", type=float, help="m/s: the neutral speed command (steer_eval.py)"
    )
    a = p.parse_args(argv)
    try:
        return _run(a)
    except CpgevoError as err:
        print(f"steer_gains: {err}", file=sys.stderr)
        return 2


def _run(a) -> int:
    t0 = time.perf_counter()
    out = Path(a.out)
    if out.resolve() == Path(a.run).resolve():
        raise ConfigError("--out must be a new folder, not the run itself")
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out {out} exists and is not empty")
    if a.starts < 1:
        raise ConfigError("--starts must be >= 1")
    low, high = command.GAIN_MIN, command.GENE_MAX  # a hip yaw gain may be < 0
    grid = (("--stride", a.stride), ("--rate", a.rate), ("--asym", a.asym),
            ("--yaw", a.yaw))  # fmt: skip
    for i, (name, vals) in enumerate(grid):
        if vals is not None and not all(
            np.isfinite(x) and low[i] <= x <= high[i] for x in vals
        ):
            raise ConfigError(f"{name} values must be in [{low[i]:g}, {high[i]:g}]")
    gait = steer_run.load(a.run, prior=a.prior, v_ref=a.v_ref)
    a.asym = a.asym or (float(gait.K[2]),)
    a.yaw = a.yaw or (float(gait.K[3]),)
    rows = []
    for K in itertools.product(a.stride, a.rate, a.asym, a.yaw):
        rows.append(score(gait, list(K), a.starts, a.seed, a.seconds))
        r = rows[-1]
        print(
            f"stride {K[0]:g} rate {K[1]:g} asym {K[2]:g} yaw {K[3]:g}: "
            f"{_describe(r)}, up {r['stay_up']} of {a.starts}",
            flush=True,
        )
    ok = [r for r in rows if min(r["stay_up"]) >= UP_SHARE * a.starts]
    rec = {
        "run": str(a.run),
        "starts": a.starts,
        "seed": a.seed,
        "seconds": a.seconds,
        "rows": rows,
    }
    if not ok:
        print("steer_gains: no pair keeps enough robots up; nothing written")
        return 1
    best = max(ok, key=lambda r: (_total(r), sum(r["stay_up"]), [-x for x in r["K"]]))
    rec["chosen"] = best["K"]
    out.mkdir(parents=True, exist_ok=True)
    record = runfolder.read_record(Path(a.run))
    physics = record["config"].setdefault("physics", {})
    had_gains = bool(physics.get("commands"))
    physics["commands"] = True
    physics["command_v_ref"] = gait.physics.command_v_ref
    if best["K"][3] < gait.physics.command_yaw_min:  # a search from it keeps it
        physics["command_yaw_min"] = command.GAIN_MIN[3]
    runfolder.write_json(out / runfolder.CONFIG_FILE, record)
    data = json.loads(runfolder.best_file(a.run).read_text())
    if had_gains:
        data["genes"][-command.N_GENES :] = best["K"]
    else:
        data["genes"] = list(data["genes"]) + best["K"]
    data.update(artifacts.command_record(best["K"], gait.physics))
    data.pop("snapshots", None)
    data["tuned"] = {
        "from": str(a.run),
        "by": "experiments/steer_gains.py",
        "starts": a.starts,
        "seed": a.seed,
        "grid": dict(
            zip(command.GENE_NAMES, (a.stride, a.rate, a.asym, a.yaw), strict=True)
        ),  # fmt: skip
        "prior": a.prior,
        "v_ref": gait.physics.command_v_ref,
    }
    (out / runfolder.BEST_FILE).write_text(json.dumps(data, indent=1) + "\n")
    rec["wall_s"] = time.perf_counter() - t0
    (out / "steer_gains.json").write_text(json.dumps(rec, indent=1) + "\n")
    print(
        f"steer_gains: chose stride {best['K'][0]:g}, rate {best['K'][1]:g}, "
        f"asym {best['K'][2]:g}, yaw {best['K'][3]:g} ({_describe(best)}); {out} "
        f"({rec['wall_s']:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
