"""Scaling of the population evaluation (``fitness.evaluate``) and its roofline.

Three measurements, in genome-steps/s (one genome walked one 0.01 s control
step; an evaluation of N genomes over T steps is N * T genome-steps):

- against N (64 .. 20 000 genomes), one device, jitted ``fitness.evaluate``;
- against the device count (1, 2, 4 forced CPU devices,
  ``XLA_FLAGS=--xla_force_host_platform_device_count=4``, in a subprocess),
  ``cpgevo.evolve.sharding.evaluate_sharded`` at a fixed N;
- as a run evaluates by default (a subprocess with no XLA flag that calls
  ``sharding.use_every_core``: one CPU device per core) at N = 5000, against
  one of its devices, interleaved;
- the FLOPs of one genome-step, counted by hand from the code and by XLA
  (``jit(...).lower(...).compile().cost_analysis()`` of each stage: XLA counts
  a loop body once, so the stages are compiled apart and the oscillator's
  substeps multiplied in), and the compute roofline they give on this CPU.

    python -m benchmarks.scaling            # about 2-4 minutes on 2 cores
    python -m benchmarks.scaling --quick    # smaller N, fewer runs
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax

from cpgevo import jaxcache

jaxcache.setup()

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cpgevo.cpg import gait, genome, oscillator  # noqa: E402
from cpgevo.evolve import sharding  # noqa: E402
from cpgevo.planar import fitness, walker2d  # noqa: E402

SIZES = (64, 256, 1024, 4096, 20000)
DEVICES = (1, 2, 4)
# A shorter walk than the default 600 steps: throughput per genome-step does
# not depend on T once T is past a few steps, and N = 20 000 stays quick.
WALK = fitness.FitnessConfig(n_steps=100, warmup_steps=20)


# --- FLOPs -----------------------------------------------------------------


def flops_by_hand(osc: oscillator.OscillatorParams) -> dict[str, float]:
    """FLOPs per genome per control step of the oscillator, from the code.

    One Eq. (1)-(2) derivative: the 12 x 12 matvec ``W @ y`` (144 multiplies,
    132 adds, counted 2 * 144), ``y = max(x, 0)`` (12), ``dx`` (6 ops x 12),
    ``dv`` (3 ops x 12): 408. RK4: 4 derivatives (1632), 3 stage inputs
    ``x + (h/2) k`` on x and v (2 ops x 24 x 3 = 144) and the final
    combination (7 ops x 24 = 168): 1944 per substep, times ``n_substeps``.
    """
    deriv = 2 * 144 + 12 + 6 * 12 + 3 * 12
    rk4 = 4 * deriv + 3 * 2 * 24 + 7 * 24
    euler = deriv + 2 * 24
    per_sub = rk4 if osc.method == "rk4" else euler
    return {
        "derivative": deriv,
        "substep": per_sub,
        "oscillator": per_sub * osc.n_substeps,
    }


def _cost(fn, *args) -> dict[str, float]:
    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(analysis, list | tuple):  # older JAX: one dict per module
        analysis = analysis[0] if analysis else {}
    analysis = analysis or {}
    return {
        "flops": float(analysis.get("flops", float("nan"))),
        "transcendentals": float(analysis.get("transcendentals", 0.0)),
        "bytes": float(analysis.get("bytes accessed", float("nan"))),
    }


def flops_by_xla(n: int = 256, osc=None, config=None) -> dict[str, dict]:
    """XLA's cost analysis of each stage of one control step, per genome."""
    osc = oscillator.default_params() if osc is None else osc
    config = WALK if config is None else config
    params, geom = fitness.default_params(), walker2d.geometry()
    genes = genome.sample(jax.random.key(0), n)
    W, mu = jax.vmap(genome.decode)(genes)
    s0 = jax.vmap(lambda _: oscillator.default_state())(jnp.arange(n))
    y = jax.vmap(lambda s: oscillator.output(s.x))(s0)
    walk = config.walk
    feet = walker2d.feet(geom, walk)

    def targets(y, mu):
        return gait.leg_targets(y, mu, walk.reading, feet)

    q = jax.vmap(targets)(y, mu)
    w0 = jax.vmap(lambda q: walker2d.init(geom, q))(q)
    _, obs = jax.vmap(lambda w, q: walker2d.step(geom, w, q))(w0, q)
    f0 = jax.vmap(walker2d.com_filter_init)(obs.com)

    def zmp_distance(f, o):
        return walker2d.zmp_step(geom, walk, f, o)[2]

    zmp_out = jax.vmap(zmp_distance)(f0, obs)
    acc0 = jax.vmap(lambda _: fitness.init_sums())(jnp.arange(n))
    stages = {
        "oscillator substep": _cost(
            jax.vmap(lambda W, s: oscillator.integrate_step(W, osc, s)), W, s0
        ),
        "gait (Eqs. 4-6), crossing rule": _cost(jax.vmap(targets), y, mu),
        "walker FK + support": _cost(
            jax.vmap(lambda w, q: walker2d.step(geom, w, q)), w0, q
        ),
        "ZMP (filter, support distance)": _cost(jax.vmap(zmp_distance), f0, obs),
        "fitness sums": _cost(
            jax.vmap(lambda a, o, z: fitness.accumulate(a, o, z, params, True, config)),
            acc0,
            obs,
            zmp_out,
        ),
    }
    out = {k: {m: v / n for m, v in c.items()} for k, c in stages.items()}
    total = {
        m: osc.n_substeps * out["oscillator substep"][m]
        + sum(v[m] for k, v in out.items() if k != "oscillator substep")
        for m in ("flops", "transcendentals", "bytes")
    }
    out["control step (total)"] = total
    return out


