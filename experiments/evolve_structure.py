"""Section V.A: evolve the interconnection structure of the 12 neurons.

Runs the SSGA of Table III (Eq. 14) on the fitness of Eqs. (8)-(13) from
``experiments/evolve_structure.toml`` (the paper preset) and writes a run folder
with ``best.json`` and Figs. 6, 7, 8. ``main`` takes a budget so a test can run it
tiny::

    python experiments/evolve_structure.py --out runs/structure
    python experiments/evolve_structure.py --out /tmp/s --generations 300 \
        --population 100
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from cpgevo import jaxcache
from cpgevo.evolve import artifacts, config, evolution, runfolder

HERE = Path(__file__).resolve().parent
CONFIG = HERE / "evolve_structure.toml"


def main(
    out: str | os.PathLike,
    *,
    config_path: str | os.PathLike = CONFIG,
    generations: int | None = None,
    population: int | None = None,
    overrides: dict | None = None,
    progress: bool = True,
) -> Path:
    """Run (or, if ``out`` already holds one, resume) the experiment.

    Args:
        out: run folder.
        config_path: TOML config (default: evolve_structure.toml).
        generations, population: budget overrides.
        overrides: further ``{"section.key": value}`` overrides.

    Returns:
        The run folder.
    """
    cfg = config.load(config_path)
    cfg = config.with_overrides(
        cfg,
        **{
            "evolution.generations": generations,
            "evolution.population": population,
            **(overrides or {}),
        },
    )
    out = Path(out)
    if (out / runfolder.CONFIG_FILE).exists():
        result = evolution.resume(out, cfg=cfg, progress=progress)
    else:
        result = evolution.evolve(cfg, out, progress=progress)
    if result.status == "finished":
        print(artifacts.describe(out))
    return out


if __name__ == "__main__":
    jaxcache.setup()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs/structure", help="run folder")
    parser.add_argument("--config", default=str(CONFIG), help="TOML config")
    parser.add_argument("--generations", type=int, help="override generations")
    parser.add_argument("--population", type=int, help="override population")
    args = parser.parse_args()
    main(
        args.out,
        config_path=args.config,
        generations=args.generations,
        population=args.population,
    )
