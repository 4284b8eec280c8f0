"""The ``cpgevo`` command line.

Each subcommand is an ``_add_<name>(subparsers)`` / ``_cmd_<name>(args)`` pair
registered in ``_COMMANDS``. User errors (``cpgevo.errors.CpgevoError``, and
``FileNotFoundError`` / ``ValueError`` raised while reading the user's input)
print one line and exit with code 2; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import difflib
import os
import sys
from pathlib import Path

from cpgevo.errors import ConfigError, CpgevoError

EXIT_USER_ERROR = 2


def setup_jax() -> None:
    """Persistent compilation cache outside the checkout (``cpgevo.jaxcache``)."""
    from cpgevo import jaxcache

    jaxcache.setup()


def load_genes_file(path: str):
    """``cpgevo.cpg.genome.load_genes``, imported only when a command needs it."""
    from cpgevo.cpg.genome import load_genes

    return load_genes(path)


# --- simulate: the paper's Table IV network ----------------------------------


def _add_simulate(sub):
    p = sub.add_parser(
        "simulate",
        help="simulate an oscillator network (default: the paper's Table IV)",
        description="Simulate the Matsuoka oscillator for a genome, print its "
        "period and left/right phase lag, and plot the 12 outputs and 6 joint "
        "angles.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--genes", help="JSON file with 53 genes (default: --paper)")
    src.add_argument(
        "--paper", action="store_true", help="the paper's Table IV (default)"
    )
    p.add_argument(
        "--seconds", type=float, default=10.0, help="simulated time (default 10)"
    )
    p.add_argument(
        "--out",
        default="runs/simulate.png",
        help="plot path (default runs/simulate.png)",
    )

    _add_reading(p)


def _cmd_simulate(args):
    import numpy as np

    from cpgevo.cpg import controller, genome, oscillator
    from cpgevo.plots.gait import plot_oscillator

    genes = load_genes_file(args.genes) if args.genes else genome.paper_genome()
    r = controller.rhythm(genes, args.seconds, args.reading)
    out = plot_oscillator(r.y, r.theta, r.dt, args.out)
    print(f"network: {args.genes or 'paper Table IV'}")
    if not np.isfinite(r.period):  # a hostile or silent network: say so, no "nan"
        print(f"period: none (no steady oscillation in {args.seconds:g} s)")
    else:
        units = r.period / r.dt * oscillator.default_params().time_per_control_step
        print(f"period: {r.period:.3f} s ({units:.2f} oscillator time units)")
    for name, lag in r.lags.items():
        print(f"left/right phase lag, {name}: {lag:.3f} of a period")
    print(f"plot: {out}")
    return 0


# --- render: a video of a recorded rollout -----------------------------------


def _add_render(sub):
    p = sub.add_parser(
        "render",
        help="render a recorded rollout (qpos.npz) to an MP4 video",
        description="Render a qpos trajectory saved by 'cpgevo balance' "
        "(an .npz with 'qpos' [T, nq] or [robots, T, nq] and 'dt') with "
        "MuJoCo's offscreen renderer (OSMesa: apt-get install libosmesa6).",
    )
    p.add_argument("rollout", help="an .npz file with 'qpos' and 'dt'")
    p.add_argument(
        "--model", help="MJCF file (default cpgevo/model/assets/humanoid.xml)"
    )
    p.add_argument(
        "--joint-map",
        metavar="FILE.toml",
        help="the model's joint map, for a rollout of a mapped robot (default: "
        "<model>.joints.toml beside it, if there is one)",
    )
    p.add_argument("--robot", type=int, default=0, help="robot index (default 0)")
    p.add_argument("--out", help="video path (default: beside the rollout, .mp4)")
    p.add_argument("--fps", type=int, default=30, help="frames per second (30)")
    p.add_argument("--width", type=int, default=640, help="pixels (640)")
    p.add_argument("--height", type=int, default=480, help="pixels (480)")


def _cmd_render(args):
    from cpgevo.body import render
    from cpgevo.model import robot

    qpos, dt = render.load_rollout(args.rollout, args.robot)
    for name in ("fps", "width", "height"):
        if getattr(args, name) <= 0:
            raise ConfigError(f"--{name} must be positive")
    from cpgevo.model import jointmap

    model = Path(args.model) if args.model else robot.DEFAULT_PATH
    if args.joint_map or jointmap.map_path_for(model).is_file():
        model = robot.load_robot(model, args.joint_map).mj_model  # the walked model
    path = Path(args.rollout)
    out = Path(args.out) if args.out else path.with_suffix(".mp4")
    written = render.render_rollout(
        model, qpos, out, dt=dt, fps=args.fps, width=args.width, height=args.height
    )
    print(f"video: {written}")
    return 0


# --- evolve / resume / sweep / show: the main job (docs/evolution.md) ----------


class _ConfigHelp(argparse.Action):
    """``-h``: the usual help plus every config key with its default (built on
    demand, so ``cpgevo --help`` does not import JAX)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, **kw):
        super().__init__(option_strings, dest, nargs=0, help="show this help and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        from cpgevo.evolve import config

        parser.epilog = (parser.epilog or "") + "\n\n" + config.reference()
        parser.print_help()
        parser.exit()


def _log(message: str) -> None:
    """The driver's one-line messages go to stderr; stdout keeps the results."""
    print(message, file=sys.stderr, flush=True)


def _evo_parser(sub, name, **kw):
    import textwrap

    if "description" in kw:
        kw["description"] = textwrap.fill(kw["description"], 79)
    p = sub.add_parser(
        name, add_help=False, formatter_class=argparse.RawDescriptionHelpFormatter, **kw
    )
    p.add_argument("-h", "--help", action=_ConfigHelp)
    return p


def _add_progress(p):
    p.add_argument(
        "--no-progress", action="store_true", help="no progress bar (default: shown)"
    )


def _add_devices(p):
    p.add_argument(
        "--devices",
        type=int,
        metavar="N",
        help="run.devices: shard over the first N devices (default: the config's; "
        "0 = every local device: on a CPU one per core, or $CPGEVO_CPU_DEVICES, "
        "or XLA_FLAGS' forced count); see docs/scaling.md",
    )


def _add_distributed(p):
    g = p.add_argument_group(
        "several processes (one per host, jax.distributed; docs/scaling.md)"
    )
    g.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="process 0's address and a free port; every process names the same",
    )
    g.add_argument("--num-processes", type=int, metavar="P", help="how many (P)")
    g.add_argument("--process-id", type=int, metavar="I", help="this one, 0 .. P-1")
    g.add_argument(
        "--distributed",
        action="store_true",
        help="join with the cluster's own settings (Slurm, Open MPI; "
        "JAX_COORDINATOR_ADDRESS)",
    )


