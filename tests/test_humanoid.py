"""Tests of cpgevo.body.humanoid: the MJX environment, its fall handling, its
agreement with MuJoCo C, and the guard against the LAPACK deadlock."""

from __future__ import annotations

import os
import queue
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cpgevo.body import humanoid, walk3d
from cpgevo.cpg import gait, genome, oscillator
from cpgevo.errors import ConfigError

N_COMPARE = 300  # control cycles (3 s) of the MJX-vs-C comparison


@pytest.fixture(scope="module")
def env():
    return humanoid.HumanoidEnv()


@pytest.fixture(scope="module")
def step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def state0(env):
    return jax.jit(env.reset)(jax.random.key(0))


@pytest.fixture(scope="module")
def rollout20(env):
    """Jitted, vmapped: 20 control cycles with traces (compiled once here)."""
    return humanoid.make_rollout(env, 20, trace=True)


@pytest.fixture(scope="module")
def physics_scan(env):
    """Jitted: ``(data, ctrl[n, nu]) -> qpos[n, nq]`` after each cycle."""
    return walk3d.mjx_ctrl_rollout(env)


# -- config -----------------------------------------------------------------


@pytest.mark.parametrize(
    "change",
    [
        {"timestep": 0.003},
        {"timestep": 0.0},
        {"solver": "newton"},
        {"iterations": 0},
        {"ls_iterations": 2.5},
        {"fall_tilt": 0.0},
        {"fall_height": -1.0},
        {"init_noise": -0.1},
    ],
)
def test_bad_config_raises(change):
    with pytest.raises(ConfigError):
        humanoid.HumanoidConfig(**change)


def test_config_substeps_and_model_options(env):
    cfg = env.config
    assert cfg.n_substeps * cfg.timestep == pytest.approx(0.01)
    opt = env.mj_model.opt
    assert opt.timestep == cfg.timestep
    assert opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert opt.jacobian == mujoco.mjtJacobian.mjJAC_SPARSE
    assert opt.iterations == cfg.iterations
    # The robot's own model is left as it was.
    assert env.robot.mj_model is not env.mj_model


# -- tilt -------------------------------------------------------------------


@pytest.mark.parametrize(("pitch", "roll"), [(0.3, 0.0), (0.0, 0.2), (-0.4, 0.5)])
def test_quat_to_tilt_inverts_pitch_then_roll(pitch, roll):
    # R = Ry(pitch) Rx(roll) (yaw 0), as a MuJoCo quaternion.
    qy = np.array([np.cos(pitch / 2), 0, np.sin(pitch / 2), 0])
    qx = np.array([np.cos(roll / 2), np.sin(roll / 2), 0, 0])
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, qy, qx)
    tilt = np.asarray(humanoid.quat_to_tilt(jnp.asarray(quat)))
    np.testing.assert_allclose(tilt, [pitch, roll], atol=1e-6)
    # Signs (balance.py): pitch > 0 leans forward (+x), roll > 0 to the right.
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    up = mat.reshape(3, 3)[:, 2]
    assert np.sign(up[0]) == np.sign(np.round(pitch, 6))
    assert np.sign(-up[1]) == np.sign(np.round(roll * np.cos(pitch), 6))


def test_tilt_ignores_yaw():
    yaw = np.array([np.cos(0.7), 0, 0, np.sin(0.7)])
    lean = np.array([np.cos(0.1), 0, np.sin(0.1), 0])
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, yaw, lean)
    tilt = np.asarray(humanoid.quat_to_tilt(jnp.asarray(quat)))
    np.testing.assert_allclose(tilt, [0.2, 0.0], atol=1e-6)


# -- reset and step -----------------------------------------------------------


def test_reset_stands_still(env, state0):
    r = env.robot
    np.testing.assert_allclose(state0.data.qpos, r.stand_qpos, atol=1e-6)
    np.testing.assert_array_equal(state0.data.qvel, 0.0)
    np.testing.assert_allclose(state0.metrics["tilt"], 0.0, atol=1e-6)
    np.testing.assert_allclose(state0.metrics["gyro"], 0.0, atol=1e-6)
    assert state0.metrics["height"] == pytest.approx(r.standing_height, abs=1e-6)
    assert int(state0.falls) == 0 and int(state0.steps) == 0
    W, mu = genome.decode(jnp.asarray(genome.paper_genome()))
    np.testing.assert_allclose(state0.W, W)
    np.testing.assert_allclose(state0.mu, mu)
    np.testing.assert_allclose(state0.osc.x, oscillator.default_state().x)


