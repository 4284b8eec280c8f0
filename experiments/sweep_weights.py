"""A fitness-weight sweep: which weights of Eq. (13) give which gait?

Runs every ``[[sweep.runs]]`` entry of ``experiments/sweep_weights.toml`` as one
vmapped batch (one process), then prints the summary table: each member's best
genome in terms of the five fitness terms. ``main`` takes a budget so a test can
run it tiny::

    python experiments/sweep_weights.py --out runs/sweep
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from cpgevo import jaxcache
from cpgevo.evolve import config, evolution, runfolder

HERE = Path(__file__).resolve().parent
CONFIG = HERE / "sweep_weights.toml"


def main(
    out: str | os.PathLike,
    *,
    config_path: str | os.PathLike = CONFIG,
    generations: int | None = None,
    population: int | None = None,
    overrides: dict | None = None,
    progress: bool = True,
) -> Path:
    """Run (or resume) the sweep; returns the sweep folder."""
    sweep = config.load_sweep(config_path)
    base = config.with_overrides(
        sweep.base,
        **{
            "evolution.generations": generations,
            "evolution.population": population,
            **(overrides or {}),
        },
    )
    sweep = config.SweepConfig(base=base, runs=sweep.runs)
    out = Path(out)
    if (out / runfolder.CONFIG_FILE).exists():
        result = evolution.resume(out, cfg=base, progress=progress)
    else:
        result = evolution.run_sweep(sweep, out, progress=progress)
    if result.status == "finished":
        print((out / "summary.md").read_text())
    return out


if __name__ == "__main__":
    jaxcache.setup()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/sweep", help="sweep folder")
    parser.add_argument("--config", default=str(CONFIG), help="TOML sweep config")
    parser.add_argument("--generations", type=int, help="override generations")
    parser.add_argument("--population", type=int, help="override population")
    args = parser.parse_args()
    main(
        args.out,
        config_path=args.config,
        generations=args.generations,
        population=args.population,
    )