def _join(args) -> None:
    """``jax.distributed.initialize`` when asked, before any JAX computation."""
    given = (args.coordinator, args.num_processes, args.process_id)
    if args.distributed or any(x is not None for x in given):
        from cpgevo.evolve import multihost

        multihost.initialize(args.coordinator, args.num_processes, args.process_id)


def _add_evolve(sub):
    p = _evo_parser(
        sub,
        "evolve",
        help="evolve the interconnection structure (the SSGA of Section III)",
        description="Run the steady-state GA of Eq. (14) on the 2-D walker's fitness "
        "(Eqs. 8-13), or with --physics 3d on the 3-D humanoid's (beyond the paper: "
        "cpgevo.body.fitness3d). Settings come from the preset, then --config, "
        "then the flags. "
        "Exit codes: 0 finished, 2 user error, 130 / 143 stopped by SIGINT / "
        "SIGTERM after a checkpoint (continue with `cpgevo resume DIR`).",
        epilog="examples:\n  cpgevo evolve --preset quick --out runs/q\n"
        "  cpgevo evolve --preset cma3d --init-from runs/q --out runs/q3d\n"
        "  cpgevo evolve --config experiments/evolve_structure.toml --out runs/s1",
    )
    p.add_argument(
        "--preset",
        choices=("paper", "quick", "quick_restart", "fast", "quick3d", "cma3d"),
        default=None,
        help="starting settings (default: the config file's preset, else quick)",
    )
    p.add_argument("--config", metavar="FILE.toml", help="TOML config (default: none)")
    p.add_argument(
        "--out",
        metavar="DIR",
        help="run folder (default: runs/evolve-<preset>-seed<seed>)",
    )
    p.add_argument("--seed", type=int, help="evolution.seed (default: 0)")
    p.add_argument(
        "--generations", type=int, help="evolution.generations (default: preset)"
    )
    p.add_argument(
        "--population", type=int, help="evolution.population (default: preset)"
    )
    p.add_argument(
        "--children", type=int, help="evolution.children, k (default: preset)"
    )
    p.add_argument(
        "--sequential",
        action="store_true",
        help="evolution.speculative = false: walk a k = 1 run's children one "
        "generation at a time, as runs before 2026-12-21 did (default: the "
        "config's; the speculative batches are on in every preset)",
    )
    _add_physics(p)
    _add_robot(p)
    p.add_argument(
        "--init-from",
        metavar="RUN_DIR",
        help="seed the population with the best genomes of RUN_DIR's newest "
        "checkpoint, e.g. a planar run seeding a 3-D one, or one member of a "
        "sweep (SWEEP/runs/NAME) (default: random)",
    )
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the resulting config as TOML and exit",
    )
    _add_devices(p)
    _add_distributed(p)
    _add_progress(p)


