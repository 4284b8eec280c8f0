"""Benchmark of ``fitness.evaluate_population`` (the walker and Eqs. 8-13).

Measures, in one process, on the default ``FitnessConfig`` (T = 500 scored +
100 warm-up = 600 control steps of 0.01 s) and random genomes
(``genome.sample``):

- the jitted JAX evaluation at N = 64, 512, 5000: compile time apart, then the
  median of several runs; on one device, and on every core as a run does by
  default (``sharding.use_every_core``: one CPU device per core, the batch
  split over them, ``sharding.evaluate_sharded``), with the results compared;
- the vectorised numpy twin (``benchmarks/numpy_twin.py``, float32 like the
  JAX code) at the same N; it doubles as a check: fitness and terms must agree
  to 1e-4 with the JAX ones, except on rounding-sensitive genomes, which the
  float64 twin recognises (its float32 and float64 results differ);
- a per-genome Python loop on a slice, as a DEAP-style user evaluates: the
  numpy twin one genome at a time, and the jitted JAX function called with
  one genome at a time; extrapolated per genome;
- where the time of a JAX step goes: the same scan with only the oscillator,
  oscillator + gait, + forward kinematics, + walker, and the full fitness.

    python -m benchmarks.population            # about 3-5 minutes on 2 cores
    python -m benchmarks.population --quick    # N = 64, 512; well under 1 min

Timings on a shared machine are noisy: medians, CPU time beside wall time, and
ratios against baselines measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import numpy_twin
from cpgevo.cpg import gait, genome, oscillator
from cpgevo.evolve import sharding
from cpgevo.planar import fitness, walker2d

SIZES = (64, 512, 5000)
TOL = 1e-4


def _timed(fn, reps: int) -> tuple[float, float]:
    """Median wall and median CPU seconds of ``fn()`` over ``reps`` calls."""
    wall, cpu = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def _compile_and_time(fn, reps):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    wall, cpu = _timed(fn, reps)
    # The first call is compile + one run; compile alone is the difference.
    return max(first - wall, 0.0), wall, cpu


def machine() -> dict:
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "backend": jax.default_backend(),
    }


def _errors(a, b):
    """Per genome: the largest absolute difference over fitness and terms."""
    return np.maximum(np.abs(a[0] - b[0]), np.abs(a[1] - b[1]).max(axis=1))


def _stage_fn(stage: str, config, params, osc):
    """A jitted population scan that stops after ``stage`` of the step.

    Each stage folds what it computes into one number per genome, so XLA
    cannot drop the work.
    """
    geom = walker2d.geometry()
    walk = config.walk
    feet = walker2d.feet(geom, walk)
    total = config.warmup_steps + config.n_steps

    def one(genes):
        W, mu = genome.decode(genes)
        c0 = walker2d.walk_start(geom, walk, mu)
        a0 = fitness.init_sums()

        def body(carry, t):
            s, w, f, a, sink = carry
            s, y = oscillator.step_control(W, osc, s)
            if stage == "oscillator":
                return (s, w, f, a, sink + y.sum()), None
            q = gait.leg_targets(y, mu, walk.reading, feet)
            if stage == "+ gait":
                return (s, w, f, a, sink + q.sum()), None
            if stage == "+ kinematics":
                kin = walker2d.leg_kinematics(geom, q)
                out = kin.sole.sum() + kin.com.sum() + kin.joints[:, 4].sum()
                return (s, w, f, a, sink + out), None
            w, obs = walker2d.step(geom, w, q)
            if stage == "+ walker":
                out = obs.trunk.sum() + obs.com.sum() + obs.swing.sum()
                return (s, w, f, a, sink + out + obs.swing_ankle.sum()), None
            f, _, out = walker2d.zmp_step(geom, walk, f, obs)
            if stage == "+ ZMP":
                return (s, w, f, a, sink + out), None
            scored = t >= config.warmup_steps
            a = fitness.accumulate(a, obs, out, params, scored, config)
            return (s, w, f, a, sink), None

        carry = (c0.osc, c0.walker, c0.com_filter, a0, jnp.zeros((), jnp.float32))
        (_, _, _, a, sink), _ = jax.lax.scan(body, carry, jnp.arange(total))
        if stage == "full":
            return fitness.terms_from(a, params, config.n_steps).sum()
        return sink

    return jax.jit(jax.vmap(one))


STAGES = ("oscillator", "+ gait", "+ kinematics", "+ walker", "+ ZMP", "full")


def profile(n: int, reps: int, config=None) -> dict:
    """us per genome-step of the scan cut after each stage (interleaved runs)."""
    config = fitness.default_config() if config is None else config
    params, osc = fitness.default_params(), oscillator.default_params()
    genes = genome.sample(jax.random.key(1), n)
    fns = {s: _stage_fn(s, config, params, osc) for s in STAGES}
    compile_s = {}
    for s, fn in fns.items():
        t = time.perf_counter()
        jax.block_until_ready(fn(genes))
        compile_s[s] = time.perf_counter() - t
    wall = {s: [] for s in STAGES}
    cpu = {s: [] for s in STAGES}
    for _ in range(reps):  # interleaved: load changes hit every stage alike
        for s, fn in fns.items():
            w, c = _timed(lambda fn=fn: fn(genes), 1)
            wall[s].append(w)
            cpu[s].append(c)
    work = n * (config.warmup_steps + config.n_steps) / 1e6
    return {
        "n": n,
        "stages": {
            s: {
                "wall_us": statistics.median(wall[s]) / work,
                "cpu_us": statistics.median(cpu[s]) / work,
                "first_call_s": compile_s[s],
            }
            for s in STAGES
        },
    }


def run(quick: bool = False) -> dict:
    """Run the benchmark; returns a JSON-able dict for ``markdown``.

    Call it before anything in the process starts JAX (as ``python -m
    benchmarks`` does), so that the default devices are a run's: one per core.
    """
    sharding.use_every_core()
    n_dev = len(sharding.resolve_devices(0))
    config = fitness.default_config()
    params, osc = fitness.default_params(), oscillator.default_params()
    steps = config.warmup_steps + config.n_steps
    sizes = SIZES[:2] if quick else SIZES
    jax_reps = 3 if quick else 7
    slice_n = 2 if quick else 8
    genes_all = np.asarray(genome.sample(jax.random.key(0), max(sizes)))

    # Per-genome loops (DEAP style) on a slice, extrapolated per genome.
    sl = genes_all[:slice_n]
    one_jax = jax.jit(lambda g: fitness.evaluate(g[None], params, config, osc))
    jax.block_until_ready(one_jax(sl[0]))
    t = time.perf_counter()
    for g in sl:
        jax.block_until_ready(one_jax(g))
    loop_jax = (time.perf_counter() - t) / slice_n
    t = time.perf_counter()
    for g in sl:
        numpy_twin.evaluate_one(g, config, params, osc, dtype=np.float32)
    loop_np = (time.perf_counter() - t) / slice_n

    def per_row(g):  # one function object: evaluate_sharded reuses its program
        return fitness.evaluate(g, params, config, osc)

    rows = []
    for n in sizes:
        genes = genes_all[:n]
        genes_j = jnp.asarray(genes)
        compile_s, wall, cpu = _compile_and_time(
            lambda genes_j=genes_j: fitness.evaluate_population(
                genes_j, config, params, osc
            ),
            jax_reps,
        )
        res = fitness.evaluate_population(genes_j, config, params, osc)
        ref = (np.asarray(res.fitness), np.asarray(res.terms))
        every = None
        if n_dev > 1:
            run_all = lambda genes_j=genes_j: sharding.evaluate_sharded(  # noqa: E731
                per_row, genes_j, 0
            )
            all_compile, all_wall, all_cpu = _compile_and_time(run_all, jax_reps)
            got = run_all()
            # The same program on one device: evaluate_population passes the
            # parameters as arguments, the closure bakes them in as constants,
            # which XLA folds in another order (other last bits).
            one = sharding.evaluate_sharded(per_row, genes_j, 1)
            ref1 = (np.asarray(one.fitness), np.asarray(one.terms))
            every = {
                "devices": n_dev,
                "compile_s": all_compile,
                "wall_s": all_wall,
                "cpu_s": all_cpu,
                "fitness_differ": int(np.sum(np.asarray(got.fitness) != ref1[0])),
                "terms_differ": int(
                    np.sum(np.any(np.asarray(got.terms) != ref1[1], 1))
                ),
                "max_fitness_diff": float(
                    np.max(np.abs(np.asarray(got.fitness) - ref1[0]))
                ),
            }
        twin_reps = 1 if (quick or n >= 5000) else 3
        twin = []

        def run_twin(genes=genes, twin=twin):
            twin[:] = numpy_twin.evaluate(genes, config, params, osc, dtype=np.float32)

        twin_wall, twin_cpu = _timed(run_twin, twin_reps)
        t = time.perf_counter()
        diag = {}
        twin64 = numpy_twin.evaluate(genes, config, params, osc, diagnostics=diag)
        twin64_wall = time.perf_counter() - t
        err32 = _errors(twin, ref)
        err64 = _errors(twin64, ref)
        # Rounding sensitivity, judged by the twin alone: its float32 and
        # float64 runs differ, or a switch test came within 1e-6 m of the floor.
        precision = _errors(twin64, twin) > 1e-5
        near = diag["switch_margin"] < 1e-6
        bad = err64 > TOL
        unflagged = ~(precision | near)
        rows.append(
            {
                "n": n,
                "compile_s": compile_s,
                "jax_wall_s": wall,
                "jax_cpu_s": cpu,
                "jax_reps": jax_reps,
                "twin_wall_s": twin_wall,
                "twin_cpu_s": twin_cpu,
                "twin_reps": twin_reps,
                "twin64_wall_s": twin64_wall,
                "agree_f64": int(np.sum(~bad)),
                "agree_f32": int(np.sum(err32 <= TOL)),
                "flag_precision": int(precision.sum()),
                "flag_near": int(near.sum()),
                "bad_precision": int(np.sum(bad & precision)),
                "bad_near_only": int(np.sum(bad & near & ~precision)),
                "bad_unflagged": int(np.sum(bad & unflagged)),
                "max_err_unflagged": float(err64[unflagged].max(initial=0.0)),
                "max_err_precision_ok": float(err64[~precision].max(initial=0.0)),
                "every_core": every,
            }
        )
        every_s = f", every core {every['wall_s']:.3f} s" if every else ""
        print(f"N = {n}: jax {wall:.3f} s{every_s}, twin {twin_wall:.3f} s", flush=True)

    prof = profile(512 if quick else 5000, 3 if quick else 5, config)
    return {
        "machine": machine(),
        "devices": n_dev,
        "steps": steps,
        "config": {"n_steps": config.n_steps, "warmup_steps": config.warmup_steps},
        "loop": {
            "slice": slice_n,
            "numpy_s_per_genome": loop_np,
            "jax_s_per_genome": loop_jax,
        },
        "rows": rows,
        "profile": prof,
        "quick": quick,
    }


def markdown(results: dict) -> str:
    """The results as markdown: machine, table, agreement, profile."""
    m, steps = results["machine"], results["steps"]
    loop = results["loop"]
    us = lambda s, n: s / (n * steps) * 1e6  # noqa: E731
    out = [
        f"Machine: {m['cpu']}, {m['cores']} cores, backend {m['backend']}; "
        f"jax {m['jax']}, numpy {m['numpy']}, Python {m['python']}.",
        f"Walk: {results['config']['n_steps']} scored + "
        f"{results['config']['warmup_steps']} warm-up = {steps} control steps; "
        "random genomes (`genome.sample`). JAX and the twin's timed runs in "
        "float32.",
        "",
        "| N | JAX genomes/s | JAX us / genome-step (wall, cpu) | compile s "
        "| numpy twin genomes/s | twin us / genome-step | JAX vs twin "
        "| JAX vs numpy per-genome loop | JAX vs JAX per-genome loop |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results["rows"]:
        n = r["n"]
        out.append(
            f"| {n} | {n / r['jax_wall_s']:,.0f} | {us(r['jax_wall_s'], n):.3f}, "
            f"{us(r['jax_cpu_s'], n):.3f} | {r['compile_s']:.1f} "
            f"| {n / r['twin_wall_s']:,.0f} | {us(r['twin_wall_s'], n):.3f} "
            f"| {r['twin_wall_s'] / r['jax_wall_s']:.1f}x "
            f"| {loop['numpy_s_per_genome'] * n / r['jax_wall_s']:,.0f}x "
            f"| {loop['jax_s_per_genome'] * n / r['jax_wall_s']:,.1f}x |"
        )
    every = [r for r in results["rows"] if r.get("every_core")]
    if every:
        d = every[0]["every_core"]["devices"]
        out += [
            "",
            f"Every core, as a run evaluates by default ({d} CPU devices, one per "
            "core, `sharding.use_every_core`; the batch split over them, "
            "`sharding.evaluate_sharded`), against the 1-device rows above:",
            "",
            "| N | genomes/s | us / genome-step (wall, cpu) | vs twin | vs 1 device "
            "| fitness = 1 device's (same program) | terms = 1 device's |",
            "| --- | ---: | --- | ---: | ---: | --- | --- |",
        ]
        for r in every:
            e, n = r["every_core"], r["n"]
            fit = (
                "yes"
                if not e["fitness_differ"]
                else f"{e['fitness_differ']} differ, by <= {e['max_fitness_diff']:.1e}"
            )
            terms = (
                "yes" if not e["terms_differ"] else f"{e['terms_differ']} rows differ"
            )
            out.append(
                f"| {n} | {n / e['wall_s']:,.0f} | {us(e['wall_s'], n):.3f}, "
                f"{us(e['cpu_s'], n):.3f} | {r['twin_wall_s'] / e['wall_s']:.1f}x "
                f"| {r['jax_wall_s'] / e['wall_s']:.2f}x | {fit} | {terms} |"
            )
    out += [
        "",
        f"JAX: median of {results['rows'][0]['jax_reps']} runs after the "
        "compiling call (compile = first call minus the median). Twin: median "
        "of 3 runs at N < 5000, one run at 5000"
        + (" (quick: one run everywhere)" if results["quick"] else "")
        + ". Per-genome loops: "
        f"{loop['slice']} genomes one at a time, "
        f"{loop['numpy_s_per_genome'] * 1e3:.1f} ms per genome (numpy twin) and "
        f"{loop['jax_s_per_genome'] * 1e3:.2f} ms per genome (jitted JAX, "
        "N = 1 per call), extrapolated to N.",
        "",
        f"Agreement with the float64 twin (fitness and all six terms within {TOL:g}):",
        "",
        "| N | agree (f64 twin) | agree (f32 twin) | twin f32 != f64 (all; "
        "of the disagreeing) | switch within 1e-6 m (all; of the disagreeing, "
        "not f32 != f64) | disagreeing, unflagged | max error, unflagged |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results["rows"]:
        out.append(
            f"| {r['n']} | {r['agree_f64']} | {r['agree_f32']} "
            f"| {r['flag_precision']}; {r['bad_precision']} "
            f"| {r['flag_near']}; {r['bad_near_only']} | {r['bad_unflagged']} "
            f"| {r['max_err_unflagged']:.1e} |"
        )
    out += [
        "",
        "Flags come from the twin alone: its float32 and float64 results differ "
        "by more than 1e-5 (the walk is rounding-sensitive), or a support "
        "switch was tested with a descending swing foot within 1e-6 m of the "
        "floor (float32 codes with another operation order can switch a step "
        "apart; many standing genomes have exact ties at 0 m and still agree).",
        "",
        f"Where a JAX step goes (N = {results['profile']['n']}, the scan cut "
        "after each stage, interleaved runs, medians):",
        "",
        "| scan body up to | wall us / genome-step | cpu us / genome-step "
        "| first call s |",
        "| --- | --- | --- | --- |",
    ]
    for s, v in results["profile"]["stages"].items():
        out.append(
            f"| {s} | {v['wall_us']:.3f} | {v['cpu_us']:.3f} "
            f"| {v['first_call_s']:.1f} |"
        )
    return "\n".join(out) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="N = 64, 512, fewer runs")
    p.add_argument("--json", metavar="PATH", help="also write the raw results")
    args = p.parse_args(argv)
    results = run(quick=args.quick)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    print(markdown(results))


if __name__ == "__main__":
    main()
