"""Tests of the arm-balance network (Eqs. 15-20)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo.analysis import balance
from cpgevo.errors import ConfigError

jax.config.update("jax_numpy_rank_promotion", "raise")


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


def _fixed_params():
    # m = 2 inputs, p = 3 hidden, q = 2 outputs, arbitrary fixed numbers.
    return balance.BalanceParams(
        A=jnp.array([[0.3, -0.2, 0.5], [-0.4, 0.1, 0.25]]),
        b_hidden=jnp.array([0.05, -0.1, 0.2]),
        C=jnp.array([[0.7, -0.3], [-0.5, 0.45], [0.2, 0.6]]),
        b_out=jnp.array([-0.15, 0.1]),
    )


def _state(params, eta):
    opt_state = balance.optimizer(jnp.float32(eta)).init(params)
    return balance.TrainState(params, opt_state, jnp.zeros((), jnp.int32))


def test_update_equals_eqs_17_to_20_by_hand():
    config = balance.BalanceConfig(hidden=3, learning_rate=0.01)
    params = _fixed_params()
    tilt = np.array([0.3, -0.2])  # rad: leaning forward and to the left
    eta = 0.01

    # Eqs. (15)-(20) written out with numpy loops, in float64.
    A, bj = np.asarray(params.A, float), np.asarray(params.b_hidden, float)
    C, bk = np.asarray(params.C, float), np.asarray(params.b_out, float)
    x = 0.5 + tilt / (2 * (np.pi / 2))
    s_in = np.array([sum(x[i] * A[i, j] for i in range(2)) + bj[j] for j in range(3)])
    s = _sigmoid(s_in)
    o_in = np.array([sum(s[j] * C[j, k] for j in range(3)) + bk[k] for k in range(2)])
    g = _sigmoid(o_in)
    delta_k = np.array([(0.5 - x[k]) * g[k] * (1 - g[k]) for k in range(2)])  # (17)
    delta_j = np.array(
        [
            sum(delta_k[k] * C[j, k] for k in range(2)) * s[j] * (1 - s[j])
            for j in range(3)
        ]
    )  # (18)
    C_new = C + eta * np.outer(s, delta_k)  # (19)
    A_new = A + eta * np.outer(x, delta_j)  # (20), input x of the hidden layer
    bk_new = bk + eta * delta_k
    bj_new = bj + eta * delta_j

    new = balance.update(_state(params, eta), jnp.asarray(tilt), config)
    np.testing.assert_allclose(new.params.C, C_new, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(new.params.A, A_new, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(new.params.b_out, bk_new, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(new.params.b_hidden, bj_new, rtol=1e-6, atol=1e-8)
    assert int(new.step) == 1
    # The update is not trivially zero.
    assert np.abs(C_new - C).max() > 1e-5

    frozen_bias = balance.update(
        _state(params, eta), jnp.asarray(tilt), config.replace(learn_bias=False)
    )
    np.testing.assert_allclose(frozen_bias.params.b_out, bk)
    np.testing.assert_allclose(frozen_bias.params.C, C_new, rtol=1e-6, atol=1e-8)


def test_upright_gives_no_update_and_policy_mapping():
    config = balance.BalanceConfig(hidden=3)
    params = _fixed_params()
    new = balance.update(_state(params, 0.01), jnp.zeros(2), config)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(params), strict=True):
        np.testing.assert_allclose(a, b)
    out = balance.outputs(params, jnp.array([0.1, 0.2]), config)
    arms = balance.policy(params, jnp.array([0.1, 0.2]), config)
    assert arms.shape == (4,)
    # Both shoulder pitches +O_0, both shoulder rolls -O_1 (a lateral shift).
    np.testing.assert_allclose(arms, [out[0], -out[1], out[0], -out[1]], rtol=1e-6)
    assert np.all(np.abs(out) <= np.pi / 2)


def _toy_plant(config, eta, disturbance=(0.2, -0.15), seconds=60.0, key=0):
    """A stable first-order tilt plant pushed by a constant disturbance.

    tilt' = (disturbance + gain * arm_effect - tilt) / tau, where the arm
    effect follows the physics of the sign conventions: arms forward shift the
    CoM forward (more forward pitch); both shoulder rolls positive move both
    arms to +y (left), which reduces a rightward (positive) roll.
    """
    dt, tau, gain = 0.01, 0.2, 0.5
    steps = int(seconds / dt)
    state = balance.init(jax.random.key(key), config, learning_rate=eta)
    disturbance = jnp.asarray(disturbance)

    def body(carry, _):
        state, tilt = carry
        state, arms = balance.act(state, tilt, config)
        effect = jnp.stack([0.5 * (arms[0] + arms[2]), -0.5 * (arms[1] + arms[3])])
        tilt = tilt + dt / tau * (disturbance + gain * effect - tilt)
        return (state, tilt), tilt

    (_, _), tilts = jax.lax.scan(body, (state, jnp.zeros(2)), None, length=steps)
    return tilts


@pytest.fixture(scope="module")
def toy_runs():
    config = balance.default_config()
    run = jax.jit(_toy_plant, static_argnums=0)
    return {
        "learn": np.asarray(run(config, 0.01)),
        "frozen": np.asarray(run(config, 0.0)),
        "wrong_sign": np.asarray(run(config.replace(error_sign=(-1.0, -1.0)), 0.01)),
    }


def test_learner_reduces_tilt_on_toy_plant(toy_runs):
    last = slice(-1000, None)  # the last 10 s
    err = {k: np.abs(v[last]).mean(axis=0) for k, v in toy_runs.items()}
    # Frozen: the tilt settles near the disturbance (arms near 0).
    assert np.all(err["frozen"] > 0.05), err
    # Learning, with eta = 0.01 of Table II: a fifth of it or less in each axis.
    assert np.all(err["learn"] < 0.2 * err["frozen"]), err
    # The opposite error sign learns the wrong way: worse than frozen.
    assert np.all(err["wrong_sign"] > err["frozen"]), err


def test_jit_equals_no_jit():
    config = balance.BalanceConfig(hidden=4)
    state = balance.init(jax.random.key(3), config)
    tilts = jnp.array([[0.1, -0.05], [0.2, 0.0], [-0.3, 0.4]])

    def run(state):
        arms = []
        for t in tilts:
            state, a = balance.act(state, t, config)
            arms.append(a)
        return state, jnp.stack(arms)

    s1, a1 = run(state)
    s2, a2 = jax.jit(run)(state)
    np.testing.assert_allclose(a1, a2, rtol=1e-5, atol=1e-7)
    for x, y in zip(jax.tree.leaves(s1), jax.tree.leaves(s2), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7)


def test_vmap_over_seeds_and_rates_equals_loop():
    config = balance.BalanceConfig(hidden=4)
    keys = jax.random.split(jax.random.key(0), 3)
    etas = jnp.array([0.0, 0.01, 0.1])
    tilt = jnp.array([0.25, -0.1])

    def one(key, eta):
        state = balance.init(key, config, learning_rate=eta)
        for _ in range(3):
            state, arms = balance.act(state, tilt, config)
        return state, arms

    vs, va = jax.vmap(one)(keys, etas)
    np.testing.assert_allclose(balance.learning_rate(vs), etas)
    for i in range(3):
        s, a = one(keys[i], etas[i])
        np.testing.assert_allclose(va[i], a, rtol=1e-5, atol=1e-7)
        for x, y in zip(jax.tree.leaves(vs), jax.tree.leaves(s), strict=True):
            np.testing.assert_allclose(x[i], y, rtol=1e-5, atol=1e-7)
    # eta = 0 is a frozen network; eta > 0 moved the weights.
    s0 = balance.init(keys[0], config)
    np.testing.assert_allclose(vs.params.C[0], s0.params.C)
    assert np.abs(vs.params.C[2] - balance.init(keys[2], config).params.C).max() > 0


def test_init_batch_pairs_networks_across_rates():
    config = balance.BalanceConfig(hidden=4)
    etas = jnp.array([0.01, 0.01, 0.0, 0.0])
    paired = balance.init_batch(jax.random.key(1), config, etas, n_networks=2)
    np.testing.assert_allclose(paired.params.A[0], paired.params.A[2])
    np.testing.assert_allclose(paired.params.C[1], paired.params.C[3])
    assert np.abs(paired.params.A[0] - paired.params.A[1]).max() > 0
    np.testing.assert_allclose(balance.learning_rate(paired), etas)
    own = balance.init_batch(jax.random.key(1), config, etas)
    assert np.abs(own.params.A[0] - own.params.A[2]).max() > 0


@pytest.mark.parametrize(
    "changes",
    [
        {"hidden": 0},
        {"learning_rate": -0.1},
        {"desired": 1.5},
        {"tilt_range": 0.0},
        {"error_sign": (1.0, 0.5)},
        {"roll_joint_sign": 2.0},
    ],
)
def test_config_errors(changes):
    with pytest.raises(ConfigError):
        balance.BalanceConfig(**changes)


def _experiment():
    from cpgevo.analysis import balance_run

    return balance_run


def test_experiment_analysis_on_a_synthetic_gait():
    """analyse_robot recovers a known fixed point, falls and learning time."""
    exp = _experiment()
    dt, period, n_steps = 0.01, 0.93, 6000
    t = np.arange(1, n_steps + 1) * dt
    rng = np.random.default_rng(0)
    cycles = int(t[-1] / period) + 2
    x = [0.3]
    for _ in range(cycles - 1):  # x_{n+1} = 0.138 + 0.5 (x_n - 0.138) + noise
        x.append(0.138 + 0.5 * (x[-1] - 0.138) + 0.01 * rng.standard_normal())
    pitch = np.interp(t, period * np.arange(cycles), x)
    pitch = pitch + 0.05 * np.sin(2 * np.pi * t / period)
    fell = np.zeros(n_steps, bool)
    fell[[1200, 2100]] = True  # falls at 12.01 s and 21.01 s
    tr = {
        "tilt": np.stack([pitch, 0.5 * pitch], axis=1)[None],
        "gyro": np.zeros((1, n_steps, 3)),
        "fell": fell[None],
        "phase": 0.3 + np.sin(2 * np.pi * t / period)[None],  # mean removed
        "torso_pos": np.stack([0.1 * t, 0 * t, 0 * t + 0.27], axis=1)[None],
        "time": t,
        "distance": np.array([6.0]),
        "learning_rate": np.array([0.01]),
    }
    r = exp.analyse_robot(tr, 0, window_s=5.0)
    assert r["falls"] == 2 and r["fall_times_s"] == [12.01, 21.01]
    assert r["last_fall_s"] == pytest.approx(21.01)
    assert r["no_fall_in_last_window"]
    pitch_fit = r["poincare"]["pitch"]
    assert pitch_fit["stable"] and abs(pitch_fit["point"] - 0.138) < 0.01
    assert abs(pitch_fit["slope"] - 0.5) < 0.3
    # About one sample per cycle, minus the cycles near the two falls.
    assert 55 <= r["poincare_samples"] <= 64
    assert r["steady_tilt_mean"][0] == pytest.approx(0.138, abs=0.02)
    assert r["last_stretch_s"] == pytest.approx(38.99)
    assert r["episode_s_mean"] == pytest.approx((12.01 + 9.0) / 2)


@pytest.mark.slow
def test_balance_experiment_tiny(tmp_path):
    """cpgevo.analysis.balance_run end to end with a tiny budget (MJX compile)."""
    import json
    from pathlib import Path

    exp = _experiment()

    summary = exp.run_balance(
        tmp_path, seconds=0.3, robots=1, window_s=0.1, video_size=(96, 64)
    )
    assert set(summary["conditions"]) == {"learn", "frozen"}
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["seconds"] == pytest.approx(0.3)
    for name in ("fig10_learn", "fig10_frozen", "fig11a_poincare", "fig11b_cobweb"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0
    with np.load(tmp_path / "rollout.npz") as r:
        assert r["qpos"].shape[:2] == (2, 30)
        np.testing.assert_allclose(r["learning_rate"], [0.01, 0.0])
        assert np.all(np.isfinite(r["tilt"]))
    learn = summary["conditions"]["learn"]["robots"][0]
    assert learn["learning_rate"] == pytest.approx(0.01)
    assert 0 <= learn["falls"] <= 30
    assert summary["video"] is None or Path(summary["video"]).stat().st_size > 0
    assert "learning time 21 s" in exp.format_summary(summary)


@pytest.mark.slow
def test_cli_balance_tiny(tmp_path, capsys):
    from cpgevo import cli

    out = tmp_path / "bal"
    argv = ["balance", "--paper", "--seconds", "0.3", "--robots", "1"]
    assert cli.main([*argv, "--no-video", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "learn  robot 0" in text and "frozen robot 0" in text
    assert (out / "summary.json").is_file()
    assert cli.main(["balance", "--robots", "0"]) == 2
    assert cli.main(["balance", "--genes", str(tmp_path / "none.json")]) == 2


def test_outputs_move_tilt_their_own_way_on_the_robot_model():
    """d tilt_k / d O_k > 0 on the package's robot (MuJoCo C, standing).

    The sign the learning rule relies on (module docstring): a positive pitch
    output (arms forward) leans the robot forward, a positive roll output
    (both arms to the right) leans it to the right.
    """
    import mujoco

    from cpgevo.body.humanoid import HumanoidEnv, default_config, quat_to_tilt
    from cpgevo.model.robot import load_robot

    robot = load_robot()
    model = HumanoidEnv.make_mj_model(default_config(), robot)
    config = balance.default_config()

    def settled_tilt(out):
        data = mujoco.MjData(model)
        data.qpos[:] = robot.stand_qpos
        data.ctrl[robot.leg_actuator] = robot.stand_qpos[robot.leg_qpos_adr]
        data.ctrl[robot.arm_actuator] = balance.arm_targets(jnp.asarray(out), config)
        for _ in range(600):  # 3 s
            mujoco.mj_step(model, data)
        quat = data.sensordata[robot.quat_adr : robot.quat_adr + 4]
        return np.asarray(quat_to_tilt(jnp.asarray(quat)))

    base = settled_tilt([0.0, 0.0])
    assert settled_tilt([0.8, 0.0])[0] > base[0] + 1e-3
    assert settled_tilt([-0.8, 0.0])[0] < base[0] - 1e-3
    assert settled_tilt([0.0, 0.8])[1] > base[1] + 1e-4
    assert settled_tilt([0.0, -0.8])[1] < base[1] - 1e-4