def test_step_targets_time_and_shapes(env, step, state0):
    arms = jnp.array([0.3, -0.2, 5.0, -5.0])  # the last two beyond the range
    new = step(state0, arms)
    r = env.robot
    assert jax.tree.structure(new) == jax.tree.structure(state0)
    for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(state0), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert float(new.time) == pytest.approx(0.01)
    assert int(new.steps) == 1 and int(new.falls) == 0
    osc, y = oscillator.step_control(state0.W, env.osc_params, state0.osc)
    np.testing.assert_allclose(new.osc.x, osc.x, atol=1e-6)
    ctrl = np.asarray(new.data.ctrl)
    np.testing.assert_allclose(
        ctrl[r.leg_actuator],
        gait.leg_targets(y, state0.mu, env.config.reading, env.feet),
        atol=1e-6,
    )
    np.testing.assert_allclose(
        ctrl[r.arm_actuator], [0.3, -0.2, r.arm_range[2, 1], r.arm_range[3, 0]]
    )
    assert float(new.data.time) == pytest.approx(0.01, abs=1e-6)
    assert not bool(new.metrics["fell"])


def test_step_rejects_bad_action(env, state0):
    with pytest.raises(ConfigError):
        env.step(state0, jnp.zeros(3))


def test_step_is_branch_free(env, state0):
    """The fall reset is a select, not a cond (so vmap does not run both
    branches through lax.cond's batching, and the cost is fixed)."""
    jaxpr = jax.make_jaxpr(env.step)(state0, jnp.zeros(4))
    top = {eqn.primitive.name for eqn in jaxpr.jaxpr.eqns}
    assert "cond" not in top
    assert "select_n" in top


def test_fall_is_counted_and_reset(env, step, state0):
    r = env.robot
    # Tip the standing robot 1 rad about x: past fall_tilt (0.8 rad).
    qpos = state0.data.qpos.at[3:7].set(
        jnp.array([np.cos(0.5), np.sin(0.5), 0.0, 0.0], jnp.float32)
    )
    qvel = state0.data.qvel.at[0].set(0.3)
    tipped = state0.replace(
        data=state0.data.replace(qpos=qpos, qvel=qvel), time=jnp.float32(2.0)
    )
    tipped = tipped.replace(time_since_reset=jnp.float32(2.0), falls=jnp.int32(3))
    new = step(tipped, jnp.zeros(4))
    assert bool(new.metrics["fell"])
    assert int(new.falls) == 4
    assert float(new.time) == pytest.approx(2.01)  # time goes on
    assert float(new.time_since_reset) == 0.0
    np.testing.assert_allclose(new.data.qpos, r.stand_qpos, atol=1e-6)
    np.testing.assert_array_equal(new.data.qvel, 0.0)
    np.testing.assert_allclose(new.osc.x, oscillator.default_state().x)
    np.testing.assert_allclose(new.W, state0.W)  # the gait is kept
    # The metrics describe the fall itself, before the reset.
    assert abs(float(new.metrics["tilt"][1])) > 0.8


def test_fall_thresholds(env, state0):
    fallen = jax.jit(env.fallen)
    data = state0.data
    assert not bool(fallen(data))
    low = data.replace(qpos=data.qpos.at[2].set(env.config.fall_height - 0.01))
    assert bool(fallen(low))
    angle = env.config.fall_tilt + 0.02
    quat = jnp.array([np.cos(angle / 2), 0, np.sin(angle / 2), 0], jnp.float32)
    sensordata = data.sensordata.at[env.robot.quat_adr : env.robot.quat_adr + 4].set(
        quat
    )
    assert bool(fallen(data.replace(sensordata=sensordata)))
    nan = data.replace(qpos=data.qpos.at[9].set(jnp.nan))
    assert bool(fallen(nan))


def test_vmap_over_genes_and_rollout_summary(env, rollout20):
    n = 2
    genes = jnp.stack([genome.paper_genome()] * n)
    genes = genes.at[1, 50:].set(0.8)  # smaller gains for the second robot
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), n), genes)
    final, _, summary, traces = rollout20(states, None)
    assert summary["falls"].shape == (n,)
    assert summary["tilt_rms"].shape == (n, 2)
    assert traces["qpos"].shape == (n, 20, env.mj_model.nq)
    assert traces["tilt"].shape == (n, 20, 2)
    np.testing.assert_allclose(final.time, 0.2, atol=1e-5)
    # Different genes, different motion; the summary matches the traces.
    assert not np.allclose(traces["qpos"][0], traces["qpos"][1])
    np.testing.assert_allclose(
        summary["tilt_max"], np.abs(traces["tilt"]).max(axis=1), atol=1e-6
    )
    np.testing.assert_allclose(
        summary["tilt_rms"], np.sqrt((traces["tilt"] ** 2).mean(axis=1)), atol=1e-5
    )