def _add_robot(p):
    g = p.add_argument_group("the robot (beyond the paper; docs/robots.md)")
    g.add_argument(
        "--model",
        metavar="FILE.xml",
        help="fitness.model: the MJCF biped to walk (default: the config's, else "
        "cpgevo/model/assets/humanoid.xml)",
    )
    g.add_argument(
        "--joint-map",
        metavar="FILE.toml",
        help="fitness.joint_map: how the model's joints, feet, IMU and standing "
        "pose map onto cpgevo's (default: <model>.joints.toml beside it, else "
        "none needed)",
    )


def _robot_args(args) -> dict:
    """``--model`` / ``--joint-map`` as ``{"model": ..., "joint_map": ...}``
    (the FitnessConfig fields; only those given), absolute paths (a run
    resumes on its robot from any folder)."""
    out = {}
    for key in ("model", "joint_map"):
        value = getattr(args, key, None)
        if value:
            out[key] = str(Path(value).expanduser().resolve())
    return out


def _robot_overrides(args) -> dict:
    """:func:`_robot_args` as ``fitness.*`` config overrides."""
    return {f"fitness.{k}": v for k, v in _robot_args(args).items()}


def _add_physics(p):
    p.add_argument(
        "--physics",
        choices=("planar", "3d", "mjx"),
        metavar="{planar,3d}",
        help="physics.kind, the robot: planar (the paper's walker) or 3d (the 3-D "
        "humanoid; its engine is physics.impl: MuJoCo C on a CPU, MJX on a GPU; "
        "[physics] in --config for the rest); mjx, the old name, means 3d "
        "(default: preset)",
    )
    p.add_argument(
        "--feedback",
        metavar="SPEC",
        help="physics.feedback, 3-D only (beyond the paper): sensory feedback into "
        "the oscillator during the walks, SIGNAL:JOINT:GAIN[,...] as for `cpgevo "
        "balance`; a GAIN of 'evolve' is a gene after the 53, in [0, "
        "physics.feedback_gain_max] (default: preset, none)",
    )


def _evolve_config(args):
    from cpgevo.evolve import config

    if args.config:
        cfg = config.load(args.config, preset_name=args.preset)
    else:
        cfg = config.preset(args.preset or "quick")
    return config.with_overrides(
        cfg,
        **{
            "evolution.seed": args.seed,
            "evolution.generations": args.generations,
            "evolution.population": args.population,
            "evolution.children": args.children,
            "evolution.speculative": False if args.sequential else None,
            "run.devices": args.devices,
            "physics.kind": args.physics,
            "physics.feedback": args.feedback,
            **_robot_overrides(args),
        },
    )


def _cmd_evolve(args):
    from cpgevo.evolve import artifacts, config, evolution, multihost

    cfg = _evolve_config(args)
    if args.print_config:
        print(config.to_toml(cfg), end="")
        return 0
    out = args.out or os.path.join(
        "runs", f"evolve-{cfg.preset}-seed{cfg.evolution.seed}"
    )
    result = evolution.evolve(
        cfg, out, progress=not args.no_progress, init_from=args.init_from, log=_log
    )
    if result.status == "finished" and multihost.is_primary():
        print(artifacts.describe(out))
    return result.exit_code


def _add_resume(sub):
    p = _evo_parser(
        sub,
        "resume",
        help="continue a run or sweep from its newest good checkpoint",
        description="Continue DIR from its newest checkpoint that verifies (a corrupt "
        "one is reported and kept); the result equals the run never interrupted. "
        "The stored config is used; a different one is refused with a diff unless "
        "each changed field is named with --allow-change.",
    )
    p.add_argument("dir", metavar="DIR", help="run or sweep folder")
    p.add_argument(
        "--generations",
        type=int,
        help="new evolution.generations (default: unchanged); changes Eq. (14)'s "
        "annealing horizon",
    )
    p.add_argument(
        "--config",
        metavar="FILE.toml",
        help="compare with this config instead of the stored one (default: none)",
    )
    p.add_argument(
        "--allow-change",
        action="append",
        default=[],
        metavar="FIELD",
        help="accept a changed field, e.g. run.log_every (repeatable; default: none)",
    )
    _add_devices(p)
    _add_distributed(p)
    _add_progress(p)


def _cmd_resume(args):
    from cpgevo.evolve import artifacts, config, evolution, multihost

    cfg = config.load(args.config) if args.config else None
    result = evolution.resume(
        args.dir,
        cfg=cfg,
        generations=args.generations,
        allow_change=args.allow_change,
        devices=args.devices,
        progress=not args.no_progress,
        log=_log,
    )
    if result.status == "finished" and multihost.is_primary():
        print(artifacts.describe(args.dir))
    return result.exit_code


