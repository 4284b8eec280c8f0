"""Speed of the 3-D evaluator (cpgevo.body.fitness3d) against ``mujoco.rollout``.

For batches of robots (default 1, 16, 64, 256) walking a real gait (the
3-D fixture genome's servo targets, so with steps and foot impacts), on the
project's model and physics options, control steps/s (one step = 0.01 s =
``n_substeps`` physics steps), medians of ``--repeats`` timed calls after a
warm-up:

* ``rollout``: ``mujoco.rollout`` alone (``walk3d.CPhysics.rollout``, the
  backend's one call of it), controls given, on as many threads as this
  process may use (the baseline, measured in the same run);
* ``evaluator C``: the whole jitted 3-D evaluator with ``impl = "c"``
  (oscillator and servo targets in JAX, one ``jax.pure_callback`` running
  ``mujoco.rollout`` over the batch, the fitness scored in JAX);
* ``closed loop C``: the evaluator with sensory feedback
  (``physics.feedback``, an evolved roll gain): the closed loop of
  ``cpgevo.body.walk3d``, one host call per control step (MuJoCo C stepped a
  cycle at a time, its float64 state in and out of JAX as raw bits); its
  ratio is the median of per-pair ratios, each timed call of the closed loop
  right after one of ``mujoco.rollout`` (on shared cores the load moves
  between columns; a pair sees the same);
* ``evaluator MJX``: the evaluator with ``impl = "mjx"`` (MJX, float32),
  the GPU path, fewer repeats;
* ``half falling``: ``CPhysics.run`` of the walking targets with every
  other robot thrown over at the start, full walks against walks that stop
  at their fall (``until_fall``, the evaluator's), so their ratio is what
  stopping at the fall saves;
* ``disturbed``: the C evaluator with every ``[physics]`` disturbance on
  (pushes of up to 2 N*s, mass, friction and stiffness +-20 %, up to one
  cycle of latency, a slope of up to 0.05 rad; ``fitness3d.disturbances``):
  K = 2 starts of b/2 genomes, so b robots, half of them disturbed (start 0
  is the nominal walk); even batches only.

Compile times are lower + compile of the jitted evaluator. Prints markdown.
``--closed-only``: the baseline and the closed loop alone (the other columns
``-``).

Run: ``python -m benchmarks.evaluator3d [--batches 1 16 64 256] [--steps 100]
[--closed-only]``.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax

from cpgevo import jaxcache

jaxcache.setup()

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.humanoid import _median_time as _median  # noqa: E402
from cpgevo.body import fitness3d, physics, walk3d  # noqa: E402
from cpgevo.cpg import oscillator  # noqa: E402
from cpgevo.planar import fitness  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "walking_genome_3d.json"


def measure(batches=(1, 16, 64, 256), n_steps=100, repeats=3, mjx=True,
            closed_only=False) -> dict:  # fmt: skip
    genes = np.asarray(json.loads(FIXTURE.read_text())["genes"], np.float32)
    fc = fitness.default_config()
    ec = fitness3d.env_config(fc)
    env = walk3d.env(ec)
    cphys = walk3d.c_physics(ec)
    targets1 = walk3d.servo_targets(env, genes[None], n_steps)[0]
    params, osc = fitness.default_params(), oscillator.default_params()
    seconds = n_steps * 0.01
    fc_short = fitness.FitnessConfig(warmup_steps=min(fc.warmup_steps, n_steps // 2))
    rows = []
    for b in batches:
        row = {"batch": b, "steps": n_steps}
        # Baseline: mujoco.rollout, physics only, controls given.
        q0 = np.tile(env.robot.stand_qpos, (b, 1))
        v0 = np.zeros((b, cphys.model.nv))
        ctrl = np.zeros((b, n_steps, cphys.model.nu))
        ctrl[:, :, env.robot.leg_actuator] = targets1
        cphys.rollout(q0, v0, ctrl)
        t = _median(lambda: cphys.rollout(q0, v0, ctrl), repeats)  # noqa: B023
        row["rollout"] = b * n_steps / t
        # The evaluator, C physics.
        g = jnp.asarray(np.tile(genes, (b, 1)))
        impls = () if closed_only else ("c", "mjx") if mjx else ("c",)
        for impl in impls:
            ph = physics.PhysicsConfig(kind="3d", impl=impl, seconds=seconds, starts=1)
            ev = fitness3d.evaluator(ph, 0)
            fn = jax.jit(lambda x, ev=ev: ev(x, params, fc_short, osc))
            t0 = time.perf_counter()
            compiled = fn.lower(g).compile()
            row[f"compile_{impl}_s"] = time.perf_counter() - t0
            jax.block_until_ready(compiled(g))
            reps = repeats if impl == "c" else 1
            t = _median(lambda c=compiled: c(g), reps)  # noqa: B023
            row[f"evaluator_{impl}"] = b * n_steps / t
        # The closed loop (feedback on, gain 1 as a gene).
        ph = physics.PhysicsConfig(kind="3d", impl="c", seconds=seconds, starts=1,
                                   feedback="roll:hip_roll:evolve")  # fmt: skip
        ev = fitness3d.evaluator(ph, 0)
        fn = jax.jit(lambda x, ev=ev: ev(x, params, fc_short, osc))
        gf = jnp.concatenate([g, jnp.ones((b, 1), jnp.float32)], axis=1)
        t0 = time.perf_counter()
        compiled = fn.lower(gf).compile()
        row["compile_closed_s"] = time.perf_counter() - t0
        jax.block_until_ready(compiled(gf))
        base = functools.partial(cphys.rollout, q0, v0, ctrl)
        t, ratio = _paired(base, functools.partial(compiled, gf), repeats)
        row["closed_loop_c"], row["closed_paired"] = b * n_steps / t, ratio
        if b % 2 == 0 and not closed_only:  # K = 2 starts of b / 2 genomes
            ph = physics.PhysicsConfig(
                kind="3d", impl="c", seconds=seconds, starts=2, push_impulse=2.0,
                push_window=(0.1, max(0.1, seconds - 0.2)), mass_range=0.2,
                friction_range=0.2, stiffness_range=0.2, latency=1, slope=0.05,
            )  # fmt: skip
            ev = fitness3d.evaluator(ph, 0)
            fn = jax.jit(lambda x, ev=ev: ev(x, params, fc_short, osc))
            gd = g[: b // 2]
            compiled = fn.lower(gd).compile()
            jax.block_until_ready(compiled(gd))
            t = _median(lambda c=compiled: c(gd), repeats)  # noqa: B023
            row["disturbed_c"] = b * n_steps / t
        if not closed_only:  # half the walks thrown over at the start
            v_fall = v0.copy()
            v_fall[::2, 1] = 3.0  # m/s sideways: down within half a second
            tg = np.broadcast_to(targets1, (b,) + targets1.shape)
            runs = {
                u: functools.partial(cphys.run, q0, v_fall, tg, None, u)
                for u in (False, True)
            }
            t_full = _median(runs[False], repeats)
            t_stop = _median(runs[True], repeats)
            row["falling_full"] = b * n_steps / t_full
            row["falling_stop"] = b * n_steps / t_stop
        row["threads"] = cphys.threads
        rows.append(row)
        print(json.dumps(row), flush=True)
    return {"rows": rows}


def _paired(base, fn, repeats: int) -> tuple[float, float]:
    """``fn``'s median time over ``repeats`` calls, each right after a call
    of ``base``, and the median of the pairs' ``base`` time / ``fn`` time."""
    times, ratios = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(base())
        t1 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t1)
        ratios.append((t1 - t0) / times[-1])
    return float(np.median(times)), float(np.median(ratios))


