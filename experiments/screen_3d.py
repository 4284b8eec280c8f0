"""Which of our gaits can walk in 3-D? Screening, then a short 3-D evolution.

A thin command line around ``cpgevo.analysis.screen`` and the driver
(``cpgevo.evolve.evolution.evolve``): arguments, printing and the order of the steps.

**Not the paper's pipeline.** The paper evolves the gait on the planar walker
only (Sections III-IV); this script asks how our 2-D-evolved genomes do on the
humanoid, and then (step 2, an *extra*, labelled as such everywhere it is
reported) evolves them further with the 3-D fitness (``cpgevo.body.fitness3d``).

1. ``cpgevo.analysis.screen.screen`` (``cpgevo screen``): candidate genomes (the
   ``best.json`` of run folders, the top-K of their checkpointed final
   populations, genes files, the paper's Table IV) walk for ``seconds`` with
   the arms held at 0, in MuJoCo C and/or MJX (``cpgevo.body.walk3d``). Writes
   ``screening.json`` / ``screening.md`` under ``--out``.
2. the driver with a 3-D ``[physics]`` config (the ``quick3d`` preset, or
   ``--config`` a TOML such as ``experiments/evolve_3d.toml``), its
   population seeded from a run folder (``--init-from``, by default the first
   of ``--runs``), as ``cpgevo evolve --init-from`` does. Writes the run folder
   ``--out/evolve`` (``best.json``, ``metrics.jsonl``, ``walk_check.json``).
3. optionally, the evolved best from perturbed starts in MJX
   (``walk3d.robustness``): ``robustness.json``.

    python experiments/screen_3d.py --out runs/screen3d \
        --runs runs/paper --genes tests/fixtures/walking_genome.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from cpgevo import jaxcache
from cpgevo.analysis import screen
from cpgevo.body import walk3d
from cpgevo.cpg import genome
from cpgevo.errors import ConfigError
from cpgevo.evolve import config, evolution


def main(argv=None, progress: bool = True) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/screen3d")
    p.add_argument("--runs", nargs="*", default=["runs/paper"])
    p.add_argument("--genes", nargs="*", default=["tests/fixtures/walking_genome.json"])
    p.add_argument("--top-k", type=int, default=8)
    p.add_argument("--seconds", type=float, default=4.0)
    p.add_argument("--batch", type=int, default=32, help="MJX robots per batch")
    p.add_argument("--physics", nargs="+", default=["c"], choices=screen.PHYSICS)
    p.add_argument("--no-evolve", action="store_true", help="screen only")
    p.add_argument("--config", help="a 3-D run's TOML (default: preset quick3d)")
    p.add_argument("--init-from", help="run folder seeding the 3-D population")
    p.add_argument("--generations", type=int, help="override evolution.generations")
    p.add_argument("--population", type=int, help="override evolution.population")
    p.add_argument("--seed", type=int, help="override evolution.seed")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="SECTION.KEY=JSON",
        help="more overrides of the run config, e.g. physics.seconds=2.0",
    )
    p.add_argument(
        "--robust-robots",
        type=int,
        default=0,
        help="MJX perturbed starts of the evolved best (0: skip)",
    )
    p.add_argument("--robust-seconds", type=float, default=20.0)
    p.add_argument("--robust-noise", type=float, nargs="*", default=[0.01, 0.03])
    a = p.parse_args(argv)
    jaxcache.setup()
    t0 = time.time()
    out = Path(a.out)
    screen.check_sources(a.runs, a.genes)
    cands = screen.collect_candidates(a.runs, a.genes, a.top_k)
    print(f"{len(cands)} candidates", file=sys.stderr)
    settings = screen.ScreenSettings(a.seconds, a.batch, physics=tuple(a.physics))
    record = screen.screen(cands, settings, out)
    print(screen.screening_table(record, top=20))
    print(f"screening: {time.time() - t0:.1f} s wall", file=sys.stderr)
    if a.no_evolve:
        return 0
    cfg = run_config(a)
    init_from = a.init_from or (a.runs[0] if a.runs else None)
    result = evolution.evolve(
        cfg, out / "evolve", init_from=init_from, progress=progress,
        log=lambda s: print(s, file=sys.stderr),
    )  # fmt: skip
    print(f"3-D evolution: {result.run_dir}", file=sys.stderr)
    if a.robust_robots > 0:
        genes, _ = genome.load_gait(out / "evolve" / "best.json")
        recs = []
        for noise in a.robust_noise:
            r = walk3d.robustness(genes, a.robust_seconds, a.robust_robots, noise)
            recs.append(r)
            print(
                f"robustness, init_noise {noise} rad: {r['no_fall']}/{r['robots']} "
                f"no fall in {r['seconds']:g} s, first fall median "
                f"{r['first_fall_s_median']:.2f} s",
                file=sys.stderr,
            )
        (out / "robustness.json").write_text(json.dumps(recs, indent=1) + "\n")
    print(f"total {time.time() - t0:.1f} s wall", file=sys.stderr)
    return 0


def run_config(a) -> config.RunConfig:
    """The 3-D run's config: ``--config`` or the ``quick3d`` preset, with the
    command line's overrides."""
    cfg = config.load(a.config) if a.config else config.preset("quick3d")
    changes: dict = {}
    for name, value in (("generations", a.generations),
                        ("population", a.population), ("seed", a.seed)):  # fmt: skip
        if value is not None:
            changes.setdefault("evolution", {})[name] = value
    for item in a.set:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        changes.setdefault(section, {})[name] = json.loads(value)
    cfg = config.from_dict(changes, base=cfg) if changes else cfg
    if not cfg.physics.three_d:
        raise ConfigError('screen_3d evolves a 3-D run: [physics] kind = "3d"')
    return cfg


if __name__ == "__main__":
    sys.exit(main())