def _add_sweep(sub):
    p = _evo_parser(
        sub,
        "sweep",
        help="S runs differing in fitness weights, as one vmapped batch",
        description="Run every [[sweep.runs]] entry of FILE.toml (name, seed, and "
        "any [fitness_params] key) as one batch: one folder per run under "
        "DIR/runs/, a summary table and a trade-off plot. Checkpointed and "
        "resumable with `cpgevo resume DIR`. Exit codes as for evolve.",
        epilog="example:\n  cpgevo sweep --config experiments/sweep_weights.toml",
    )
    p.add_argument(
        "--config", metavar="FILE.toml", required=True, help="sweep config (required)"
    )
    p.add_argument(
        "--out", metavar="DIR", help="sweep folder (default: runs/sweep-<file stem>)"
    )
    _add_physics(p)
    _add_robot(p)
    p.add_argument(
        "--init-from",
        metavar="RUN_DIR",
        help="seed every run's population with the best genomes of RUN_DIR's "
        "newest checkpoint, e.g. a planar run seeding a 3-D sweep (default: random)",
    )
    _add_devices(p)
    _add_distributed(p)
    _add_progress(p)


def _cmd_sweep(args):
    from cpgevo.evolve import artifacts, config, evolution, multihost

    sweep = config.sweep_with_overrides(
        config.load_sweep(args.config),
        **{
            "run.devices": args.devices,
            "physics.kind": args.physics,
            "physics.feedback": args.feedback,
            **_robot_overrides(args),
        },
    )
    out = args.out or os.path.join("runs", f"sweep-{Path(args.config).stem}")
    result = evolution.run_sweep(
        sweep, out, progress=not args.no_progress, init_from=args.init_from, log=_log
    )
    if result.status == "finished" and multihost.is_primary():
        print(artifacts.describe(out))
    return result.exit_code


def _add_show(sub):
    p = sub.add_parser(
        "show",
        help="summarise a run or sweep folder",
        description="Progress, best fitness and terms, and where the figures are.",
    )
    p.add_argument("dir", metavar="DIR", help="run or sweep folder")


def _cmd_show(args):
    from cpgevo.evolve import artifacts

    print(artifacts.describe(args.dir))
    return 0


# --- walk: one genome through the planar walker and the fitness ---------------


def _add_walk(sub):
    p = sub.add_parser(
        "walk",
        help="evaluate one genome on the planar walker and plot its walk",
        description="Walk one genome (a JSON list of 53 numbers, or the paper's "
        "Table IV solution), print its fitness and six terms (Eqs. 8-13 and "
        "the ZMP term) and write Fig. 6 (with the ZMP trace) and the "
        "oscillator plot.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--genes", help="JSON file: 53 genes, or a best.json (default: --paper)"
    )
    src.add_argument(
        "--paper", action="store_true", help="the paper's Table IV genome (default)"
    )
    p.add_argument(
        "--out", default="runs/walk", help="folder for the figures (default runs/walk)"
    )
    _add_reading(p)
    _add_robot(p)


def _add_reading(p):
    from cpgevo.cpg import gait

    p.add_argument(
        "--reading",
        default=gait.DEFAULT_READING,
        help="joint reading: which neuron pair and gain gene drive hip pitch and "
        f"roll ({', '.join(gait.READINGS)}; default {gait.DEFAULT_READING}, "
        "docs/decisions.md)",
    )


def _cmd_walk(args):
    from pathlib import Path

    from cpgevo.cpg import genome
    from cpgevo.planar import fitness
    from cpgevo.plots.gait import plot_fig6, plot_oscillator

    genes = load_genes_file(args.genes) if args.genes else genome.paper_genome()
    robot_cfg = _robot_args(args)
    rep = fitness.walk_report(genes, args.reading, **robot_cfg)
    out = Path(args.out)
    name = args.genes or "paper Table IV"
    fig6 = plot_fig6(rep.trace, out / "fig6_walk.png", title=f"walking pattern: {name}")
    osc_png = plot_oscillator(rep.y, rep.theta, rep.dt, out / "oscillator.png")
    print(f"genome: {name} (joint reading {args.reading})")
    if not rep.valid:
        print(f"fitness: {rep.fitness:g} (invalid walk: non-finite)")
    else:
        print(f"fitness (Eq. 13, paper weights, lower is better): {rep.fitness:.5f}")
        print(
            f"stable fitness (+ ZMP term, quick/fast presets): {rep.stable_fitness:.5f}"
        )
    for term, value in rep.terms.items():
        print(f"  {term:<18} {value:.5f}")
    if rep.distance is None:
        print("walked: no distance (the walk became non-finite)")
    else:
        print(
            f"walked {rep.distance:+.3f} m in {rep.seconds:.1f} s "
            f"({rep.distance / rep.seconds:+.3f} m/s), {rep.steps} steps"
        )
    print(f"figures: {fig6}, {osc_png}")
    return 0


# --- balance: the 3-D gait with the arm learner (Section V.B) -----------------


