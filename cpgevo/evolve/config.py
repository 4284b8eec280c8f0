"""Run configuration: presets, TOML loading, validation, and config diffs.

A run is described by one frozen, hashable :class:`RunConfig` (Table III's SSGA
settings, the gene bounds, the fitness of Eqs. 8-13 with its weights, the
oscillator of Table II, the seed and the checkpoint cadence). It is written to a
run folder's ``config.json`` and compared on resume.

TOML layout (every section and key optional; values override the preset)::

    preset = "quick"            # paper | quick | quick_restart | fast | ...
    [evolution]                 # population, generations, children, alpha, ...
    [run]                       # checkpoint_every, keep_checkpoints, chunk, ...
    [bounds]                    # weight_min, weight_max, gain_min, gain_max
    [fitness]                   # cpgevo.planar.fitness.FitnessConfig fields
    [fitness_params]            # cpgevo.planar.fitness.FitnessWeights fields
    [oscillator]                # cpgevo.cpg.oscillator.OscillatorParams fields
    [physics]                   # cpgevo.body.physics.PhysicsConfig: planar | 3d
    [[sweep.runs]]              # sweeps only: name + fitness_params overrides

Every value is validated before anything is compiled: unknown keys (with the
closest valid key), types, ranges and cross-field rules. Errors raise
:class:`~cpgevo.errors.ConfigError` (a ``ValueError``) naming the field, or
:class:`~cpgevo.errors.InputFileError` / :class:`~cpgevo.errors.MissingPathError`
for the file itself. Nothing here imports JAX at module import time.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cpgevo.errors import ConfigError, InputFileError, MissingPathError

PRESETS = ("paper", "quick", "quick_restart", "fast", "quick3d", "cma3d")
N_TERMS = 6  # cpgevo.planar.fitness.TERM_NAMES: Eq. (13)'s five and the ZMP term


def __getattr__(name: str):
    # ``config.FitnessWeights`` is the fitness's own class, imported only when
    # asked for: this module does not import JAX when it is imported.
    if name == "FitnessWeights":
        from cpgevo.planar import fitness

        return fitness.FitnessWeights
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclasses.dataclass(frozen=True)
class EvolutionConfig:
    """The search: the SSGA's settings (Table III) or an evolution strategy.

    Attributes:
        strategy: ``"ssga"`` (default), the paper's SSGA of Eq. (14); or one
            of evosax's, beyond the paper: ``"cma_es"``, ``"sep_cma_es"``,
            ``"snes"``, ``"open_es"`` (``cpgevo.evolve.strategy``;
            docs/evolution.md, "Evolution strategies"). A strategy asks
            ``children`` candidates per generation (>= 2; even for
            ``open_es``) and keeps the ``population`` best evaluated so far;
            alpha, beta and r_max are the SSGA's only.
        population: N_ind, individuals (>= 2).
        generations: N_gen, generations of the run (>= 1); also the annealing
            horizon of Eq. (14).
        children: k, children per generation (1 = the paper's SSGA), at most
            population - 1 so the best always survives.
        alpha, beta: mutation scales of Eq. (14).
        r_max: upper bound of the crossover threshold r (0.5 in the paper).
        seed: PRNG seed of the run.
        speculative: with children = 1, make and walk the children of the
            coming generations as one batch and keep them while they are the
            sequential run's (docs/evolution.md, "Speculative k = 1"): 2.5-4x
            faster. On by default since 2026-12-21. Exact for a
            batch-independent fitness; the planar walker's in-loop k = 1 walk
            rounds the ZMP term's last bit differently, so off reproduces the
            runs made before (a config.json without the key is off). No effect
            with children > 1, a strategy, in a sweep or a 3-D run.
        speculative_batch: B, children per speculative batch (>= 1; at most
            ``run.chunk`` of them are used).
        sigma: a strategy's initial step size, in units of each gene's range
            (the search runs in genes normalised to [0, 1]); > 0. Not used by
            the SSGA.
        restart_below: restarts (beyond the paper; 0, the default, for
            none), in [0, 1] (docs/evolution.md, "Restarts"). A 3-D run: at
            the start of each block of fresh draws (``[physics]
            redraw_every``) a run whose best walks slower than this fraction
            of ``fitness_params.desired_speed`` on its draw, ``restart_after``
            generations or more since the strategy began, starts the strategy
            afresh with step size ``restart_sigma``; the archive stays; needs
            fresh draws and a strategy whose step size adapts (not ``ssga``
            or ``open_es``). A planar run (any search): at each multiple of
            ``restart_after`` generations a run whose best's mean |d_v -
            speed| is at least ``1 - restart_below`` of d_v (it barely walks
            in the plane) starts from a new random population, its generation
            count going on.
        restart_sigma: the step size a 3-D restart begins with (> 0).
        restart_after: a 3-D run: generations of the strategy (since the
            run's start or its last restart) before it may restart; a planar
            run: generations between its checks (>= 1).
        restart_from: where a 3-D restart begins: ``"start"`` the run's
            initial mean (its seed's best), ``"best"`` the archive's best.
    """

    population: int = 5000
    generations: int = 30000
    children: int = 1
    alpha: float = 0.01
    beta: float = 0.01
    r_max: float = 0.5
    seed: int = 0
    speculative: bool = True
    speculative_batch: int = 16
    strategy: str = "ssga"
    sigma: float = 0.1
    restart_below: float = 0.0
    restart_sigma: float = 0.2
    restart_after: int = 10
    restart_from: str = "start"


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """How the driver runs; none of these change the result.

    Attributes:
        checkpoint_every: M, generations between checkpoints (a multiple of
            ``chunk``).
        keep_checkpoints: how many newest checkpoints to keep (>= 1).
        chunk: generations per jitted ``lax.scan`` (progress, SIGINT latency).
        log_every: generations between lines of ``metrics.jsonl``.
        figures: write the figures at the end of the run.
        devices: how many of JAX's devices the run is sharded over (0 = all;
            checked against the machine when the run starts). Free to change
            on resume: the walks are the same on any device count, up to
            the last bit of a few numbers (docs/scaling.md).
        check: what a finished 3-D run checks its best with (beyond the
            paper): ``"walk"`` the MuJoCo C walks of ``walk_check.json``;
            ``"quick"`` and ``"full"`` also ``cpgevo check`` (``--quick`` or
            the whole report, without the video) into the run folder.
    """

    checkpoint_every: int = 1000
    keep_checkpoints: int = 3
    chunk: int = 500
    log_every: int = 50
    figures: bool = True
    devices: int = 0
    check: str = "walk"


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything that defines a run (frozen, hashable, JSON-able)."""

    preset: str
    evolution: EvolutionConfig
    run: RunSettings
    bounds: Any  # cpgevo.cpg.genome.GenomeBounds
    fitness: Any  # cpgevo.planar.fitness.FitnessConfig
    fitness_params: Any  # cpgevo.planar.fitness.FitnessWeights
    oscillator: Any  # cpgevo.cpg.oscillator.OscillatorParams
    physics: Any = None  # cpgevo.body.physics.PhysicsConfig (from_dict fills it)

    @property
    def term_names(self) -> tuple[str, ...]:
        """The names of the fitness terms (6 planar, 9 with 3-D physics)."""
        from cpgevo.body import physics

        return physics.term_names(self.physics)

    @property
    def n_genes(self) -> int:
        """Genes of a genome: the 53, plus one per evolved feedback gain
        (``[physics] feedback``, beyond the paper)."""
        from cpgevo.cpg import genome

        if self.physics is None:
            return genome.N_GENES
        p = self.physics
        return genome.N_GENES + p.n_feedback_genes + p.n_command_genes

    @property
    def hall_size(self) -> int:
        """H of the run's hall of fame (``[physics] hall_of_fame``), 0 for
        none (the physics config allows H > 0 only with fresh draws, so only
        in 3-D)."""
        return 0 if self.physics is None else self.physics.hall_of_fame

    def gene_start(self):
        """``start[G]`` float32: where the genes after the 53 start when a run
        is seeded from one without them (``--init-from``): 0 for each evolved
        feedback gain (the source's gait walks as it did), then
        ``command.GENE_START`` for a steering run's command gains. The 53
        are NaN (always the source's)."""
        import numpy as np

        from cpgevo.cpg import command, genome

        p = self.physics
        n_fb = 0 if p is None else p.n_feedback_genes
        n_cmd = 0 if p is None else p.n_command_genes
        return np.concatenate([
            np.full(genome.N_GENES, np.nan), np.zeros(n_fb),
            np.asarray(command.GENE_START)[:n_cmd],
        ]).astype(np.float32)  # fmt: skip

    def gene_bounds(self):
        """``(low[G], high[G])`` float32: ``bounds`` for the 53, then
        ``[0, physics.feedback_gain_max]`` for each evolved feedback gain,
        then ``[command.GENE_MIN, command.GENE_MAX]`` for a steering run's command
        gains (the hip yaw gain's low bound ``physics.command_yaw_min``)."""
        import numpy as np

        from cpgevo.cpg import command

        p = self.physics
        n_fb = 0 if p is None else p.n_feedback_genes
        n_cmd = 0 if p is None else p.n_command_genes
        gmax = 0.0 if n_fb == 0 else p.feedback_gain_max
        cmax = np.asarray(command.GENE_MAX, np.float32)[:n_cmd]
        cmin = np.asarray(command.GENE_MIN, np.float32)[:n_cmd]
        if n_cmd == command.N_GENES:
            cmin[-1] = p.command_yaw_min
        low = np.concatenate([self.bounds.low(), np.zeros(n_fb, np.float32), cmin])
        fb_high = np.full(n_fb, gmax, np.float32)
        high = np.concatenate([self.bounds.high(), fb_high, cmax])
        return low.astype(np.float32), high.astype(np.float32)


@dataclasses.dataclass(frozen=True)
class SweepRun:
    """One member of a sweep: a name and its fitness params."""

    name: str
    fitness_params: Any  # cpgevo.planar.fitness.FitnessWeights
    seed: int


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A sweep: one base run config and S members differing in fitness params
    (and optionally seed)."""

    base: RunConfig
    runs: tuple[SweepRun, ...]


# What a finished 3-D run checks its best with (RunSettings.check).
RUN_CHECKS = ("walk", "quick", "full")

# Fields that may differ on resume (given explicitly); everything else must match.
RESUMABLE_CHANGES = (
    "preset",  # a label: the values below it are what count
    "evolution.generations",
    "evolution.speculative",  # the same result for a batch-independent fitness
    "evolution.speculative_batch",
    "run.checkpoint_every",
    "run.keep_checkpoints",
    "run.chunk",
    "run.log_every",
    "run.figures",
    "run.check",
)

# Fields that may differ on resume without being named: where the run runs, not
# what it computes (a run may resume on another machine).
FREE_CHANGES = ("run.devices",)


def _section_classes() -> dict[str, type]:
    from cpgevo.body import physics
    from cpgevo.cpg import genome, oscillator
    from cpgevo.planar import fitness

    return {
        "evolution": EvolutionConfig,
        "run": RunSettings,
        "bounds": genome.GenomeBounds,
        "fitness": fitness.FitnessConfig,
        "fitness_params": fitness.FitnessWeights,
        "oscillator": oscillator.OscillatorParams,
        "physics": physics.PhysicsConfig,
    }


def _defaults() -> dict[str, Any]:
    from cpgevo.body import physics
    from cpgevo.cpg import genome, oscillator
    from cpgevo.planar import fitness

    return {
        "evolution": EvolutionConfig(),
        "run": RunSettings(),
        "bounds": genome.GenomeBounds(),
        "fitness": fitness.default_config(),
        "fitness_params": fitness.FitnessWeights(),
        "oscillator": oscillator.default_params(),
        "physics": physics.PhysicsConfig(),
    }


# Preset overrides on top of the defaults, per section.
def _preset_overrides(name: str) -> dict[str, dict[str, Any]]:
    from cpgevo.planar import fitness

    # Beyond the paper: Eq. (13) plus the ZMP term (docs/results.md).
    stable = {"weights": fitness.STABLE_WEIGHTS}
    if name == "paper":
        # Table III: N_ind 5000, 30000 generations (docs/decisions.md, Table III
        # note), k = 1.
        return {
            "evolution": {"population": 5000, "generations": 30000, "children": 1},
            "run": {"checkpoint_every": 2000, "chunk": 1000, "log_every": 50},
            "fitness_params": {"weights": fitness.PAPER_WEIGHTS},
        }
    if name == "quick":
        # Compile included, well under a minute on 2 cores, 4 checkpoints.
        return {
            "evolution": {"population": 1000, "generations": 8000, "children": 1},
            "run": {"checkpoint_every": 2000, "chunk": 500, "log_every": 20},
            "fitness_params": stable,
        }
    if name == "quick_restart":
        # Beyond the paper: `make run`'s planar stage since 2026-12-21, the
        # quick preset that starts afresh while its best barely walks in the
        # plane (checked every 500 generations; docs/evolution.md,
        # "Restarts"): quick's seed 2 stood from generation 0 to 8000 and no
        # 3-D stage walked from it (docs/results.md, "Gaits that keep
        # walking"). A run that walks by generation 500 is quick's, bit for bit.
        quick = _preset_overrides("quick")
        ev = {**quick["evolution"], "restart_below": 0.1, "restart_after": 500}
        return {**quick, "evolution": ev}
    if name == "fast":
        # The batched form: k children per generation evaluated as one batch.
        return {
            "evolution": {"population": 5000, "generations": 1000, "children": 32},
            "run": {"checkpoint_every": 250, "chunk": 50, "log_every": 5},
            "fitness_params": stable,
        }
    if name == "quick3d":
        # Beyond the paper: a short 3-D stage (MuJoCo C on a CPU) meant to be
        # seeded from a quick run (`--init-from`), as `make run` does
        # (docs/results.md, "Evolution in 3-D").
        return {
            # Eq. (14)'s mutation scales 10x the paper's: 30 generations, not
            # 30 000. K = 8 starts of 8 s (docs/results.md: 4 starts of 4 s
            # gave gaits that fall from half of the unseen starts).
            "evolution": {
                "population": 32,
                "generations": 30,
                "children": 16,
                "alpha": 0.1,
                "beta": 0.1,
            },
            "run": {"checkpoint_every": 10, "chunk": 5, "log_every": 1},
            "fitness_params": stable,
            "physics": {"kind": "3d", "seconds": 8.0, "starts": 8},
        }
    if name == "cma3d":
        # Beyond the paper: `make run`'s 3-D stage (docs/results.md, "Gaits
        # that keep walking"): CMA-ES (evosax) from the planar run's best,
        # fresh draws of the 6 perturbed starts every 5 generations, 12 s
        # walks (gaits evolved on 8 s drifted and fell after 8-20 s); 32
        # candidates a generation for 25 generations (until 2026-12-21 16 for
        # 50, every 10: 4 of 10 runs walked against 6 of 10, measured).
        return {
            "evolution": {
                "population": 64,
                "generations": 25,
                "children": 32,
                "strategy": "cma_es",
                "sigma": 0.1,
            },
            "run": {"checkpoint_every": 10, "chunk": 5, "log_every": 1},
            "fitness_params": stable,
            "physics": {"kind": "3d", "seconds": 12.0, "starts": 6,
                        "redraw_every": 5},  # fmt: skip
        }
    raise ConfigError(
        f"preset: unknown preset {name!r}{_suggest(name, PRESETS)}; "
        f"choose one of {', '.join(PRESETS)}"
    )


def _suggest(key: str, valid) -> str:
    close = difflib.get_close_matches(str(key), list(valid), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _field_types(cls) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls)}


def _coerce(where: str, value: Any, tp: Any, default: Any) -> Any:
    """Check ``value`` against the annotated type (or the default's type)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    # Unions such as "float | jax.Array": judge by the default's type.
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        tp = type(default) if default is not None else args[0]
        origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any and default is not None:
        tp = type(default)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple or tp is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        item = args[0] if args else float
        item_default = default[0] if default else None
        return tuple(
            _coerce(f"{where}[{i}]", v, item, item_default) for i, v in enumerate(value)
        )
    raise ConfigError(f"{where}: unsupported type {_type_name(tp)}")


def _build_section(name: str, cls, base, overrides: Mapping[str, Any]):
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"[{name}] must be a table, got {overrides!r}")
    types = _field_types(cls)
    values = {}
    for key, value in overrides.items():
        if key not in types:
            raise ConfigError(
                f"{name}.{key}: unknown key{_suggest(key, types)}; "
                f"valid keys: {', '.join(types)}"
            )
        values[key] = _coerce(f"{name}.{key}", value, types[key], getattr(base, key))
    try:
        return dataclasses.replace(base, **values)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(f"[{name}]: {err}") from None


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


# Counts become int32 arrays and shapes, numbers float32: anything bigger fails
# deep inside JAX or turns into inf (an inf bound samples NaN genomes).
INT_LIMIT = 2**31
FLOAT_LIMIT = 3.4028234663852886e38  # float32 max


def _check_sizes(cfg: RunConfig) -> None:
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        if not dataclasses.is_dataclass(section):
            continue
        for g in dataclasses.fields(section):
            where, v = f"{f.name}.{g.name}", getattr(section, g.name)
            for x in v if isinstance(v, tuple) else (v,):
                if isinstance(x, bool) or not isinstance(x, int | float):
                    continue
                if isinstance(x, int) and where != "evolution.seed":
                    _check(abs(x) < INT_LIMIT, f"{where} must be below 2**31, got {x}")
                if isinstance(x, float):
                    _check(
                        abs(x) <= FLOAT_LIMIT,
                        f"{where} must fit a float32 (|x| <= 3.4e38), got {x}",
                    )


def validate(cfg: RunConfig) -> RunConfig:
    """Range and cross-field checks; returns ``cfg`` or raises ConfigError."""
    _check_sizes(cfg)
    for name in ("weight", "gain"):  # genome.sample draws low + (high - low) * u
        low = getattr(cfg.bounds, f"{name}_min", 0.0)
        high = getattr(cfg.bounds, f"{name}_max", 0.0)
        _check(
            high - low <= FLOAT_LIMIT,
            f"bounds.{name}_max - bounds.{name}_min must fit a float32 "
            f"(<= 3.4e38), got {high - low:g}",
        )
    ev, run = cfg.evolution, cfg.run
    _check(
        ev.population >= 2, f"evolution.population must be >= 2, got {ev.population}"
    )
    _check(
        ev.generations >= 1, f"evolution.generations must be >= 1, got {ev.generations}"
    )
    _check(
        1 <= ev.children <= ev.population - 1,
        f"evolution.children must be in [1, population - 1 = {ev.population - 1}] "
        f"so the best individual survives, got {ev.children}",
    )
    for name in ("alpha", "beta"):
        v = getattr(ev, name)
        _check(v >= 0, f"evolution.{name} must be >= 0, got {v}")
    _check(0 <= ev.r_max <= 1, f"evolution.r_max must be in [0, 1], got {ev.r_max}")
    _check(0 <= ev.seed < 2**32, f"evolution.seed must be in [0, 2**32), got {ev.seed}")
    _check(
        ev.speculative_batch >= 1,
        f"evolution.speculative_batch must be >= 1, got {ev.speculative_batch}",
    )
    _validate_strategy(ev)
    _check(run.chunk >= 1, f"run.chunk must be >= 1, got {run.chunk}")
    _check(
        run.checkpoint_every >= 1 and run.checkpoint_every % run.chunk == 0,
        f"run.checkpoint_every ({run.checkpoint_every}) must be a positive "
        f"multiple of run.chunk ({run.chunk})",
    )
    _check(
        run.keep_checkpoints >= 1,
        f"run.keep_checkpoints must be >= 1, got {run.keep_checkpoints}",
    )
    _check(run.log_every >= 1, f"run.log_every must be >= 1, got {run.log_every}")
    _check(
        run.devices >= 0,
        f"run.devices must be >= 1, or 0 for every device, got {run.devices}",
    )
    _check(
        run.check in RUN_CHECKS,
        f"run.check: unknown check {run.check!r}{_suggest(run.check, RUN_CHECKS)}; "
        f"choose one of {', '.join(RUN_CHECKS)}",
    )
    validate_fitness_params(cfg.fitness_params, "fitness_params")
    if cfg.fitness.model or cfg.fitness.joint_map:
        cfg.fitness.robot  # noqa: B018  (the model and its map load: one line if not)
    _validate_oscillator(cfg.oscillator)  # FitnessConfig checks itself when built
    _validate_clearance(cfg.fitness)
    ph = cfg.physics
    if ph is not None and ph.three_d:
        from cpgevo.body import fitness3d

        # The physics options (the model's own where the run sets none) must
        # fit the control cycle: one line now, not inside the first walk.
        fitness3d.env_config(cfg.fitness).resolved()
        _check(
            not ev.restart_below or ph.redraw_every > 0,
            "evolution.restart_below restarts at the blocks of fresh draws: set "
            "physics.redraw_every > 0",
        )
        _check(
            not ev.restart_below or ev.strategy not in ("ssga", "open_es"),
            f"evolution.restart_below in a 3-D run needs a strategy whose step "
            f"size adapts (cma_es, sep_cma_es, snes), not {ev.strategy!r}",
        )
        warmup = cfg.fitness.warmup_steps
        _check(
            ph.n_steps > warmup,
            f"physics.seconds ({ph.seconds:g} s) must be longer than the warm-up "
            f"(fitness.warmup_steps = {warmup}, {warmup * 0.01:g} s)",
        )
    _check(
        cfg.preset in PRESETS, f"preset must be one of {PRESETS}, got {cfg.preset!r}"
    )
    return cfg


def _validate_strategy(ev: EvolutionConfig) -> None:
    from cpgevo.evolve import strategy

    names = ("ssga", *strategy.ALGORITHMS)
    _check(
        ev.strategy in names,
        f"evolution.strategy: unknown strategy {ev.strategy!r}"
        f"{_suggest(ev.strategy, names)}; choose one of {', '.join(names)}",
    )
    _check(
        isinstance(ev.sigma, int | float) and math.isfinite(ev.sigma) and ev.sigma > 0,
        f"evolution.sigma must be a finite number > 0, got {ev.sigma!r}",
    )
    _check(
        isinstance(ev.restart_below, int | float) and 0 <= ev.restart_below <= 1,
        f"evolution.restart_below must be in [0, 1], got {ev.restart_below!r}",
    )
    _check(
        isinstance(ev.restart_sigma, int | float)
        and math.isfinite(ev.restart_sigma)
        and ev.restart_sigma > 0,
        f"evolution.restart_sigma must be a finite number > 0, "
        f"got {ev.restart_sigma!r}",
    )
    _check(
        isinstance(ev.restart_after, int) and ev.restart_after >= 1,
        f"evolution.restart_after must be an integer >= 1, got {ev.restart_after!r}",
    )
    froms = ("start", "best")
    _check(
        ev.restart_from in froms,
        f"evolution.restart_from: unknown {ev.restart_from!r}"
        f"{_suggest(ev.restart_from, froms)}; choose one of {', '.join(froms)}",
    )
    if ev.strategy == "ssga":
        return
    _check(
        ev.children >= 2,
        f"evolution.children must be >= 2 with strategy = {ev.strategy!r} "
        f"(the candidates per generation), got {ev.children}",
    )
    _check(
        ev.strategy != "open_es" or ev.children % 2 == 0,
        f"evolution.children must be even with strategy = 'open_es' "
        f"(antithetic pairs), got {ev.children}",
    )


def validate_fitness_params(fp, where: str) -> None:
    """``fp.validate(where)``: a ``FitnessWeights``'s own checks."""
    from cpgevo.planar import fitness

    _check(
        type(fp) is fitness.FitnessWeights,
        f"{where}: expected a cpgevo.planar.fitness.FitnessWeights, "
        f"got {type(fp).__name__}",
    )
    fp.validate(where)


def _validate_oscillator(osc) -> None:
    from cpgevo.cpg import oscillator

    try:
        oscillator.validate_params(osc)
    except ConfigError as err:
        hint = ""
        if osc.method not in oscillator.METHODS:
            hint = _suggest(osc.method, oscillator.METHODS)
        raise ConfigError(f"oscillator.{err}{hint}") from None


def _validate_clearance(fc) -> None:
    """The crossing rule's clearance against the robot the walker uses."""
    from cpgevo.planar import walker2d

    try:
        walker2d.feet(walker2d.geometry(), fc.walk)
    except ConfigError as err:
        raise ConfigError(f"fitness.{err}") from None


def preset(name: str) -> RunConfig:
    """A preset run config: ``paper``, ``quick`` or ``fast``."""
    return from_dict({"preset": name})


# Settings whose default changed: a stored config.json without the key was
# written before it existed and ran the old way, so it resumes the old way.
_STORED_DEFAULTS = {("evolution", "speculative"): False}


def from_stored(data: Mapping[str, Any]) -> RunConfig:
    """``from_dict`` for a run folder's stored config (``config.json``): a
    key in ``_STORED_DEFAULTS`` that the file lacks takes its old value, not
    today's default."""
    if isinstance(data, Mapping):
        data = {k: dict(v) if isinstance(v, Mapping) else v for k, v in data.items()}
        for (section, key), old in _STORED_DEFAULTS.items():
            if isinstance(data.get(section), dict):
                data[section].setdefault(key, old)
    return from_dict(data)


def from_dict(data: Mapping[str, Any], base: RunConfig | None = None) -> RunConfig:
    """Build and validate a RunConfig from a nested dict (TOML or config.json).

    ``data["preset"]`` (default: the base's preset, or ``quick``) selects the
    starting point when ``base`` is None; the sections override it.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"a config must be a table, got {data!r}")
    classes = _section_classes()
    valid = ("preset", *classes, "sweep")
    for key in data:
        if key not in valid:
            raise ConfigError(
                f"{key}: unknown key{_suggest(key, valid)}; "
                f"valid top-level keys: {', '.join(valid)}"
            )
    name = data.get("preset", base.preset if base is not None else "quick")
    _check(isinstance(name, str), f"preset: expected a string, got {name!r}")
    if base is None:
        defaults = _defaults()
        layered = {}
        overrides = _preset_overrides(name)
        for section, cls in classes.items():
            layered[section] = _build_section(
                section, cls, defaults[section], overrides.get(section, {})
            )
    else:
        _preset_overrides(name)  # validates the name
        layered = {s: getattr(base, s) for s in classes}
    for section, cls in classes.items():
        layered[section] = _build_section(
            section, cls, layered[section], data.get(section, {})
        )
    return validate(RunConfig(preset=name, **layered))


def with_overrides(cfg: RunConfig, **flat: Any) -> RunConfig:
    """Override ``section.key`` values (None values are skipped), validated."""
    nested: dict[str, dict[str, Any]] = {}
    for dotted, value in flat.items():
        if value is None:
            continue
        section, key = dotted.split(".", 1) if "." in dotted else dotted.split("__", 1)
        nested.setdefault(section, {})[key] = value
    return from_dict({"preset": cfg.preset, **nested}, base=cfg)


def sweep_with_overrides(sweep: SweepConfig, **flat: Any) -> SweepConfig:
    """``with_overrides`` on a sweep's base config (its runs unchanged); the
    sweep itself when every value is None."""
    if all(v is None for v in flat.values()):
        return sweep
    return dataclasses.replace(sweep, base=with_overrides(sweep.base, **flat))


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing file or bad TOML names the file and line."""
    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"config file not found: {path}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise InputFileError(f"{path}: invalid TOML: {err}") from None
    except UnicodeDecodeError as err:
        raise InputFileError(f"{path}: not a text file ({err})") from None


def _robot_paths(data: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """``[fitness] model`` / ``joint_map`` relative to the TOML file's folder,
    made absolute (a run resumes on its robot from any folder)."""
    fit = data.get("fitness")
    if isinstance(fit, Mapping):
        for key in ("model", "joint_map"):
            value = fit.get(key)
            if isinstance(value, str) and value:
                fit[key] = str((Path(path).parent / Path(value).expanduser()).resolve())
    return data


def load(path: str | Path, preset_name: str | None = None) -> RunConfig:
    """A RunConfig from a TOML file (``preset_name`` overrides the file's)."""
    data = _robot_paths(read_toml(path), path)
    data.pop("sweep", None)
    if preset_name is not None:
        data["preset"] = preset_name
    try:
        return from_dict(data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def load_sweep(path: str | Path) -> SweepConfig:
    """A SweepConfig from a TOML file with ``[[sweep.runs]]`` tables."""
    data = _robot_paths(read_toml(path), path)
    sweep = data.pop("sweep", None)
    try:
        base = from_dict(data)
        return sweep_from_dict(base, sweep)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def sweep_from_dict(base: RunConfig, sweep: Any) -> SweepConfig:
    if not isinstance(sweep, Mapping) or "runs" not in sweep:
        raise ConfigError("sweep.runs: a sweep needs at least one [[sweep.runs]] table")
    for key in sweep:
        if key != "runs":
            raise ConfigError(f"sweep.{key}: unknown key{_suggest(key, ['runs'])}")
    runs = sweep["runs"]
    if not isinstance(runs, list) or not runs:
        raise ConfigError("sweep.runs: expected a non-empty list of tables")
    from cpgevo.planar import fitness

    fp_keys = [f.name for f in dataclasses.fields(fitness.FitnessWeights)]
    out, names = [], set()
    for i, entry in enumerate(runs):
        where = f"sweep.runs[{i}]"
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{where}: expected a table, got {entry!r}")
        entry = dict(entry)
        name = entry.pop("name", f"run{i:02d}")
        seed = entry.pop("seed", base.evolution.seed)
        _check(
            isinstance(name, str) and name.replace("-", "").replace("_", "").isalnum(),
            f"{where}.name must be letters, digits, '-' or '_', got {name!r}",
        )
        _check(name not in names, f"{where}.name {name!r} is used twice")
        names.add(name)
        _check(
            isinstance(seed, int) and not isinstance(seed, bool) and 0 <= seed < 2**32,
            f"{where}.seed must be an integer in [0, 2**32), got {seed!r}",
        )
        for key in entry:
            if key not in fp_keys:
                valid = ["name", "seed", *fp_keys]
                raise ConfigError(
                    f"{where}.{key}: unknown key{_suggest(key, valid)}; "
                    f"valid keys: {', '.join(valid)}"
                )
        fp = _build_section(where, fitness.FitnessWeights, base.fitness_params, entry)
        validate_fitness_params(fp, where)
        out.append(SweepRun(name=name, fitness_params=fp, seed=seed))
    return SweepConfig(base=base, runs=tuple(out))


def to_dict(cfg: RunConfig) -> dict[str, Any]:
    """JSON-able nested dict (tuples become lists); ``from_dict`` inverts it."""

    def section(obj):
        return {
            f.name: list(v) if isinstance(v := getattr(obj, f.name), tuple) else v
            for f in dataclasses.fields(obj)
        }

    out: dict[str, Any] = {"preset": cfg.preset}
    for f in dataclasses.fields(cfg):
        if f.name != "preset":
            out[f.name] = section(getattr(cfg, f.name))
    return out


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            flat.update(_flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


def diff(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(field, old, new)`` for every dotted field that differs (missing = None)."""
    a, b = _flatten(old), _flatten(new)
    return [
        (k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)
    ]


def format_diff(changes: list[tuple[str, Any, Any]]) -> str:
    return "; ".join(f"{k}: {o!r} -> {n!r}" for k, o, n in changes)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def to_toml(cfg: RunConfig) -> str:
    """The config as a TOML document that :func:`load` reads back."""
    d = to_dict(cfg)
    lines = [f"preset = {_toml_value(d.pop('preset'))}"]
    for section, values in d.items():
        lines.append(f"\n[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
    return "\n".join(lines) + "\n"


def reference() -> str:
    """Every config key with its default, and what each preset changes."""
    base = preset("quick")
    lines = ["config keys (TOML sections; defaults of the quick preset):", ""]
    for section, values in to_dict(base).items():
        if section == "preset":
            continue
        lines.append(f"  [{section}]")
        lines.extend(f"    {k} = {_toml_value(v)}" for k, v in values.items())
    lines.append("")
    for name in PRESETS:
        over = _preset_overrides(name)
        items = ", ".join(
            f"{s}.{k}={v}" for s, kv in over.items() for k, v in kv.items()
        )
        lines.append(f"  preset {name}: {items}")
    lines.append("")
    lines.append(
        "  a sweep adds [[sweep.runs]] tables: name, seed, and any [fitness_params] key"
    )
    return "\n".join(lines)