def test_rollout_compiles_once(env, rollout20):
    """Calling a rollout again with the state it returned reuses its compile.

    The reset state once mixed committed leaves (``mjx.put_data``'s standing
    data) with uncommitted ones, and the rollout returns all of them
    committed: every second call compiled again (a minute on a slow CPU).
    """
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 2))
    out = rollout20(states, None)
    assert jax.tree.structure(out[0]) == jax.tree.structure(states)
    rollout20(out[0], None)
    assert rollout20._cache_size() == 1


# -- MJX against MuJoCo C ------------------------------------------------------


def _squat_and_swing(env, n):
    """Controls that keep the robot up: knee squats with flat feet and arm
    swings in pitch and roll."""
    r = env.robot
    t = np.arange(n) * 0.01
    hip = 0.25 * (1 - np.cos(2 * np.pi * t / 1.5))
    knee = -2 * hip
    ctrl = np.zeros((n, env.mj_model.nu), np.float32)
    for side in range(2):
        legs = r.leg_actuator[6 * side : 6 * side + 6]
        ctrl[:, legs[2]] = hip
        ctrl[:, legs[3]] = knee
        ctrl[:, legs[4]] = -(hip + knee)
        ctrl[:, legs[1]] = 0.05 * np.sin(2 * np.pi * t) * (1 if side == 0 else -1)
        ctrl[:, legs[5]] = -ctrl[:, legs[1]]
    ctrl[:, r.arm_actuator[0]] = 0.8 * np.sin(2 * np.pi * t)
    ctrl[:, r.arm_actuator[1]] = 0.4 * np.sin(3 * np.pi * t)
    ctrl[:, r.arm_actuator[2]] = -0.8 * np.sin(2 * np.pi * t)
    ctrl[:, r.arm_actuator[3]] = -0.4 * np.sin(3 * np.pi * t)
    return ctrl


def test_mjx_matches_mujoco_c_standing_motion(env, physics_scan):
    """3 s of squats and arm swings: MJX (float32, CG, sparse) against C
    (float64, the same options). Stated tolerance: 5 mm, 0.01 rad."""
    ctrl = _squat_and_swing(env, N_COMPARE)
    q_mjx = np.asarray(physics_scan(env.stand_data, jnp.asarray(ctrl)))
    q_c = walk3d.c_rollout(env, ctrl)
    assert q_c[:, 2].min() > 0.2  # it stayed up
    np.testing.assert_allclose(q_mjx[:, :3], q_c[:, :3], atol=5e-3)
    np.testing.assert_allclose(q_mjx[:, 7:], q_c[:, 7:], atol=1e-2)


def test_mjx_matches_mujoco_c_paper_gait(env, physics_scan):
    """The paper's gait until just before its first fall (0.5 s): within
    5 mm and 0.01 rad (the fall itself is chaotic and diverges)."""
    W, mu = genome.decode(jnp.asarray(genome.paper_genome()))
    ys, _ = oscillator.simulate(W, env.osc_params, N_COMPARE)
    ctrl = np.zeros((N_COMPARE, env.mj_model.nu), np.float32)
    ctrl[:, env.robot.leg_actuator] = np.asarray(gait.leg_targets(ys, mu))
    q_mjx = np.asarray(physics_scan(env.stand_data, jnp.asarray(ctrl)))[:50]
    q_c = walk3d.c_rollout(env, ctrl[:50])
    np.testing.assert_allclose(q_mjx[:, :3], q_c[:, :3], atol=5e-3)
    np.testing.assert_allclose(q_mjx[:, 7:], q_c[:, 7:], atol=1e-2)


# -- the LAPACK deadlock guard ----------------------------------------------------


def _lowered_text(env, batch):
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), batch))
    fn = jax.jit(jax.vmap(lambda s: env.step(s, jnp.zeros(4))))
    return fn.lower(states).as_text()


@pytest.mark.parametrize("batch", [1, 64])
def test_offered_physics_calls_no_lapack(env, batch):
    """Every solver cpgevo offers lowers to code without a LAPACK custom call
    (the batched spotrf that deadlocked a 2-thread pool, docs/humanoid.md)."""
    for solver in humanoid.SOLVERS:
        cfg = env.config.replace(solver=solver)
        text = _lowered_text(humanoid.HumanoidEnv(cfg), batch)
        assert "lapack" not in text.lower()
        assert "potrf" not in text.lower()


def test_guard_detects_the_hazard(env):
    """The same check flags MJX's default dense/Newton path (the hazard)."""
    m = env.make_mj_model(env.config, env.robot)
    m.opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
    m.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    mx = mujoco.mjx.put_model(m, impl="jax")
    data = jax.tree.map(lambda x: x[None], env.stand_data)
    with jax.numpy_rank_promotion("allow"):
        fn = jax.jit(jax.vmap(lambda d: mujoco.mjx.step(mx, d)))
        text = fn.lower(data).as_text()
    assert "lapack" in text.lower()