def _add_balance(sub):
    p = sub.add_parser(
        "balance",
        help="walk the gait in 3-D (MJX) with and without the arm learner",
        description="Section V.B: the evolved gait on the MJX humanoid, the "
        "arm-balance network learning online (Eqs. 15-20) and a frozen "
        "baseline; falls, time of the last fall, steady tilt, distance, "
        "Figs. 10 and 11 and a video (cpgevo/analysis/balance_run.py).",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--genes",
        help="JSON file with 53 genes, or a best.json (one of a 3-D run that "
        "evolved feedback gains walks with them unless --feedback is given)",
    )
    src.add_argument("--paper", action="store_true", help="Table IV genes (default)")
    src.add_argument("--run", help="a 'cpgevo evolve' run folder (its best.json)")
    p.add_argument("--seconds", type=float, default=60.0, help="simulated s (60)")
    p.add_argument("--robots", type=int, default=2, help="robots per condition (2)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (0)")
    p.add_argument("--out", default="runs/balance", help="output folder")
    p.add_argument(
        "--no-baseline", action="store_true", help="skip the frozen-network runs"
    )
    p.add_argument(
        "--feedback",
        metavar="SPEC",
        help="sensory feedback into the oscillator (beyond the paper): "
        "SIGNAL:JOINT:GAIN,... with signals roll, roll_rate (into hip_roll), "
        "pitch, pitch_rate, contact (foot contact, into hip_pitch) and gains "
        ">= 0, e.g. roll:hip_roll:0.5,pitch_rate:hip_pitch:0.1; the signs are "
        "the corrective ones (cpgevo/body/feedback.py) (default: none, the paper; "
        "for a best.json with evolved feedback, its own)",
    )
    p.add_argument(
        "--learner-outputs",
        metavar="LIST",
        default="arms",
        help="what the learner's two outputs drive: arms (the paper), ankles, "
        "hips, comma-separated (default: arms)",
    )
    p.add_argument(
        "--init-noise",
        type=float,
        default=0.0,
        metavar="RAD",
        help="joint noise (rad) of each start and reset (default: 0)",
    )
    p.add_argument("--no-video", action="store_true", help="do not render a video")
    _add_robot(p)


def _cmd_balance(args):
    import math

    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        raise ConfigError(f"--seconds must be positive, got {args.seconds}")
    if args.robots < 1:
        raise ConfigError(f"--robots must be >= 1, got {args.robots}")
    if args.genes:
        load_genes_file(args.genes)  # the same checks as walk, before MJX loads
    from cpgevo.analysis import balance, balance_run
    from cpgevo.body import feedback, humanoid

    fb = feedback.parse(args.feedback)
    outputs = tuple(o.strip() for o in args.learner_outputs.split(",") if o.strip())
    bcfg = balance.default_config().replace(outputs=outputs)
    env_cfg = humanoid.default_config().replace(
        feedback=fb, init_noise=args.init_noise,
        model_path=_robot_args(args).get("model"),
        joint_map=_robot_args(args).get("joint_map"),
    )  # fmt: skip
    summary = balance_run.run_balance(
        args.out,
        genes=args.genes,
        run_dir=args.run,
        seconds=args.seconds,
        robots=args.robots,
        seed=args.seed,
        baseline=not args.no_baseline,
        video=not args.no_video,
        env_config=env_cfg,
        balance_config=bcfg,
        progress=True,
        gait_feedback=args.feedback is None,
    )
    print(balance_run.format_summary(summary))
    print(f"outputs: {args.out}")
    return 0


# --- connections: which connections carry the gait (issue 15) -----------------


def _add_connections(sub):
    p = sub.add_parser(
        "connections",
        help="ablation and pruning of a network's connections, and across runs",
        description="Remove each present connection (a weight gene > 0, two "
        "weights of Table I) in turn, all in one batch: the change in fitness, "
        "terms and walk. Then prune greedily while the fitness stays within "
        "--tolerance, and with several run folders compare the structure "
        "across them. Writes connections.md / .json and figures to --out.",
    )
    p.add_argument(
        "dirs",
        nargs="*",
        metavar="RUN_DIR",
        help="run or sweep folders (their best.json, or with --top-k their "
        "final population), analysed with each run's own fitness",
    )
    p.add_argument(
        "--genes", action="append", metavar="FILE", help="a genes file (repeatable)"
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's Table IV (default when nothing else is given)",
    )
    p.add_argument(
        "--top-k",
        type=int,
        metavar="K",
        help="the best K genomes of each RUN_DIR's newest checkpoint (default: "
        "best.json)",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.05,
        help="pruning keeps the fitness within this fraction of |fitness| "
        "(default 0.05)",
    )
    p.add_argument("--no-prune", action="store_true", help="ablation only")
    _add_robot(p)
    p.add_argument(
        "--screen-3d",
        action="store_true",
        help="also the 3-D time to first fall of the full and pruned networks "
        "(cpgevo.analysis.screen)",
    )
    p.add_argument(
        "--screen-seconds",
        type=float,
        default=10.0,
        help="simulated seconds of the 3-D screening (default 10)",
    )
    p.add_argument(
        "--out",
        default="runs/connections",
        help="output folder (default runs/connections)",
    )


