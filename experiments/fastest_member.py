"""The fastest robust gait of a finished 3-D sweep (beyond the paper;
docs/results.md, "Steering a fast gait").

Reads each member's ``walk_check.json`` (MuJoCo C, float64: 10 s from
standing, 32 unseen perturbed starts of 20 s at 0.02 rad) and prints the
member that walks fastest from standing among those that stay up from
standing and from at least ``--up`` of the perturbed starts (28 of 32 by
default: the steering target's share) and walk at least ``--min-speed``
from standing (0.05 m/s, the README's walking gait), with every member's
numbers on stderr. Exit 1 when no member qualifies, 2 on bad input.

    cpgevo sweep --config experiments/speed_sweep.toml --init-from runs/q1 \\
        --out runs/speed_sweep_1
    python experiments/fastest_member.py runs/speed_sweep_1   # e.g. runs/.../v020
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cpgevo.errors import ConfigError, CpgevoError, InputFileError, MissingPathError
from cpgevo.evolve import runfolder


def members(sweep_dir: Path) -> list[dict]:
    """Each member's check: name, folder, standing speed, fell, starts up."""
    runs = sweep_dir / "runs"
    if not runs.is_dir():
        raise MissingPathError(f"{sweep_dir} is not a finished sweep (no runs/)")
    out = []
    for d in sorted(p for p in runs.iterdir() if p.is_dir()):
        path = d / runfolder.CHECK_FILE
        if not path.exists():
            continue
        c = runfolder.read_json(path)
        try:
            out.append(
                {
                    "name": d.name,
                    "path": str(d),
                    "speed": float(c["standing"]["forward_speed"]),
                    "fell": bool(c["standing"]["fell"]),
                    "up": int(c["perturbed"]["stay_up"]),
                    "starts": int(c["perturbed"]["starts"]),
                }
            )
        except (KeyError, TypeError, ValueError):
            raise InputFileError(f"{path} is not a walk check of cpgevo") from None
    if not out:
        raise MissingPathError(f"{sweep_dir}: no member has a {runfolder.CHECK_FILE}")
    return out


def fastest(rows: list[dict], up: float, min_speed: float = 0.05) -> dict | None:
    """The fastest member standing up from standing and from ``up`` of 32
    perturbed starts (scaled to the check's count) that walks at least
    ``min_speed`` m/s from standing; None if none."""
    ok = [
        r
        for r in rows
        if not r["fell"]
        and r["up"] >= up / 32 * r["starts"]
        and r["speed"] >= min_speed
    ]
    return max(ok, key=lambda r: r["speed"], default=None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sweep", help="a finished 3-D sweep folder")
    p.add_argument("--up", type=float, default=28, help="starts up, of 32")
    p.add_argument(
        "--min-speed", type=float, default=0.05, help="m/s from standing, at least"
    )
    a = p.parse_args(argv)
    try:
        if not 0 <= a.up <= 32:
            raise ConfigError(f"--up must be 0..32, got {a.up}")
        if not -1 <= a.min_speed <= 1:
            raise ConfigError(f"--min-speed must be -1..1 m/s, got {a.min_speed}")
        rows = members(Path(a.sweep))
    except CpgevoError as err:
        print(f"fastest_member: {err}", file=sys.stderr)
        return 2
    for r in rows:
        print(json.dumps(r), file=sys.stderr)
    best = fastest(rows, a.up, a.min_speed)
    if best is None:
        print(
            f"fastest_member: no member keeps {a.up:g} of 32 up walking at least "
            f"{a.min_speed:g} m/s",
            file=sys.stderr,
        )
        return 1
    print(best["path"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