_GUARD_SCRIPT = textwrap.dedent(
    """
    import time
    from cpgevo import jaxcache
    jaxcache.setup()
    import jax
    from cpgevo.body import humanoid
    env = humanoid.HumanoidEnv()
    for batch in (1, 16, 64):
        run = humanoid.make_rollout(env, 20)
        keys = jax.random.split(jax.random.key(0), batch)
        states = jax.vmap(env.reset)(keys)
        for i in range(3):  # the deadlock came after the first call
            start = time.perf_counter()
            out = run(states, None)
            jax.block_until_ready(out)
            states = out[0]
            print("call", batch, i, time.perf_counter() - start, flush=True)
        print("ok", batch, flush=True)
    """
)
# A hang: no output and under 1 s of CPU for _IDLE_S (a compile keeps a core
# busy; a deadlocked pool waits), or a call after a batch's first taking more
# than _SLOWER times that first call (which compiled) plus _IDLE_S.
_IDLE_S = 60.0
_SLOWER = 10.0


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a running process (Linux), None elsewhere."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)"
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _watch(proc: subprocess.Popen) -> list[str]:
    """The child's stdout lines until it exits; kills it and fails on a hang."""
    lines: queue.Queue[str | None] = queue.Queue()

    def read():
        for line in proc.stdout:
            lines.put(line.rstrip("\n"))
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    out, limit = [], None  # limit: s allowed for the next line, None: a compile
    last_line = last_busy = time.monotonic()
    cpu = _cpu_seconds(proc.pid)
    while True:
        try:
            line = lines.get(timeout=1.0)
        except queue.Empty:
            line = ""
        now = time.monotonic()
        if line is None:
            return out
        if line:
            out.append(line)
            last_line = now
            words = line.split()
            if words[0] == "call" and words[2] == "0":
                limit = _SLOWER * float(words[3]) + _IDLE_S
            elif words[0] == "ok":
                limit = None
            continue
        used = _cpu_seconds(proc.pid)
        if used is None or cpu is None or used - cpu >= 1.0:
            last_busy, cpu = now, used
        idle = now - max(last_line, last_busy) > _IDLE_S
        if idle or (limit is not None and now - last_line > limit):
            proc.kill()
            proc.wait()
            pytest.fail(f"MJX rollout hung (deadlock?) after {out!r}")


@pytest.mark.slow
def test_offered_batches_do_not_deadlock(tmp_path):
    """Batches 1, 16, 64 with the default physics, three calls each, in a
    subprocess (a deadlock would hang, not fail).

    No fixed total time: the compiles dominate, and a slow 2-core CI machine
    spent a minute or more on each (it once ran past a 420 s total without
    any deadlock). The child prints a line per call and the parent watches
    progress instead (``_watch``): the child must keep printing or using CPU
    (a compile keeps a core busy, a deadlocked thread pool waits), and once
    a batch's first call has compiled, each further call must come within a
    multiple of that first call's time (it runs the same compiled code).
    """
    env_vars = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", ""))
    # stderr to a file: a full pipe nobody reads would block the child.
    with open(tmp_path / "stderr.txt", "w+") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", _GUARD_SCRIPT],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            env=env_vars,
        )
        out = _watch(proc)
        proc.wait()
        err.seek(0)
        assert proc.returncode == 0, err.read()[-2000:]
    done = [line for line in out if line.startswith("ok")]
    assert done == ["ok 1", "ok 16", "ok 64"]


def test_make_rollout_rejects_bad_batch_size(env):
    with pytest.raises(ConfigError):
        humanoid.make_rollout(env, 5, batch_size=0)


@pytest.mark.slow
def test_grouped_rollout_matches_vmap(env, rollout20):
    """``batch_size`` groups (lax.map) give the results of one vmap.

    Two robots in two groups against the shared 2-robot vmap (one compile
    fewer than a fresh reference)."""
    genes = jnp.stack([genome.paper_genome()] * 2)
    genes = genes.at[:, 50].set(jnp.array([0.8, 1.5]))
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(2), 2), genes)
    a = rollout20(states, None)
    b = humanoid.make_rollout(env, 20, trace=True, batch_size=1)(states, None)
    for x, y in zip(jax.tree.leaves(a[2]), jax.tree.leaves(b[2]), strict=True):
        # float32 rounding differs with the vectorisation width
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-4)
    with pytest.raises(ConfigError, match="groups"):
        humanoid.make_rollout(env, 20, trace=True, batch_size=3)(states, None)