def markdown(result: dict) -> str:
    rows = result["rows"]
    mjx = "evaluator_mjx" in rows[0]

    def rate(r, key):  # a column and its ratio to the baseline, "-" if not run
        if key not in r:
            return " - | - |"
        return f" {r[key]:,.0f} | {r[key] / r['rollout']:.2f} |"

    falling = "falling_stop" in rows[0]
    lines = [
        "3-D evaluator (cpgevo.body.fitness3d), a walking gait (the 3-D fixture), "
        f"{rows[0]['steps']} control steps, {rows[0]['threads']} threads. Control "
        "steps/s; ratios against `mujoco.rollout` (physics only, controls given) "
        "at the same batch, measured in the same run.",
        "",
        "| robots | mujoco.rollout | evaluator C | C / rollout | closed loop C "
        "| closed / rollout | disturbed C | disturbed / rollout |"
        + (" evaluator MJX | MJX / rollout |" if mjx else "")
        + " compile C (s) |"
        + (" compile MJX (s) |" if mjx else "")
        + (" half falling: full walks | stopped at the fall | speed-up |"
           if falling else ""),  # fmt: skip
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
        + (" ---: | ---: |" if mjx else "")
        + " ---: |"
        + (" ---: |" if mjx else "")
        + (" ---: | ---: | ---: |" if falling else ""),
    ]
    for r in rows:
        base = r["rollout"]
        line = f"| {r['batch']} | {base:,.0f} |" + rate(r, "evaluator_c")
        closed = rate(r, "closed_loop_c")
        if "closed_paired" in r:  # the paired ratio (measure)
            closed = f" {r['closed_loop_c']:,.0f} | {r['closed_paired']:.2f} |"
        line += closed + rate(r, "disturbed_c")
        if mjx:
            line += f" {r['evaluator_mjx']:,.0f} | {r['evaluator_mjx'] / base:.3f} |"
        line += f" {r['compile_c_s']:.1f} |" if "compile_c_s" in r else " - |"
        if mjx:
            line += f" {r['compile_mjx_s']:.1f} |"
        if falling:
            line += (
                f" {r['falling_full']:,.0f} | {r['falling_stop']:,.0f} | "
                f"{r['falling_stop'] / r['falling_full']:.2f}x |"
            )
        lines.append(line)
    if falling:
        lines += [
            "",
            "Half falling: `CPhysics.run` of the same targets with every other "
            "robot thrown sideways at 3 m/s at the start (down within half a "
            "second), full walks against walks that stop at their fall "
            "(`until_fall`, what the evaluator does), control steps/s of the "
            "nominal length.",
        ]
    return "\n".join(lines)


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-mjx", action="store_true")
    p.add_argument("--closed-only", action="store_true",
                   help="only mujoco.rollout and the closed loop")  # fmt: skip
    args = p.parse_args(argv)
    r = measure(tuple(args.batches), args.steps, args.repeats, not args.no_mjx,
                args.closed_only)  # fmt: skip
    text = markdown(r)
    print(text)
    print("RESULT " + json.dumps({"result": r, "markdown": text}))
    return text


if __name__ == "__main__":
    main()