def _cmd_connections(args):
    import math

    if not (0 < args.tolerance < 1):
        raise ConfigError(f"--tolerance must be in (0, 1), got {args.tolerance:g}")
    if args.screen_3d and not (
        args.screen_seconds > 0 and math.isfinite(args.screen_seconds)
    ):
        raise ConfigError(
            f"--screen-seconds must be positive, got {args.screen_seconds}"
        )
    from cpgevo.analysis import connections_run

    sources = connections_run.collect_sources(
        args.dirs, args.genes or [], args.paper, args.top_k,
        robot=_robot_args(args),
    )  # fmt: skip
    report = connections_run.analyse(
        sources,
        args.out,
        args.tolerance,
        prune_genomes=not args.no_prune,
        screen_seconds=args.screen_seconds if args.screen_3d else None,
        log=_log,
    )
    print(connections_run.summary(report))
    return 0


# --- screen: which 2-D gaits stand up in 3-D (beyond the paper) -----------------


def _add_screen(sub):
    p = sub.add_parser(
        "screen",
        help="walk genomes on the 3-D robot (MJX and MuJoCo C), arms at 0",
        description="Beyond the paper: genomes from run folders (best.json and "
        "the top-K of the final population), genes files, Table IV and random "
        "forward walkers walk on the 3-D robot from the standing start with the "
        "arms at 0, in MJX and in MuJoCo C; prints and writes screening.md and "
        "screening.json: 2-D fitness and terms, time to the first fall, falls, "
        "forward distance, and the Spearman rank correlation of the 2-D "
        "fitness with the time to the first fall (cpgevo/analysis/screen.py).",
    )
    p.add_argument("--run", nargs="*", default=[], help="run or sweep folders")
    p.add_argument("--genes", nargs="*", default=[], help="genes files (JSON)")
    p.add_argument(
        "--no-paper", action="store_true", help="leave out the Table IV genome"
    )
    p.add_argument(
        "--top-k", type=int, default=8, help="best K of each final population (8)"
    )
    p.add_argument(
        "--random",
        type=int,
        default=0,
        help="also draw N random genomes and keep those that walk >= 0.1 m (0)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of --random (0)")
    p.add_argument("--seconds", type=float, default=5.0, help="simulated s (5)")
    p.add_argument(
        "--physics",
        default="mjx,c",
        help="comma-separated: mjx (float32, vmapped), c (MuJoCo C, float64)",
    )
    p.add_argument("--batch", type=int, default=32, help="MJX batch size (32)")
    p.add_argument("--out", default="runs/screen", help="output folder")
    _add_robot(p)
    _add_reading(p)


def _cmd_screen(args):
    from cpgevo.analysis import screen
    from cpgevo.planar import fitness

    if args.top_k < 0:
        raise ConfigError(f"--top-k must be >= 0, got {args.top_k}")
    if args.random < 0:
        raise ConfigError(f"--random must be >= 0, got {args.random}")
    settings = screen.ScreenSettings(
        seconds=args.seconds,
        batch=args.batch,
        physics=tuple(p.strip() for p in args.physics.split(",") if p.strip()),
        fitness_config=fitness.FitnessConfig(
            reading=args.reading,
            **_robot_args(args),
        ),
    )
    screen.check_sources(args.run, args.genes)
    cands = screen.collect_candidates(
        args.run, args.genes, args.top_k, paper=not args.no_paper
    )
    if args.random:
        cands += screen.random_walkers(
            args.random, args.seed, config=settings.fitness_config
        )
    record = screen.screen(cands, settings, args.out, log=_log)
    print(screen.screening_table(record, top=30))
    print(f"outputs: {args.out}/screening.md, {args.out}/screening.json")
    return 0


# --- registration and main ----------------------------------------------------

# --- check: a 3-D gait against disturbances it never saw (issue 21) ----------


def _add_check(sub):
    p = sub.add_parser(
        "check",
        help="a 3-D run's best against pushes, model errors and slopes (MuJoCo C)",
        description="Walk a 3-D run's best (with its evolved feedback) in MuJoCo "
        "C from unseen perturbed starts, against side, front and back pushes, "
        "model variations (mass, friction, servo stiffness, latency) and "
        "slopes, and straight from standing (speed, drift, heading); the "
        "check's own random streams (--seed), so two runs' checks compare. "
        "Writes check.json, check.md and check.png in RUN_DIR, then push.mp4: "
        "the best from standing pushed 1.5 N*s to the left at 4 s and to the "
        "right 2 s later (GIF if MP4 fails; without OpenGL check.json says "
        "why) (cpgevo/body/check.py).",
    )
    p.add_argument("dir", metavar="RUN_DIR", help="a finished 3-D run folder")
    p.add_argument(
        "--seconds", type=float, default=20.0, help="length of each walk (20)"
    )
    p.add_argument(
        "--starts", type=int, default=32, help="walks per group (32; pushes: 8 a phase)"
    )
    p.add_argument("--seed", type=int, default=0, help="the check's seed (0)")
    p.add_argument(
        "--quick", action="store_true", help="a smaller set of disturbances (tests)"
    )
    p.add_argument(
        "--no-video", dest="video", action="store_false",
        help="skip push.mp4 (about 30 s of software rendering on 2 cores)",
    )  # fmt: skip
    _add_robot(p)


