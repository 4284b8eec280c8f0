"""Speed and accuracy of the 3-D environment (cpgevo.body.humanoid) against MuJoCo C.

Measures, for batches of robots (default 1, 16, 64), on the same model with
the same physics options:

* ``mjx env``: :func:`cpgevo.body.humanoid.make_rollout` — oscillator, gait, MJX
  physics, fall test and reset, metrics reduced in the scan;
* ``mjx physics``: the MJX substeps alone, controls given;
* ``C rollout``: ``mujoco.rollout`` (C, float64; ``walk3d.CPhysics.rollout``,
  the backend's one call of it) with as many threads as XLA:CPU uses (the
  CPU count), and with one thread.

Control steps/s (one step = 0.01 s = ``n_substeps`` physics steps) are medians
of ``--repeats`` timed calls after compiling; compile times are measured by
lowering and compiling explicitly. Ratios are against the C rollout with the
same batch, measured in the same run. The accuracy of MJX (float32) against C
(float64) is measured on 3 s of squats and arm swings that keep the robot up.
Prints a markdown table to stdout.

Run: ``python benchmarks/humanoid.py [--batches 1 16 64] [--steps 100]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax

from cpgevo import jaxcache

jaxcache.setup()

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from cpgevo.body import humanoid, walk3d  # noqa: E402


def squat_and_swing(env: humanoid.HumanoidEnv, n: int) -> np.ndarray:
    """``ctrl[n, nu]``: knee squats with flat feet and arm swings (stays up)."""
    r = env.robot
    t = np.arange(n) * 0.01
    hip = 0.25 * (1 - np.cos(2 * np.pi * t / 1.5))
    ctrl = np.zeros((n, env.mj_model.nu), np.float32)
    for side in range(2):
        legs = r.leg_actuator[6 * side : 6 * side + 6]
        ctrl[:, legs[2]] = hip
        ctrl[:, legs[3]] = -2 * hip
        ctrl[:, legs[4]] = hip  # -(hip + knee): feet flat
    ctrl[:, r.arm_actuator[0]] = 0.8 * np.sin(2 * np.pi * t)
    ctrl[:, r.arm_actuator[2]] = -0.8 * np.sin(2 * np.pi * t)
    ctrl[:, r.arm_actuator[1]] = 0.4 * np.sin(3 * np.pi * t)
    return ctrl


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _compile(fn, *args):
    start = time.perf_counter()
    compiled = fn.lower(*args).compile()
    return compiled, time.perf_counter() - start


def _physics_fn(env):
    return jax.jit(jax.vmap(walk3d.mjx_ctrl_rollout(env)))


def measure(
    batches=(1, 16, 64),
    n_steps: int = 100,
    repeats: int = 5,
    nthread=None,
    group: int | None = 16,
) -> list[dict]:
    """Control steps/s and compile times per batch size (see module doc)."""
    env = humanoid.HumanoidEnv()
    nthread = nthread or len(os.sched_getaffinity(0))
    sub = env.config.n_substeps
    ctrl = squat_and_swing(env, n_steps)
    rows = []
    for batch in batches:
        keys = jax.random.split(jax.random.key(0), batch)
        states = jax.vmap(env.reset)(keys)
        env_fn, env_compile = _compile(
            humanoid.make_rollout(env, n_steps), states, None
        )
        datas = jax.tree.map(
            lambda x, b=batch: jnp.broadcast_to(x, (b,) + x.shape), env.stand_data
        )
        ctrls = jnp.broadcast_to(jnp.asarray(ctrl), (batch,) + ctrl.shape)
        phys_fn, phys_compile = _compile(_physics_fn(env), datas, ctrls)
        jax.block_until_ready(env_fn(states, None))
        jax.block_until_ready(phys_fn(datas, ctrls))
        t_env = _median_time(lambda: env_fn(states, None), repeats)  # noqa: B023
        t_group = None
        if group is not None and batch > group:
            grouped = humanoid.make_rollout(env, n_steps, batch_size=group)
            group_fn, _ = _compile(grouped, states, None)
            jax.block_until_ready(group_fn(states, None))
            t_group = _median_time(lambda: group_fn(states, None), repeats)  # noqa: B023
        t_phys = _median_time(lambda: phys_fn(datas, ctrls), repeats)  # noqa: B023

        c_times = {}
        qpos0 = np.tile(env.robot.stand_qpos, (batch, 1))
        qvel0 = np.zeros((batch, env.mj_model.nv))
        controls = np.tile(ctrl[None].astype(np.float64), (batch, 1, 1))
        for threads in sorted({1, nthread}):
            cphys = walk3d.CPhysics(env, threads=threads)
            cphys.rollout(qpos0, qvel0, controls)  # warm-up
            c_times[threads] = _median_time(
                lambda: cphys.rollout(qpos0, qvel0, controls),  # noqa: B023
                repeats,
            )
        steps = batch * n_steps
        rows.append(
            {
                "batch": batch,
                "mjx_env": steps / t_env,
                "mjx_env_grouped": None if t_group is None else steps / t_group,
                "group": group,
                "mjx_physics": steps / t_phys,
                "c_rollout": steps / c_times[nthread],
                "c_1thread": steps / c_times[1],
                "compile_env_s": env_compile,
                "compile_physics_s": phys_compile,
                "nthread": nthread,
                "substeps": sub,
            }
        )
    return rows


def accuracy(n_steps: int = 300) -> dict:
    """Largest MJX-vs-C differences over ``n_steps`` cycles of squats/swings."""
    env = humanoid.HumanoidEnv()
    ctrl = squat_and_swing(env, n_steps)
    q_mjx = np.asarray(walk3d.mjx_ctrl_rollout(env)(env.stand_data, jnp.asarray(ctrl)))
    q_c = walk3d.c_rollout(env, ctrl)
    return {
        "seconds": n_steps * 0.01,
        "torso_pos_err_m": float(np.abs(q_mjx[:, :3] - q_c[:, :3]).max()),
        "joint_err_rad": float(np.abs(q_mjx[:, 7:] - q_c[:, 7:]).max()),
    }


def to_markdown(rows: list[dict], acc: dict | None, config) -> str:
    lines = [
        f"Humanoid (cpgevo.body.humanoid), timestep {config.timestep} s x "
        f"{rows[0]['substeps']} substeps per 0.01 s control step, solver "
        f"{config.solver.upper()} {config.iterations} it / {config.ls_iterations} "
        f"ls it, sparse, feet-only contacts; {rows[0]['nthread']} CPU threads. "
        "Control steps/s (physics steps/s = x substeps); ratios vs the C "
        "rollout at the same batch.",
        "",
        f"| robots | MJX env | MJX env, groups of {rows[0]['group']} | MJX physics "
        "| C rollout | C 1 thread | env / C | physics / C | compile env (s) "
        "| compile physics (s) |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        grouped = r["mjx_env_grouped"]
        grouped = "-" if grouped is None else f"{grouped:,.0f}"
        lines.append(
            f"| {r['batch']} | {r['mjx_env']:,.0f} | {grouped} | "
            f"{r['mjx_physics']:,.0f} | "
            f"{r['c_rollout']:,.0f} | {r['c_1thread']:,.0f} | "
            f"{r['mjx_env'] / r['c_rollout']:.3f} | "
            f"{r['mjx_physics'] / r['c_rollout']:.3f} | "
            f"{r['compile_env_s']:.1f} | {r['compile_physics_s']:.1f} |"
        )
    if acc is not None:
        lines += [
            "",
            f"Accuracy, MJX (float32) vs C (float64), {acc['seconds']:.0f} s of "
            f"squats and arm swings: torso position within "
            f"{acc['torso_pos_err_m'] * 1e3:.2f} mm, joint angles within "
            f"{acc['joint_err_rad']:.4f} rad.",
        ]
    return "\n".join(lines)


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64])
    parser.add_argument("--steps", type=int, default=100, help="control steps")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="C threads")
    parser.add_argument("--group", type=int, default=16, help="grouped rollout")
    parser.add_argument("--no-accuracy", action="store_true")
    args = parser.parse_args(argv)
    rows = measure(
        tuple(args.batches), args.steps, args.repeats, args.threads, args.group
    )
    acc = None if args.no_accuracy else accuracy()
    text = to_markdown(rows, acc, humanoid.default_config())
    print(text, flush=True)
    return text


if __name__ == "__main__":
    main()