def cpu_peak() -> dict:
    """Peak float32 FLOP/s estimate: cores x clock x SIMD lanes x 2 (one FMA
    per cycle per core at the full vector width; Zen 4 and most Xeons have
    two FMA pipes at 256 bits, so this is within 2x either way)."""
    model, mhz, flags = "unknown", float("nan"), set()
    try:
        text = Path("/proc/cpuinfo").read_text()
        for line in text.splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and model == "unknown":
                model = value.strip()
            elif key == "cpu MHz" and not np.isfinite(mhz):
                mhz = float(value)
            elif key == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    cores = len(os.sched_getaffinity(0))
    return {
        "cpu": model,
        "cores": cores,
        "ghz": mhz / 1e3,
        "lanes": lanes,
        "peak_flops": cores * mhz * 1e6 * lanes * 2,
    }


# --- throughput --------------------------------------------------------------


def _median_s(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def throughput_vs_n(sizes=SIZES, reps: int = 3, config=WALK) -> list[dict]:
    params, osc = fitness.default_params(), oscillator.default_params()
    steps = config.warmup_steps + config.n_steps
    genes_all = genome.sample(jax.random.key(0), max(sizes))
    rows = []
    for n in sizes:
        genes = genes_all[:n]
        t = time.perf_counter()
        jax.block_until_ready(fitness.evaluate_population(genes, config, params, osc))
        first = time.perf_counter() - t
        s = _median_s(
            lambda g=genes: fitness.evaluate_population(g, config, params, osc),
            reps if n < 20000 else 2,
        )
        rows.append(
            {"n": n, "s": s, "compile_s": max(first - s, 0.0), "rate": n * steps / s}
        )
        print(f"scaling: N = {n}: {n * steps / s:,.0f} genome-steps/s", flush=True)
    return rows


def _devices_child(n: int, reps: int) -> None:
    """In the subprocess (4 forced devices): rate at 1, 2, 4 devices."""
    params, osc, config = fitness.default_params(), oscillator.default_params(), WALK
    steps = config.warmup_steps + config.n_steps
    genes = genome.sample(jax.random.key(0), n)

    def evaluate(g):
        return fitness.evaluate(g, params, config, osc)

    rows, ref = [], None
    for d in DEVICES:
        run = lambda d=d: sharding.evaluate_sharded(evaluate, genes, d)  # noqa: E731
        t = time.perf_counter()
        out = jax.block_until_ready(run())
        first = time.perf_counter() - t
        s = _median_s(run, reps)
        fit, terms = np.asarray(out.fitness), np.asarray(out.terms)
        ref = (fit, terms) if ref is None else ref
        rows.append(
            {
                "devices": d,
                "n": n,
                "s": s,
                "compile_s": max(first - s, 0.0),
                "rate": n * steps / s,
                "same_as_1": bool(np.array_equal(fit, ref[0])),
                "terms_same_as_1": bool(np.array_equal(terms, ref[1])),
                "fitness_max_diff": float(np.abs(fit - ref[0]).max()),
                "fitness_n_diff": int(np.sum(fit != ref[0])),
            }
        )
    print("DEVICES " + json.dumps(rows), flush=True)


def _default_child(n: int, reps: int) -> None:
    """In the subprocess (no flag): every core, as a run, against 1 device."""
    sharding.use_every_core()
    params, osc, config = fitness.default_params(), oscillator.default_params(), WALK
    steps = config.warmup_steps + config.n_steps
    genes = genome.sample(jax.random.key(0), n)

    def evaluate(g):
        return fitness.evaluate(g, params, config, osc)

    runs = {
        d: (lambda d=d: sharding.evaluate_sharded(evaluate, genes, d)) for d in (0, 1)
    }
    outs = {d: jax.block_until_ready(fn()) for d, fn in runs.items()}
    times = {0: [], 1: []}
    for _ in range(reps):  # interleaved: load changes hit both alike
        for d, fn in runs.items():
            times[d].append(_median_s(fn, 1))
    row = {
        "devices": len(sharding.resolve_devices(0)),
        "n": n,
        "rate": n * steps / statistics.median(times[0]),
        "rate_1": n * steps / statistics.median(times[1]),
        "same_as_1": bool(np.array_equal(outs[0].fitness, outs[1].fitness)),
    }
    print("DEFAULT " + json.dumps(row), flush=True)


def _child(flag: str, tag: str, n: int, reps: int, env: dict):
    """Run this module with ``flag`` in a subprocess; its ``tag`` JSON line."""
    env = {**env, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.scaling", flag, str(n), "--reps", str(reps)],
        capture_output=True, text=True, env=env, timeout=900,
    )  # fmt: skip
    lines = [x for x in proc.stdout.splitlines() if x.startswith(tag + " ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{flag} subprocess failed: {proc.stderr[-2000:]}")
    return json.loads(lines[-1][len(tag) + 1 :])


def throughput_default(n: int = 5000, reps: int = 5) -> dict:
    """As a run evaluates with no flag: one CPU device per core."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.pop(sharding.CPU_DEVICES_ENV, None)
    return _child("--default-child", "DEFAULT", n, reps, env)


def throughput_vs_devices(n: int = 4096, reps: int = 3) -> list[dict]:
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()
    return _child("--devices-child", "DEVICES", n, reps, env)


def run(quick: bool = False, plot: str | os.PathLike | None = None) -> dict:
    """Every measurement; writes the plot to ``plot`` when given."""
    sizes = SIZES[:3] + (SIZES[-1],) if quick else SIZES
    reps = 2 if quick else 5
    result = {
        "walk_steps": WALK.warmup_steps + WALK.n_steps,
        "hand": flops_by_hand(oscillator.default_params()),
        "xla": flops_by_xla(),
        "cpu": cpu_peak(),
        "vs_n": throughput_vs_n(sizes, reps),
        "vs_devices": throughput_vs_devices(1024 if quick else 4096, reps),
        "default": throughput_default(1024 if quick else 5000, reps),
        "backend": jax.default_backend(),
    }
    if plot is not None:
        plot_scaling(result, plot)
        result["plot"] = str(plot)
    return result


def roofline_rate(result: dict) -> float:
    """Compute-bound ceiling in genome-steps/s: peak FLOP/s / FLOPs per step."""
    return result["cpu"]["peak_flops"] / result["xla"]["control step (total)"]["flops"]


def plot_scaling(result: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    roof = roofline_rate(result)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    n = [r["n"] for r in result["vs_n"]]
    a.loglog(n, [r["rate"] for r in result["vs_n"]], "o-", label="measured")
    a.axhline(roof, color="k", ls="--", label="compute roofline (XLA FLOPs)")
    a.set_xlabel("genomes N")
    a.set_ylabel("genome-steps / s")
    a.set_title(f"evaluation throughput, 1 {result['backend']} device")
    a.legend()
    d = [r["devices"] for r in result["vs_devices"]]
    rate = [r["rate"] for r in result["vs_devices"]]
    b.plot(d, rate, "o-", label=f"measured (N = {result['vs_devices'][0]['n']})")
    b.plot(d, [rate[0] * x for x in d], ":", color="gray", label="linear from 1")
    cores = result["cpu"]["cores"]
    b.plot(
        d,
        [rate[0] * min(x, cores) for x in d],
        "--",
        color="k",
        label=f"{cores} cores shared",
    )
    b.set_xlabel("forced CPU devices")
    b.set_ylabel("genome-steps / s")
    b.set_xticks(d)
    b.set_title("sharded over the population axis")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(result: dict, plot_name: str | None = None) -> str:
    cpu, hand, xla = result["cpu"], result["hand"], result["xla"]
    roof = roofline_rate(result)
    out = [
        f"Walk of {result['walk_steps']} control steps; genome-steps/s = N x "
        "steps / median wall time (compile excluded).",
        "",
        "FLOPs per genome per control step:",
        "",
        "| stage | XLA flops | XLA transcendentals | by hand |",
        "| --- | ---: | ---: | ---: |",
    ]
    for k, v in xla.items():
        by_hand = {
            "oscillator substep": f"{hand['substep']:,}",
            "control step (total)": f"{hand['oscillator']:,} (oscillator only)",
        }.get(k, "-")
        out.append(
            f"| {k} | {v['flops']:,.0f} | {v['transcendentals']:,.0f} | {by_hand} |"
        )
    out += [
        "",
        f"The oscillator is {hand['oscillator']:,} of the "
        f"{xla['control step (total)']['flops']:,.0f} FLOPs "
        f"(x {oscillator.default_params().n_substeps} substeps). CPU peak "
        f"estimate: {cpu['cores']} cores x {cpu['ghz']:.2f} GHz x "
        f"{cpu['lanes']} float32 lanes x 2 (FMA) = {cpu['peak_flops'] / 1e9:,.0f} "
        f"GFLOP/s, so the compute roofline is {roof:,.0f} genome-steps/s.",
        "",
        "| N | genome-steps/s | s per evaluation | compile s | of roofline |",
        "| ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in result["vs_n"]:
        out.append(
            f"| {r['n']:,} | {r['rate']:,.0f} | {r['s']:.3f} | {r['compile_s']:.1f} "
            f"| {r['rate'] / roof:.1%} |"
        )
    out += [
        "",
        "Against the device count (forced CPU devices sharing this machine's "
        f"{cpu['cores']} cores; `cpgevo.evolve.sharding.evaluate_sharded`):",
        "",
        "| devices | N | genome-steps/s | vs 1 device | terms = 1 device's "
        "| fitness = 1 device's |",
        "| ---: | ---: | ---: | ---: | --- | --- |",
    ]
    base = result["vs_devices"][0]["rate"]
    for r in result["vs_devices"]:
        same = (
            "yes"
            if r["same_as_1"]
            else (f"{r['fitness_n_diff']} differ, by <= {r['fitness_max_diff']:.1e}")
        )
        out.append(
            f"| {r['devices']} | {r['n']:,} | {r['rate']:,.0f} | "
            f"{r['rate'] / base:.2f}x | "
            f"{'yes' if r.get('terms_same_as_1') else 'NO'} | {same} |"
        )
    out += [
        "",
        "Terms are each genome's walk (Eqs. 8-12); the fitness is Eq. (13)'s "
        "weighted sum of them, which XLA:CPU rounds differently in the "
        "partitioned program at large per-device batches (docs/scaling.md).",
    ]
    d = result.get("default")
    if d:
        out += [
            "",
            f"As a run evaluates by default (no flag: {d['devices']} CPU devices, "
            "one per core, `sharding.use_every_core`), N = "
            f"{d['n']:,}: {d['rate']:,.0f} genome-steps/s, {d['rate'] / roof:.1%} of "
            f"the roofline, {d['rate'] / d['rate_1']:.2f}x one of its devices "
            f"({d['rate_1']:,.0f}, interleaved in the same process); fitness "
            f"{'equal' if d['same_as_1'] else 'NOT equal'} to the 1-device run's.",
        ]
    if plot_name:
        out += ["", f"![scaling curves]({plot_name})"]
    return "\n".join(out) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer sizes and runs")
    p.add_argument("--plot", default=None, help="write the plot here (PNG)")
    p.add_argument("--reps", type=int, default=3, help=argparse.SUPPRESS)
    p.add_argument("--devices-child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--default-child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.devices_child is not None:
        _devices_child(args.devices_child, args.reps)
        return
    if args.default_child is not None:
        _default_child(args.default_child, args.reps)
        return
    result = run(args.quick, args.plot)
    print(markdown(result, args.plot and Path(args.plot).name))


if __name__ == "__main__":
    main()