def _cmd_check(args):
    import math

    from cpgevo.body import check
    from cpgevo.evolve import artifacts

    if not (math.isfinite(args.seconds) and args.seconds >= 0.1):
        raise ConfigError(f"--seconds must be at least 0.1, got {args.seconds}")
    if args.starts < 1:
        raise ConfigError(f"--starts must be >= 1, got {args.starts}")
    c, paths = artifacts.check_run(
        args.dir, seconds=args.seconds, starts=args.starts, seed=args.seed,
        quick=args.quick, log=_log, video=args.video,
        **_robot_args(args),
    )  # fmt: skip
    print(check.summary(c))
    print(f"check: {c['wall_s']:.0f} s; " + ", ".join(str(p) for p in paths))
    line = check.describe_video(c, args.dir)
    if line is not None:
        print(line)
    return 0


# --- steer: a steering run's gait driven by commands (issue 23) --------------


def _add_steer(sub):
    p = sub.add_parser(
        "steer",
        help="walk a steering run's gait with speed and turn commands (MuJoCo C)",
        description="Walk the best of a run evolved with [physics] commands = "
        "true in MuJoCo C, its commands chosen each cycle: fixed (--speed, "
        "--turn), a time table (--schedule FILE: rows t,v,w), a heading to hold "
        "(--heading DEG) or waypoints to visit (--square SIDE, --waypoints FILE), "
        "the last two with a proportional heading controller; fixed and table "
        "yaw rates are held by a heading loop and speeds by a speed loop unless "
        "--open-loop. From standing, "
        "or --starts N perturbed starts. Writes steer.json, steer.png and "
        "steer.mp4 in --out (default RUN_DIR/steer) "
        "(cpgevo/analysis/steer_run.py). --targets instead walks the "
        "steering targets (speeds 0.05-0.20 m/s, yaw rates -0.3..0.3 rad/s, a "
        "1 m square) from --starts unseen perturbed starts (32) and writes "
        "targets.json and targets.md (cpgevo/analysis/steer_targets.py).",
    )
    p.add_argument("dir", metavar="RUN_DIR", help="a finished steering run folder")
    p.add_argument("--speed", type=float, help="forward speed command, m/s (0.1)")
    p.add_argument(
        "--turn",
        type=float,
        help="yaw-rate command, rad/s, > 0 turns left (0)",
    )
    p.add_argument(
        "--seconds", type=float, default=20.0, help="length of the walk (20)"
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--schedule", metavar="FILE", help="a command time table (CSV or JSON)"
    )
    g.add_argument(
        "--heading",
        type=float,
        metavar="DEG",
        help="hold this heading (deg, start's frame, > 0 left) at --speed",
    )
    g.add_argument(
        "--square",
        type=float,
        metavar="SIDE",
        help="walk a SIDE m square to the left at --speed",
    )
    g.add_argument(
        "--waypoints",
        metavar="FILE",
        help="a JSON list of [x, y] (m, start's frame) to visit at --speed",
    )
    g.add_argument(
        "--targets",
        action="store_true",
        help="walk the steering targets' commands from --starts unseen starts "
        "(32) and write targets.json and targets.md",
    )
    p.add_argument(
        "--gain",
        type=float,
        default=1.0,
        help="heading controller: rad/s of yaw rate per rad of error (1)",
    )
    p.add_argument(
        "--open-loop",
        action="store_true",
        help="send --speed/--turn or the table as they are: no heading loop "
        "holding the yaw rate, no speed loop on the CoM's speed",
    )
    p.add_argument(
        "--starts",
        type=int,
        help="walk N perturbed starts instead of standing (0; --targets: 32)",
    )
    p.add_argument(
        "--square-starts",
        type=int,
        help="--targets: the square's perturbed starts (8; 0 skips the square)",
    )
    p.add_argument(
        "--push",
        type=float,
        help="--targets: push every robot once, N*s sideways for 0.1 s, "
        "7.5-7.8 s into its walk, left and right in turn (0)",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.02,
        help="joint noise of the perturbed starts, rad (0.02)",
    )
    p.add_argument("--seed", type=int, default=1, help="the starts' seed (1)")
    p.add_argument("--out", help="output folder (RUN_DIR/steer)")
    p.add_argument(
        "--no-video", dest="video", action="store_false", help="skip steer.mp4"
    )
    _add_robot(p)


