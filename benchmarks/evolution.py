"""Benchmark of the SSGA driver (Eq. 14 on the fitness of Eqs. 8-13).

Measures, in one process on the same fitness and evaluation time T:

- the jitted ``lax.scan`` chunk with k = 1 (the paper's SSGA; its
  ``[evolution] speculative`` batches off and on) and with batched k, in
  generations/s and children/s (medians over repeats, compile excluded and
  reported apart);
- the paper preset shortened to ``--spec-generations`` (N = 5000) with the
  speculative k = 1 loop off and on, side by side, and whether both end in the
  same state and best genome;
- the initial population's batch evaluation (N = 5000 walks);
- a straightforward numpy/Python SSGA (a Python loop over generations, numpy
  operators, one call of the jitted ``fitness.evaluate_population`` per
  generation) as the baseline;
- the paper preset's wall time (5000 initial walks + 30000 k = 1 generations):
  extrapolated from the measured parts, or measured end to end with ``--full``.

    python benchmarks/evolution.py                 # about 3-4 minutes on 2 cores
    python benchmarks/evolution.py --full          # plus the paper preset run
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo import jaxcache
from cpgevo.cpg import genome
from cpgevo.evolve import config, evolution
from cpgevo.planar import fitness


def _median_time(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _cfg(
    population: int, generations: int, children: int, chunk: int, speculative=True
):
    cfg = config.preset("paper")
    return dataclasses.replace(
        cfg,
        evolution=dataclasses.replace(
            cfg.evolution,
            population=population,
            generations=generations,
            children=children,
            speculative=speculative,
        ),
        run=dataclasses.replace(cfg.run, chunk=chunk, checkpoint_every=chunk),
    )


def bench_jax(population, children, chunk, reps, speculative=True):
    """Median generations/s of one jitted chunk; returns (gens/s, compile s)."""
    cfg = _cfg(population, 30000, children, chunk, speculative)
    ev = evolution.default_evaluator()
    fp = evolution.fitness_params(cfg.fitness_params)
    init = evolution._initial_fn(cfg, ev, False)
    rs = init(jax.random.key(0), fp)
    jax.block_until_ready(rs)
    run = evolution._chunk_fn(cfg, ev, False)
    stop = (jnp.int32(cfg.evolution.generations), jnp.int32(0), jnp.bool_(False),
            jnp.bool_(False))
    t = time.perf_counter()
    state = {"rs": jax.block_until_ready(run(rs, fp, *stop)[0])}
    compile_s = time.perf_counter() - t

    def once():
        state["rs"] = jax.block_until_ready(run(state["rs"], fp, *stop)[0])

    return chunk / _median_time(once, reps), compile_s


def bench_speculative(population, generations, widths, chunk=1000):
    """The paper preset shortened to ``generations`` (same N and chunk), run
    with ``evolution.speculative`` off and on at each batch width in
    ``widths``, from the same initial population. Returns one dict per
    setting (the first is off): generations/s, compile s, the final best
    fitness, and whether the final state (population, fitness, terms, key,
    snapshots) and the best genome equal the setting off's bit for bit."""
    base = _cfg(population, generations, 1, chunk)
    ev = evolution.default_evaluator()
    fp = evolution.fitness_params(base.fitness_params)
    rs0 = evolution._initial_fn(base, ev, False)(jax.random.key(0), fp)
    jax.block_until_ready(rs0)
    stop = (jnp.int32(generations), jnp.int32(0), jnp.bool_(False), jnp.bool_(False))
    rows, ref = [], None
    for width in (None, *widths):
        spec = {"speculative": width is not None, "speculative_batch": width or 1}
        cfg = dataclasses.replace(
            base, evolution=dataclasses.replace(base.evolution, **spec)
        )
        t = time.perf_counter()
        run = evolution._chunk_fn(cfg, ev, False).lower(rs0, fp, *stop).compile()
        compile_s = time.perf_counter() - t
        rs = rs0
        t = time.perf_counter()
        for _ in range(-(-generations // chunk)):
            rs = run(rs, fp, *stop)[0]
        jax.block_until_ready(rs)
        gps = generations / (time.perf_counter() - t)
        tree = evolution.state_to_tree(rs)
        best = int(np.argmin(tree["fitness"]))
        ref = ref or (tree, best)
        rows.append(
            {
                "setting": "off" if width is None else f"on, B = {width}",
                "generations_per_s": gps,
                "compile_s": compile_s,
                "best_fitness": float(tree["fitness"][best]),
                "same_state": all(np.array_equal(tree[k], ref[0][k]) for k in tree),
                "same_best_genome": np.array_equal(
                    tree["genes"][best], ref[0]["genes"][ref[1]]
                ),
            }
        )
    return rows


def speculative_markdown(rows, population, generations) -> str:
    off = rows[0]["generations_per_s"]
    out = [
        f"paper preset shortened to {generations} generations (N = {population}, "
        "k = 1, chunk 1000), `[evolution] speculative` off and on, same process:",
        "",
        "| setting | generations/s | vs off | best fitness | same state, genome |",
        "| --- | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        same = f"{'yes' if r['same_state'] else 'no'}, "
        same += "yes" if r["same_best_genome"] else "no"
        out.append(
            f"| {r['setting']} | {r['generations_per_s']:,.1f} "
            f"| {r['generations_per_s'] / off:.2f}x | {r['best_fitness']:.7g} "
            f"| {same} |"
        )
    return "\n".join(out)


def bench_initial(population, reps):
    cfg = _cfg(population, 30000, 1, 10)
    ev = evolution.default_evaluator()
    fp = evolution.fitness_params(cfg.fitness_params)
    init = evolution._initial_fn(cfg, ev, False)
    jax.block_until_ready(init(jax.random.key(0), fp))
    return _median_time(
        lambda: jax.block_until_ready(init(jax.random.key(1), fp)), reps
    )


def numpy_ssga(population, generations, seed=0):
    """The baseline: the paper's SSGA as a plain Python loop with numpy."""
    cfg = config.preset("paper")
    fc, osc = cfg.fitness, cfg.oscillator
    fp = evolution.fitness_params(cfg.fitness_params)
    rng = np.random.default_rng(seed)
    low, high = cfg.bounds.low(), cfg.bounds.high()
    genes = rng.uniform(low, high, size=(population, genome.N_GENES)).astype(np.float32)
    fit = np.asarray(fitness.evaluate_population(genes, fc, fp, osc).fitness).copy()
    n_gen = cfg.evolution.generations
    for t in range(generations):
        best, worst = int(np.argmin(fit)), int(np.argmax(fit))
        partner = genes[rng.integers(population)]
        r = rng.uniform(0.0, 0.5)
        from_partner = rng.uniform(size=genome.N_GENES) < r
        anneal = (n_gen - t) / n_gen
        noise = rng.normal(size=genome.N_GENES) * 0.01 * anneal
        child = np.where(from_partner, partner, genes[best]) + noise
        child = np.clip(child, low, high).astype(np.float32)
        result = fitness.evaluate_population(child[None], fc, fp, osc)
        genes[worst] = child
        fit[worst] = float(result.fitness[0])
    return fit


def bench_numpy(population, generations, reps):
    numpy_ssga(population, 2)  # compile the evaluation
    return generations / _median_time(lambda: numpy_ssga(population, generations), reps)


def full_paper_run():
    cfg = config.preset("paper")
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, figures=False))
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        evolution.evolve(cfg, os.path.join(d, "paper"), progress=False, log=print)
        return time.perf_counter() - t


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--population", type=int, default=5000, help="N (default 5000)")
    p.add_argument("--chunk", type=int, default=500, help="k = 1 gens per repeat")
    p.add_argument("--children", type=int, default=32, help="batched k (default 32)")
    p.add_argument("--reps", type=int, default=3, help="repeats (default 3)")
    p.add_argument(
        "--numpy-generations", type=int, default=100, help="baseline gens per repeat"
    )
    p.add_argument(
        "--spec-generations",
        type=int,
        default=3000,
        help="generations of the speculative on/off comparison (N = 5000; 0: skip)",
    )
    p.add_argument(
        "--spec-widths",
        default="16",
        help="batch widths of the speculative comparison (comma-separated)",
    )
    p.add_argument("--full", action="store_true", help="also run the paper preset")
    args = p.parse_args(argv)
    jaxcache.setup()

    width = config.EvolutionConfig().speculative_batch
    fc = config.preset("paper").fitness
    n_walk = fc.warmup_steps + fc.n_steps
    print(
        f"devices: {jax.devices()}, cores: {os.cpu_count()}; population "
        f"N = {args.population}; evaluation time T = {fc.n_steps} scored + "
        f"{fc.warmup_steps} warm-up = {n_walk} control steps of 0.01 s"
    )
    k1_off, c1_off = bench_jax(args.population, 1, args.chunk, args.reps, False)
    k1, c1 = bench_jax(args.population, 1, args.chunk, args.reps)
    kb_chunk = max(args.chunk // args.children, 5)
    kb, cb = bench_jax(args.population, args.children, kb_chunk, args.reps)
    init_s = bench_initial(args.population, args.reps)
    base = bench_numpy(args.population, args.numpy_generations, args.reps)

    rows = [
        ("numpy/Python SSGA, k = 1 (baseline)", base, 1, None),
        ("jax scan chunk, k = 1, speculative off", k1_off, 1, c1_off),
        (f"jax scan chunk, k = 1, speculative B = {width}", k1, 1, c1),
        (f"jax scan chunk, k = {args.children}", kb, args.children, cb),
    ]
    print()
    print(
        "| implementation | generations/s | children/s | us per walk step "
        "| vs baseline (children/s) | compile s |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for name, gps, k, comp in rows:
        cps = gps * k
        us = 1e6 / (cps * n_walk)
        comp_s = "-" if comp is None else f"{comp:.1f}"
        print(
            f"| {name} | {gps:,.1f} | {cps:,.1f} | {us:.2f} | "
            f"{cps / (base * 1):.1f}x | {comp_s} |"
        )
    print(
        f"\ninitial population: {args.population} walks in {init_s:.2f} s (one batch)"
    )
    est = init_s + 30000 / k1 + c1
    est_np = init_s + 30000 / base
    print(
        f"paper preset (N = 5000 initial walks + 30000 k = 1 generations), "
        f"EXTRAPOLATED from the measured parts: {est:.0f} s with jax (compile "
        f"included) vs {est_np:.0f} s for the numpy/Python loop"
    )
    if args.spec_generations:
        widths = [int(w) for w in args.spec_widths.split(",")]
        spec = bench_speculative(5000, args.spec_generations, widths)
        print("\n" + speculative_markdown(spec, 5000, args.spec_generations))
    if args.full:
        wall = full_paper_run()
        print(f"paper preset MEASURED end to end (no figures): {wall:.0f} s")


if __name__ == "__main__":
    main()
