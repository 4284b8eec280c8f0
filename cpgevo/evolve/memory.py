"""How much host memory a run needs, checked before anything is written.

``check_memory`` compares an estimate of a run's (or a sweep's) peak host
memory, arithmetic on the array sizes, with what the machine has left
(``available_memory``), and refuses in one line a population that does not
fit, naming the largest that does; or, where the 3-D walks of one chunk
alone do not fit (``[physics] starts`` x ``seconds`` x ``children``), names
those settings instead.
"""

from __future__ import annotations

import os
from pathlib import Path

from cpgevo.errors import ConfigError
from cpgevo.evolve import config

# What a run holds per genome, measured once on XLA:CPU (the compiled programs'
# ``memory_analysis()``, N = 1000 and 8000, quick and paper presets: linear in
# N and independent of fitness.n_steps, since the walk's scan reduces as it
# goes). The initial evaluation (one batch of N, S x N in a sweep) needs about
# 1.83 kB of temporaries and 0.24 kB of outputs per genome; a chunk holds the
# state (genes, fitness, terms: 236 B per genome) about 5 times (its argument,
# result and temporaries, the host copy, the checkpoint being written). The
# peak RSS of `cpgevo evolve --preset quick` grew by 1.4 kB per genome from
# N = 2000 to 40000, so the estimate errs on the safe side.
EVAL_BYTES_PER_GENOME = 2100
STATE_COPIES = 5
RESERVE_BYTES = 512 * 2**20  # compiles, the interpreter, plots


def available_memory() -> int | None:
    """Bytes this process can still allocate on the host: ``MemAvailable`` of
    /proc/meminfo (else the physical memory), capped by a cgroup v2 limit;
    None where neither can be read."""
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, AttributeError):
            return None
    try:  # a container's limit, which MemAvailable does not show
        cg = Path("/sys/fs/cgroup")
        limit = (cg / "memory.max").read_text().strip()
        if limit != "max":
            used = int((cg / "memory.current").read_text())
            avail = min(avail, int(limit) - used)
    except (OSError, ValueError):
        pass
    return avail


# A 3-D walk's bytes per control step: observations and targets (float32),
# and MuJoCo C's controls, states and sensors (float64, two physics steps).
WALK3D_BYTES_PER_STEP = 1400


def _memory_need(cfg: config.RunConfig, n_runs: int, n: int) -> int:
    """Estimated peak bytes of a run (or sweep of ``n_runs``) of population n:
    the larger of the initial evaluation and a chunk."""
    state = (cfg.n_genes + 1 + len(cfg.term_names)) * 4  # genes, fitness, terms
    k = cfg.evolution.children
    if cfg.physics is not None and cfg.physics.three_d:
        # K walks of T steps per genome; the initial population is evaluated
        # k genomes at a time (evolution._initial_fn).
        per = cfg.physics.starts * cfg.physics.n_steps * WALK3D_BYTES_PER_STEP
        initial = min(n, k) * per + 2 * n * state
    else:
        per = EVAL_BYTES_PER_GENOME
        initial = n * (per + 2 * state)
    chunk = STATE_COPIES * n * state + k * per
    return n_runs * max(initial, chunk) + RESERVE_BYTES


def _walks_need(cfg: config.RunConfig, n_runs: int) -> int | None:
    """Bytes of the 3-D walks a chunk runs at once (``children`` genomes x K
    starts x T steps), which no population size changes; None when planar."""
    if cfg.physics is None or not cfg.physics.three_d:
        return None
    ph = cfg.physics
    per = ph.starts * ph.n_steps * WALK3D_BYTES_PER_STEP
    return n_runs * cfg.evolution.children * per


def _gib(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:,.1f} GiB"


def check_memory(cfg: config.RunConfig, n_runs: int = 1) -> None:
    """ConfigError (one line, the largest population that fits) when the run,
    or a sweep of ``n_runs`` runs, needs more host memory than is available.

    The estimate is arithmetic on the array sizes (nothing is allocated): see
    ``EVAL_BYTES_PER_GENOME`` and ``STATE_COPIES`` for where it comes from.
    """
    avail = available_memory()
    if avail is None:
        return
    n = cfg.evolution.population
    need = _memory_need(cfg, n_runs, n)
    if need <= avail:
        return
    runs = f" x {n_runs} runs" if n_runs > 1 else ""
    walks = _walks_need(cfg, n_runs)
    if walks is not None and walks + RESERVE_BYTES > avail:
        # The walks alone do not fit, whatever the population: name their size.
        ph, k = cfg.physics, cfg.evolution.children
        raise ConfigError(
            f"physics.starts = {ph.starts:,} x physics.seconds = {ph.seconds:g} "
            f"({ph.n_steps:,} steps) for {k:,} genomes at a time (evolution."
            f"children){runs} needs about {_gib(walks)} of memory for the 3-D "
            f"walks but this machine has {_gib(avail)} available; fewer starts, "
            "shorter walks or fewer children fit"
        )
    per_genome = _memory_need(cfg, n_runs, 1_000_000) - _memory_need(cfg, n_runs, 0)
    largest = int((avail - _memory_need(cfg, n_runs, 0)) / per_genome * 1e6)
    fits = (
        f"the largest population that fits{runs} is about {largest:,}"
        if largest >= 2
        else "not even a population of 2 fits"
    )
    raise ConfigError(
        f"evolution.population = {n:,}{runs} needs about {_gib(need)} of memory "
        f"(genes, fitness, terms and the evaluation's working set) but this "
        f"machine has {_gib(avail)} available; {fits}"
    )