def _cmd_steer(args):
    import math

    from cpgevo.analysis import steer_run

    loops = not args.open_loop
    if args.targets:
        return _steer_targets(args, loops)
    for name in ("square_starts", "push"):
        if getattr(args, name) is not None:
            raise ConfigError(f"--{name.replace('_', '-')} goes with --targets")
    args.starts = 0 if args.starts is None else args.starts
    common = {
        "speed": 0.1 if args.speed is None else args.speed,
        "gain": args.gain,
        "track_turn": loops,
        "track_speed": loops,
    }
    if args.schedule:
        plan = steer_run.Plan(
            "table", table=steer_run.read_table(args.schedule), **common
        )
    elif args.heading is not None:
        plan = steer_run.Plan("heading", heading=math.radians(args.heading), **common)
    elif args.square is not None:
        plan = steer_run.Plan(
            "waypoints", waypoints=steer_run.square(args.square), **common
        )
    elif args.waypoints:
        pts = steer_run.read_waypoints(args.waypoints)
        plan = steer_run.Plan("waypoints", waypoints=pts, **common)
    else:
        plan = steer_run.Plan(
            "fixed", turn=0.0 if args.turn is None else args.turn, **common
        )
    rec, paths = steer_run.steer_run(
        args.dir,
        plan,
        args.seconds,
        starts=args.starts,
        noise=args.noise,
        seed=args.seed,
        out=args.out,
        video=args.video,
        log=_log,
        **_robot_args(args),
    )
    print("outputs: " + ", ".join(str(p) for p in paths))
    if "video_error" in rec:
        print(f"video: skipped ({rec['video_error']})")
    return 0


def _steer_targets(args, loops: bool):
    from cpgevo.analysis import steer_targets

    given = [f"--{n}" for n in ("speed", "turn") if getattr(args, n) is not None]
    if given:
        raise ConfigError(
            f"{' and '.join(given)}: --targets walks its own commands "
            "(speeds 0.05-0.20 m/s, yaw rates -0.3..0.3 rad/s)"
        )
    loop = {"track_turn": loops, "track_speed": loops}
    given = {  # the rest: steer_targets.evaluate's defaults
        k: getattr(args, k)
        for k in ("starts", "square_starts", "push")
        if getattr(args, k) is not None
    }
    rec, paths = steer_targets.evaluate_run(
        args.dir, out=args.out, seconds=args.seconds, noise=args.noise,
        seed=args.seed, loops=loop, log=_log, **given, **_robot_args(args),
    )  # fmt: skip
    print(steer_targets.table(rec))
    print(f"cpgevo steer: targets in {rec['wall_s']:.0f} s")
    print("outputs: " + ", ".join(str(p) for p in paths))
    return 0


_COMMANDS = {
    "simulate": (_add_simulate, _cmd_simulate),
    "walk": (_add_walk, _cmd_walk),
    "render": (_add_render, _cmd_render),
    "balance": (_add_balance, _cmd_balance),
    "evolve": (_add_evolve, _cmd_evolve),
    "resume": (_add_resume, _cmd_resume),
    "sweep": (_add_sweep, _cmd_sweep),
    "show": (_add_show, _cmd_show),
    "connections": (_add_connections, _cmd_connections),
    "screen": (_add_screen, _cmd_screen),
    "check": (_add_check, _cmd_check),
    "steer": (_add_steer, _cmd_steer),
}


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line, like every other user error (exit code 2)."""

    def error(self, message):
        hint = ""
        if message.startswith("unrecognized arguments:"):
            names = _option_names(self)
            for word in message.split(":", 1)[1].split():
                close = difflib.get_close_matches(word.split("=")[0], names, n=1)
                if word.startswith("-") and close:
                    hint = f" (did you mean {close[0]}?)"
                    break
        self.exit(
            EXIT_USER_ERROR,
            f"cpgevo: error: {message}{hint}; see `{self.prog} --help`\n",
        )


def _option_names(parser: argparse.ArgumentParser) -> list[str]:
    names = []
    for action in parser._actions:
        names.extend(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for p in action.choices.values():
                names.extend(_option_names(p))
    return names


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cpgevo",
        description="Evolve neural-oscillator gaits for a biped robot.",
    )
    parser.add_argument(
        "--debug", action="store_true", help="show tracebacks for user errors"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add, _ in _COMMANDS.values():
        add(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        setup_jax()
        if hasattr(args, "distributed"):  # evolve, resume, sweep: a run
            from cpgevo.evolve import sharding

            sharding.use_every_core()  # before the command touches JAX
            _join(args)
        return _COMMANDS[args.command][1](args) or 0
    except (CpgevoError, FileNotFoundError) as err:
        if args.debug:
            raise
        print(f"cpgevo: error: {err}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("cpgevo: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `cpgevo show DIR | head`: the reader left
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
