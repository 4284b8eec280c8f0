"""Steering (beyond the paper): commands through the oscillator and the joint
gains (cpgevo.cpg.command), the 3-D side (cpgevo.body.steer) and
``cpgevo steer`` (cpgevo.analysis.steer_run)."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo import cli
from cpgevo.body import fitness3d, humanoid, steer, walk3d
from cpgevo.body.physics import PhysicsConfig
from cpgevo.body.physics import term_names as physics_terms
from cpgevo.cpg import command, gait, genome, oscillator
from cpgevo.cpg.controller import Controller
from cpgevo.errors import ConfigError, InputFileError
from cpgevo.evolve import config
from cpgevo.measure import terms as fterms

FIXTURES = Path(__file__).parent / "fixtures"
NEUTRAL = jnp.asarray([command.V_REF, 0.0], jnp.float32)


@pytest.fixture(scope="module")
def gait3d():
    """A gait that walks 3-D (tests/fixtures/walking_genome_3d.json)."""
    data = json.loads((FIXTURES / "walking_genome_3d.json").read_text())
    return np.asarray(data["genes"], np.float32)[: genome.N_GENES]


@pytest.fixture(scope="module")
def steer_run_dir(tmp_path_factory):
    """A tiny finished steering run (MuJoCo C, random genomes)."""
    from cpgevo.evolve import config, evolution

    cfg = config.from_dict(
        {
            "preset": "quick3d",
            "evolution": {"population": 4, "generations": 2, "children": 2, "seed": 3},
            "run": {
                "chunk": 1,
                "checkpoint_every": 2,
                "log_every": 1,
                "figures": False,
            },
            "fitness": {"warmup_steps": 10},
            "physics": {
                "seconds": 2.0,
                "starts": 2,
                "impl": "c",
                "commands": True,
                "command_segments": 2,
                "command_settle": 0.2,
            },
        }
    )
    out = tmp_path_factory.mktemp("steer") / "run"
    result = evolution.evolve(cfg, out, progress=False, log=lambda s: None)
    assert result.status == "finished"
    return out


# -- the controller ---------------------------------------------------------------


@pytest.mark.parametrize("v_ref", [command.V_REF, 0.2])
def test_neutral_commands_are_the_gait_bit_for_bit(walking_genes, v_ref):
    """With (v_ref, 0) any gains give Controller.step's targets and states,
    whatever the neutral speed ``v_ref``."""
    W, mu = genome.decode(jnp.asarray(walking_genes))
    legs = Controller()
    K = jnp.asarray([7.0, 3.0, -1.5, 4.0], jnp.float32)
    neutral = jnp.asarray([v_ref, 0.0], jnp.float32)
    step = jax.jit(lambda s: legs.step(W, mu, s))
    cstep = jax.jit(lambda s: command.step(legs, W, mu, K, s, neutral, v_ref))
    a = b = oscillator.default_state()
    for _ in range(300):
        a, _, qa = step(a)
        b, qb = cstep(b)
        assert np.array_equal(np.asarray(qa), np.asarray(qb))
    assert np.array_equal(np.asarray(a.x), np.asarray(b.x))
    assert np.array_equal(np.asarray(a.v), np.asarray(b.v))


def test_neutral_schedules_give_the_gaits_targets(walking_genes):
    """The evaluator's commanded rollout with neutral commands (any gains)
    is the open loop's Controller.rollout_genes, bit for bit."""
    legs = Controller()
    genes = np.stack([walking_genes, genome.paper_genome()]).astype(np.float32)
    K = np.array([[5.0, 2.0, 1.0, 3.0], [0.0, 0.0, 0.0, 0.0]], np.float32)
    cmds = jnp.broadcast_to(NEUTRAL, (3, 120, 2))
    got = steer.rollout_genes(legs, jnp.asarray(np.hstack([genes, K])), cmds)
    want = legs.rollout_genes(jnp.asarray(genes), 120)
    for k in range(3):
        assert np.array_equal(np.asarray(got[:, k]), np.asarray(want))
    # About another neutral speed: its own neutral command is the gait.
    fast = jnp.broadcast_to(jnp.asarray([0.2, 0.0], jnp.float32), (1, 120, 2))
    got = steer.rollout_genes(legs, jnp.asarray(np.hstack([genes, K])), fast, 0.2)
    assert np.array_equal(np.asarray(got[:, 0]), np.asarray(want))
    slow = steer.rollout_genes(legs, jnp.asarray(np.hstack([genes, K])), fast, 0.1)
    assert not np.array_equal(np.asarray(slow[0, 0]), np.asarray(want[0]))


def test_the_neutral_speed_moves_the_command_factors():
    """dv is the command less v_ref: the pace and stride of a command about
    v_ref = 0.2 are those of the same offset about the default 0.1."""
    K = jnp.asarray([2.0, 3.0, 0.5, 1.0], jnp.float32)
    r, st, tu = command.factors(K, jnp.asarray([0.15, 0.1], jnp.float32), 0.2)
    assert float(r) == pytest.approx(1 - 3.0 * 0.05, rel=1e-6)
    assert float(st) == pytest.approx(1 - 2.0 * 0.05, rel=1e-6)
    assert float(tu) == pytest.approx(0.05, rel=1e-6)
    r0, st0, _ = command.factors(K, jnp.asarray([0.05, 0.1], jnp.float32))
    assert float(r) == pytest.approx(float(r0), rel=1e-5)
    assert float(st) == pytest.approx(float(st0), rel=1e-5)


def test_a_command_changes_the_cycle_as_documented(walking_genes):
    """Pace: the oscillator's dt times 1 + K1 dv; stride: hip pitch and knee
    angles times 1 + K0 dv, the hip pitches times 1 -+ K2 w; hip yaw K3 w
    times its leg's hip pitch target."""
    W, mu = genome.decode(jnp.asarray(walking_genes))
    legs = Controller()
    K = jnp.asarray([2.0, 1.0, 0.5, 1.0], jnp.float32)
    v, w = 0.15, 0.2
    s0 = oscillator.default_state()
    for _ in range(40):  # into the rhythm
        s0, _, _ = legs.step(W, mu, s0)
    s, q = command.step(legs, W, mu, K, s0, jnp.asarray([v, w], jnp.float32))
    rate, stride, turn = 1 + 1.0 * 0.05, 1 + 2.0 * 0.05, 0.5 * 0.2
    osc = legs.osc.replace(dt=jnp.float32(legs.osc.dt) * jnp.float32(rate))
    s_ref, y = oscillator.step_control(W, osc, s0)
    np.testing.assert_allclose(np.asarray(s.x), np.asarray(s_ref.x), rtol=1e-6)
    theta = np.asarray(gait.oscillator_angles(y, mu))
    theta = theta * [stride * (1 - turn), 1, stride * (1 + turn), 1, stride, stride]
    q_ref = np.asarray(gait.angle_targets(jnp.asarray(theta, jnp.float32)))
    q = np.asarray(q)
    hp = gait.HIP_PITCH
    np.testing.assert_allclose(
        np.delete(q, [0, 6]), np.delete(q_ref, [0, 6]), atol=1e-6
    )
    np.testing.assert_allclose(q[[0, 6]], 1.0 * w * q_ref[[hp, 6 + hp]], atol=1e-6)
    # A faster command speeds the rhythm: after 1 s the phase has moved on.
    fast = slow = s0
    cstep = jax.jit(lambda s, c: command.step(legs, W, mu, K, s, c))
    for _ in range(100):
        fast, _ = cstep(fast, jnp.asarray([0.2, 0.0], jnp.float32))
        slow, _ = cstep(slow, NEUTRAL)
    assert not np.allclose(np.asarray(fast.x), np.asarray(slow.x), atol=1e-3)


def test_command_gains_are_clipped_to_their_bounds():
    k = command.gains(jnp.asarray([99.0, -5.0, -9.0, 3.0]))
    assert np.asarray(k).tolist() == [10.0, 0.0, -2.0, 3.0]
    # The hip yaw gain decodes down to -6: its sign may be a gait's.
    k = command.gains(jnp.asarray([[1.0, 1.0, 0.0, -2.0], [1.0, 1.0, 0.0, -9.0]]))
    assert np.asarray(k)[:, 3].tolist() == [-2.0, -6.0]


def test_a_negative_yaw_gain_yaws_the_legs_the_other_way(walking_genes):
    """K3 < 0: the same cycle with each hip yaw target negated (a gait that
    the positive gain turns right turns left), every other target the same."""
    W, mu = genome.decode(jnp.asarray(walking_genes))
    legs = Controller()
    s0 = oscillator.default_state()
    for _ in range(40):  # into the rhythm, a hip pitch away from 0
        s0, _, _ = legs.step(W, mu, s0)
    cmd = jnp.asarray([0.1, 0.2], jnp.float32)
    q = [np.asarray(command.step(legs, W, mu, jnp.asarray([0.0, 1.0, 0.5, k]), s0,
                                 cmd)[1]) for k in (2.0, -2.0)]  # fmt: skip
    yaws = [gait.HIP_YAW, 6 + gait.HIP_YAW]
    assert np.all(np.abs(q[0][yaws]) > 1e-3)
    np.testing.assert_array_equal(q[1][yaws], -q[0][yaws])
    np.testing.assert_array_equal(np.delete(q[1], yaws), np.delete(q[0], yaws))


def test_a_search_keeps_the_yaw_gain_positive_unless_told():
    """physics.command_yaw_min is the search's low bound of the hip yaw gain
    (0 by default; down to -6), checked in one line."""
    cfg = config.preset("quick3d")
    ph = dataclasses.replace(cfg.physics, commands=True)
    assert dataclasses.replace(cfg, physics=ph).gene_bounds()[0][-1] == 0.0
    ph = dataclasses.replace(ph, command_yaw_min=-6.0)
    low, high = dataclasses.replace(cfg, physics=ph).gene_bounds()
    assert (low[-1], high[-1]) == (-6.0, 6.0)
    for bad in (0.5, -6.5, float("nan"), True, "-1"):
        match = r"command_yaw_min must be in \[-6, 0\]"
        with pytest.raises(ConfigError, match=match) as e:
            PhysicsConfig(kind="3d", command_yaw_min=bad)
        assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    "v, w, match",
    [
        (float("nan"), 0.0, "speed command must be finite"),
        (0.1, float("inf"), "turn command must be finite"),
        (0.5, 0.0, r"outside the range .*\[0.05, 0.2\] m/s"),
        (0.1, -0.4, r"outside the range .*\[-0.3, 0.3\] rad/s"),
    ],
)
def test_bad_commands_are_one_line(v, w, match):
    ph = PhysicsConfig(kind="3d", commands=True)
    with pytest.raises(ConfigError, match=match) as err:
        steer.check_commands([v], [w], ph)
    assert "\n" not in str(err.value)


# -- the 3-D side ---------------------------------------------------------------------


def test_schedules_start_neutral_and_stay_in_range():
    ph = PhysicsConfig(kind="3d", seconds=8.0, starts=4, commands=True)
    s = steer.schedules(ph, 0)
    assert s.shape == (4, 800, 2)
    assert np.allclose(s[:, :200], [command.V_REF, 0.0])
    assert s[:, 200:, 0].min() >= 0.05 and s[:, 200:, 0].max() <= 0.2
    assert np.abs(s[:, 200:, 1]).max() <= 0.3
    assert np.array_equal(s, steer.schedules(ph, 0))
    assert not np.array_equal(s, steer.schedules(ph, 0, draw=1))
    assert not np.array_equal(s, steer.schedules(ph, 1))
    fast = PhysicsConfig(kind="3d", seconds=8.0, starts=4, commands=True,
                         command_v_ref=0.15)  # fmt: skip
    f = steer.schedules(fast, 0)
    assert np.allclose(f[:, :200], [0.15, 0.0])
    assert np.array_equal(f[:, 200:], s[:, 200:])  # the same draws after it


def test_measure_on_an_arc():
    """A CoM on a circle at v = 0.12 m/s turning at w = 0.25 rad/s: the
    window's speed along the heading and yaw rate, across the +-pi wrap."""
    v, w, t = 0.12, 0.25, np.arange(2000) * walk3d.DT
    yaw = 3.0 + w * t  # crosses pi
    obs = np.zeros((len(t), walk3d.N_OBS))
    obs[:, 5] = v / w * (np.sin(yaw) - np.sin(yaw[0]))
    obs[:, 6] = -v / w * (np.cos(yaw) - np.cos(yaw[0]))
    obs[:, walk3d.YAW] = (yaw + np.pi) % (2 * np.pi) - np.pi
    got_v, got_w = steer.measure(obs, (100, 400))
    assert got_w == pytest.approx(w, rel=1e-9)
    assert got_v == pytest.approx(v, rel=1e-4)  # the arc, not the chord


def test_tracking_scores_a_fall_as_the_worst():
    ph = PhysicsConfig(
        kind="3d",
        seconds=4.0,
        starts=1,
        commands=True,
        command_segments=2,
        command_settle=0.5,
    )
    obs = np.zeros((400, walk3d.N_OBS), np.float32)
    obs[:, 5] = np.arange(400) * walk3d.DT * 0.1  # 0.1 m/s straight
    cmd = jnp.asarray(np.tile([0.1, 0.0], (400, 1)), jnp.float32)
    err, ev, ew = steer.tracking(jnp.asarray(obs), cmd, 400, ph)
    assert float(err) == pytest.approx(0.0, abs=1e-3)
    err, _, _ = steer.tracking(jnp.asarray(obs), cmd, 300, ph)  # falls in segment 2
    assert float(err) == pytest.approx(steer.ERROR_CAP / 2, abs=1e-3)
    # Standing still scores worse than walking at a wrong fixed speed.
    fast = jnp.asarray(np.tile([0.2, 0.0], (400, 1)), jnp.float32)
    e_still = steer.tracking(jnp.asarray(obs * 0.0), fast, 400, ph)[0]
    e_slow = steer.tracking(jnp.asarray(obs * 0.4), fast, 400, ph)[0]  # 0.04 m/s
    assert float(e_slow) < float(e_still)


def test_physics_commands_are_validated():
    with pytest.raises(ConfigError, match='commands needs kind = "3d"'):
        PhysicsConfig(commands=True)
    with pytest.raises(ConfigError, match="speed_range"):
        PhysicsConfig(kind="3d", commands=True, speed_range=(0.2, 0.1))
    with pytest.raises(ConfigError, match="command_settle must leave"):
        PhysicsConfig(kind="3d", seconds=2.0, commands=True, command_settle=0.9)
    PhysicsConfig(kind="3d", seconds=2.0, command_settle=0.9)  # no commands: fine
    assert PhysicsConfig().command_v_ref == command.V_REF
    for bad in (0.0, -0.1, 1.5, float("nan"), True, "0.1"):
        with pytest.raises(ConfigError, match="command_v_ref must be a speed"):
            PhysicsConfig(kind="3d", command_v_ref=bad)
    with pytest.raises(ConfigError, match=r"command_v_ref \(0.3 m/s\) must lie in"):
        PhysicsConfig(kind="3d", commands=True, command_v_ref=0.3)
    PhysicsConfig(kind="3d", command_v_ref=0.3)  # no commands: not a command
    PhysicsConfig(kind="3d", commands=True, command_v_ref=0.2)  # the range's top
    with pytest.raises(ConfigError, match="was not evolved with commands"):
        steer.require_commands(PhysicsConfig(kind="3d"), "runs/x")


@pytest.mark.parametrize("feedback", ["none", "roll:hip_roll:evolve"])
def test_the_evaluator_walks_a_steering_run_about_its_neutral_speed(gait3d, feedback):
    """One neutral segment: the walk is the gait's own whatever v_ref (open
    and closed loop), so every walking term is the same and only the speed
    error moves, by the 0.1 m/s between the two neutral speeds."""
    fp, fc = fterms.default_params(), fterms.default_config()
    osc = oscillator.default_params()
    terms = []
    for v_ref in (0.1, 0.2):
        ph = PhysicsConfig(kind="3d", impl="c", seconds=1.0, starts=1,
                           commands=True, command_segments=1, command_settle=0.2,
                           command_v_ref=v_ref, feedback=feedback)  # fmt: skip
        extra = [0.0] * ph.n_feedback_genes
        genes = jnp.asarray([list(gait3d) + extra + list(command.GENE_START)],
                            jnp.float32)  # fmt: skip
        terms.append(np.asarray(fitness3d.evaluator(ph, 0)(genes, fp, fc, osc)[1][0]))
    names = list(physics_terms(ph))
    i = names.index("command_speed_error")
    walking = [j for j, n in enumerate(names) if not n.startswith("command_")]
    np.testing.assert_array_equal(terms[0][walking], terms[1][walking])
    assert terms[1][i] - terms[0][i] == pytest.approx(0.1, abs=0.01)


def test_a_positive_turn_command_turns_left_in_c(gait3d):
    """MuJoCo C, 8 s from standing, the hip yaw gain alone: +0.3 rad/s turns
    the walk left, -0.3 right, 0 keeps the heading."""
    cfg = fitness3d.env_config(fterms.default_config())
    r = walk3d.env(cfg).robot
    q0 = np.repeat(r.stand_qpos[None], 3, 0)
    s = steer.Steerer(
        gait3d,
        np.array([0, 0, 0, 1.5], np.float32),
        None,
        cfg,
        q0,
        np.zeros((3, r.mj_model.nv)),
    )
    cmd = np.array([[0.1, 0.3], [0.1, 0.0], [0.1, -0.3]])
    obs = np.stack([s.step(cmd) for _ in range(800)], 1)
    assert not s.fallen(obs[:, -1]).any()
    turned = np.degrees(np.diff(steer.unwrap(obs[:, [0, -1], walk3d.YAW]))[:, 0])
    assert turned[0] > 20 and turned[2] < -20 and abs(turned[1]) < 5


def test_the_heading_controller_turns_toward_its_target(gait3d):
    """The proportional controller's sign: a target to the left gives w > 0,
    and in C the walk ends on a heading 30 degrees left of its start."""
    from cpgevo.analysis import steer_run

    assert steer.heading_command(0.5, 0.0, 1.0, 0.3) == pytest.approx(0.3)
    assert steer.heading_command(-0.1, 0.0, 1.0, 0.3) == pytest.approx(-0.1)
    assert steer.heading_command(3.0, -3.0, 1.0, 1.0) < 0  # the short way round
    ph = PhysicsConfig(kind="3d", commands=True)
    g = steer_run.Gait(
        gait3d,
        np.array([0, 0, 0, 1.5], np.float32),
        None,
        fterms.default_config(),
        ph,
        "default",
    )
    plan = steer_run.Plan("heading", speed=0.1, heading=np.radians(30.0), gain=1.0)
    trace = steer_run.walk(g, plan, 12.0, keep_qpos=False)
    assert trace["fell_s"] == [None]
    yaw = steer.unwrap(trace["obs"][0, :, walk3d.YAW].astype(np.float64))
    final = np.degrees(np.mean(yaw[-200:]) - trace["heading0"][0])
    assert 20 < final < 40


def test_the_heading_loop_leads_lags_and_does_not_wind_up():
    """``steer.track_rate``: on the reference it sends the command; a heading
    behind it (or drifted right at w = 0) turns more left; capped, the
    reference waits; it never runs more than TRACK_LIMIT ahead."""
    dt = steer.DT
    sent, ref = steer.track_rate([0.2], [1.0], [1.0], 1.0, 0.3)
    assert ref[0] == pytest.approx(1.0 + 0.2 * dt)
    assert sent[0] == pytest.approx(0.2 + 0.2 * dt)
    sent, ref = steer.track_rate([0.2], [1.05], [1.0], 1.0, 0.3)
    assert sent[0] == pytest.approx(0.2 + 0.05 + 0.2 * dt)
    sent, _ = steer.track_rate([0.0], [0.0], [-0.05], 2.0, 0.3)  # drifted right
    assert sent[0] == pytest.approx(0.1)
    sent, _ = steer.track_rate([-0.2], [-1.05], [-1.0], 1.0, 0.3)
    assert sent[0] == pytest.approx(-0.2 - 0.05 - 0.2 * dt)
    # Capped and behind: the reference does not advance (no wind-up).
    sent, ref = steer.track_rate([0.3], [0.2], [0.0], 1.0, 0.3)
    assert sent[0] == pytest.approx(0.3) and ref[0] == pytest.approx(0.2)
    sent, ref = steer.track_rate([-0.3], [-0.2], [0.0], 1.0, 0.3)
    assert sent[0] == pytest.approx(-0.3) and ref[0] == pytest.approx(-0.2)
    # Pushed round by 1 rad: the reference is dragged to TRACK_LIMIT behind.
    _, ref = steer.track_rate([0.0], [0.0], [1.0], 1.0, 0.3)
    assert ref[0] == pytest.approx(1.0 - steer.TRACK_LIMIT)


def _obs_along(v, heading, n):
    """``obs[n, 15]`` of a CoM moving at ``v`` m/s along ``heading`` rad,
    the measured heading wobbling by 1 mrad and wrapped to (-pi, pi] (at pi
    it jumps between the two ends every cycle)."""
    obs = np.zeros((n, walk3d.N_OBS))
    t = np.arange(n) * steer.DT
    obs[:, 5], obs[:, 6] = v * t * np.cos(heading), v * t * np.sin(heading)
    wobble = heading + 1e-3 * (-1.0) ** np.arange(n)
    obs[:, walk3d.YAW] = (wobble + np.pi) % (2 * np.pi) - np.pi
    return obs


@pytest.mark.parametrize("heading", [0.0, 2.0, np.pi])
def test_the_speed_loop_measures_along_the_heading_and_does_not_wind_up(heading):
    """``steer.SpeedTracker``: at the commanded speed it sends the command;
    slower, more (capped at the range's top, its integral bounded there);
    along any heading, the wrapped one at pi included."""
    tr = steer.SpeedTracker((0.05, 0.2), 1)
    obs = _obs_along(0.1, heading, 300)
    sent = [tr.step([0.1], o[None])[0] for o in obs]
    assert np.allclose(sent, 0.1, atol=1e-6)
    tr = steer.SpeedTracker((0.05, 0.2), 1, give_up_s=np.inf)
    obs = _obs_along(0.05, heading, 1000)
    sent = np.array([tr.step([0.1], o[None])[0] for o in obs])
    assert sent[150] > 0.1 and sent.max() == pytest.approx(0.2)
    assert tr._integ[0] <= (0.2 - 0.1) / tr.ki + 0.05 * steer.DT + 1e-12
    fast = steer.SpeedTracker((0.05, 0.2), 1)
    assert [fast.step([0.1], o[None])[0] for o in _obs_along(0.15, heading, 200)][
        -1
    ] < 0.1


def _obs_speeds(v0, v1, t1, n):
    """``obs[n, 15]`` of a CoM along x at ``v0`` m/s, then ``v1`` from ``t1`` s."""
    obs = np.zeros((n, walk3d.N_OBS))
    t = np.arange(n) * steer.DT
    obs[:, 5] = np.where(t < t1, v0 * t, v0 * t1 + v1 * (t - t1))
    return obs


def test_the_speed_loop_lets_go_of_a_gait_that_does_not_answer():
    """Capped for ``SPEED_GIVE_UP_S`` with the speed not moving: the loop
    sends the command itself until the command changes, then tries again;
    a gait whose speed rises under the capped command keeps the loop, and
    a robot at its command is never capped."""

    def sent(obs, v_of_k, **kw):
        tr = steer.SpeedTracker((0.05, 0.2), 1, **kw)
        return np.array(
            [tr.step([v_of_k(k)], o[None])[0] for k, o in enumerate(obs)]
        ), tr

    deaf = _obs_speeds(0.05, 0.05, 0.0, 1500)
    out, tr = sent(deaf, lambda k: 0.1)
    capped = np.flatnonzero(out > 0.199)
    assert len(capped) and tr.released[0] and out[-1] == 0.1
    # Let go once capped 2 s in all (the cap reached after about 3 s here).
    first_ff = np.flatnonzero((out == 0.1) & (np.arange(len(out)) > capped[0]))[0]
    assert first_ff - capped[0] == pytest.approx(
        steer.SPEED_GIVE_UP_S / steer.DT, abs=5
    )
    assert np.all(out[first_ff:] == 0.1) and tr._integ[0] == 0.0
    # A new command re-arms it: capped again, then let go again.
    out, tr = sent(deaf, lambda k: 0.1 if k < 800 else 0.15)
    assert out[799] == 0.1 and out[850] > 0.199 and out[-1] == 0.15
    # Never with the give-up off, nor for a gait that answers the cap.
    out, tr = sent(deaf, lambda k: 0.1, give_up_s=np.inf)
    assert not tr.released[0] and out[-1] > 0.199
    out, tr = sent(_obs_speeds(0.05, 0.09, 3.5, 1500), lambda k: 0.1)
    assert not tr.released[0] and out[-1] > 0.199
    out, tr = sent(_obs_speeds(0.1, 0.1, 0.0, 1500), lambda k: 0.1)
    assert not tr.released[0] and np.allclose(out, 0.1, atol=1e-6)


def test_the_speed_loop_takes_back_a_gait_that_crosses_its_command():
    """Let go while too slow (0.05 m/s at a 0.1 command), the gait then
    overshoots (0.14 from 8 s): once the measured speed crosses the command
    the loop takes it back and slows it (down to the range's floor here;
    the fake gait does not answer that either, so it is let go again 2 s
    later); with ``take_back=False`` it keeps sending the command (the loop
    of 2026-12-21)."""
    obs = _obs_speeds(0.05, 0.14, 8.0, 1500)
    for take_back in (True, False):
        tr = steer.SpeedTracker((0.05, 0.2), 1, take_back=take_back)
        out, released = [], []
        for o in obs:
            out.append(tr.step([0.1], o[None])[0])
            released.append(bool(tr.released[0]))
        out, released = np.array(out), np.array(released)
        let_go = np.flatnonzero(released)[0]
        assert 400 < let_go < 800 and np.all(out[let_go:800] == 0.1)
        if take_back:
            back = let_go + np.flatnonzero(~released[let_go:])[0]
            # the 1 s window's mean passes 0.1 m/s 5/9 s after the step
            assert 800 + 50 <= back <= 800 + 60
            assert out[back] < 0.1 and out[back:].min() < 0.051
            again = back + np.flatnonzero(released[back:])[0]
            assert again - back > steer.SPEED_GIVE_UP_S / steer.DT
            assert released[-1] and out[-1] == 0.1
        else:
            assert released[-1] and out[-1] == 0.1


def test_the_loops_track_in_c(gait3d):
    """MuJoCo C, 10 s from standing, a weak hip-yaw gain: the heading loop
    takes the yaw rate from a third of a 0.1 rad/s command to within 0.02 of
    it; the speed loop sends more when the walk is slower than commanded
    and less when faster, up to the range's caps, and since this gait's
    speed hardly follows its pace it lets go there and ends sending the
    command itself."""
    from cpgevo.analysis import steer_run

    ph = PhysicsConfig(kind="3d", commands=True)
    K = np.array([0, 3, 0, 1.5], np.float32)
    g = steer_run.Gait(gait3d, K, None, fterms.default_config(), ph, "default")

    def walk(v, w, loops):
        plan = steer_run.Plan(
            "fixed", speed=v, turn=w, track_turn=loops, track_speed=loops
        )
        tr = steer_run.walk(g, plan, 10.0, keep_qpos=False)
        assert tr["fell_s"] == [None]
        o = tr["obs"][0].astype(np.float64)
        return steer.measure(o, (400, 999)), tr["sent"][0]

    (_, open_rate), sent = walk(0.1, 0.1, False)
    assert np.all(sent == np.float32([0.1, 0.1]))
    (_, rate), sent = walk(0.1, 0.1, True)
    assert abs(rate - 0.1) < 0.02 < 0.05 < abs(open_rate - 0.1)
    assert sent[:, 1].max() > 0.2  # the loop turned harder than commanded
    (v, _), sent = walk(0.13, 0.0, True)
    assert v < 0.13 and sent[:, 0].max() == pytest.approx(0.2)
    assert sent[-1, 0] == np.float32(0.13)
    (v, _), sent = walk(0.07, 0.0, True)
    assert v > 0.07 and sent[:, 0].min() == pytest.approx(0.05)
    assert sent[-1, 0] == np.float32(0.07)


def test_a_steered_walk_takes_pushes(gait3d):
    """``steer_run.walk(disturbances=...)``: a no-op disturbance is the
    undisturbed walk bit for bit; a 1 N*s push to the left (+y) for 0.1 s
    from 0.3 s moves the robot's CoM left of the unpushed one's (2 cm at
    0.6 s, then it steps back); a count that does not match
    the robots is one line."""
    from cpgevo.analysis import steer_run
    from cpgevo.body.walk3d import Disturbance

    ph = PhysicsConfig(kind="3d", commands=True)
    K = np.array([0, 3, 0, 1.5], np.float32)
    g = steer_run.Gait(gait3d, K, None, fterms.default_config(), ph, "default")
    plan = steer_run.Plan("fixed", speed=0.1, turn=0.0, track_speed=False)
    none = steer_run.walk(g, plan, 1.0, keep_qpos=False)
    same = steer_run.walk(g, plan, 1.0, keep_qpos=False, disturbances=(Disturbance(),))
    assert np.array_equal(none["obs"], same["obs"])
    push = Disturbance(push=1.0, push_angle=np.pi / 2, push_start=0.3)
    pushed = steer_run.walk(g, plan, 1.0, keep_qpos=False, disturbances=(push,))
    assert np.array_equal(pushed["obs"][0, :29], none["obs"][0, :29])
    left = pushed["obs"][0, :, 6] - none["obs"][0, :, 6]  # CoM y
    assert left.max() > 0.01 and left.min() > -1e-3
    with pytest.raises(ConfigError, match="2 disturbances for 1 robots"):
        steer_run.walk(g, plan, 1.0, disturbances=(push, push))


# -- runs and the command -------------------------------------------------------------


def test_a_steering_run_records_its_command_gains(steer_run_dir):
    best = json.loads((steer_run_dir / "best.json").read_text())
    assert len(best["genes"]) == genome.N_GENES + command.N_GENES
    assert best["command_genes"] == command.N_GENES
    assert set(command.GENE_NAMES) <= set(best["commands"])
    assert {"command_speed_error", "command_turn_error"} <= set(best["terms"])
    genes, spec = genome.load_gait(steer_run_dir / "best.json")
    assert genes.shape == (genome.N_GENES,) and spec is None


def test_cpgevo_steer_writes_its_report(steer_run_dir, tmp_path, capsys):
    out = tmp_path / "steer"
    rc = cli.main(
        [
            "steer",
            str(steer_run_dir),
            "--speed",
            "0.15",
            "--turn",
            "0.1",
            "--seconds",
            "1",
            "--no-video",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    rec = json.loads((out / "steer.json").read_text())
    assert rec["plan"]["kind"] == "fixed" and rec["summary"]["robots"] == 1
    assert rec["plan"]["speed_give_up"] is True and len(rec["speed_let_go"]) == 1
    assert (out / "steer.png").is_file()
    cap = capsys.readouterr()
    line = [
        x for x in (cap.out + cap.err).splitlines() if x.startswith("cpgevo steer:")
    ]
    assert len(line) == 1 and "of 1 stay up 1 s" in line[0]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--speed", "0.5"], "outside the range"),
        (["--speed", "nan"], "must be finite"),
        (["--turn", "-1"], "outside the range"),
        (["--square", "0"], "--square must be a side > 0"),
        (["--seconds", "0"], "--seconds must be in"),
    ],
)
def test_cpgevo_steer_refuses_bad_input_before_writing(
    steer_run_dir, tmp_path, capsys, args, match
):
    out = tmp_path / "steer"
    rc = cli.main(["steer", str(steer_run_dir), "--out", str(out), "--no-video", *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and match in err[0]
    assert not out.exists()


def test_cpgevo_steer_targets_is_steer_evals_evaluation(steer_run_dir, tmp_path):
    """``cpgevo steer --targets`` walks every target row (and the square
    unless --square-starts 0) and writes targets.json / targets.md; its rows
    are experiments/steer_eval.py's to the bit (one evaluation,
    ``steer_targets``)."""
    import sys

    from cpgevo.analysis import steer_targets

    out = tmp_path / "targets"
    argv = ["steer", str(steer_run_dir), "--targets", "--starts", "1",
            "--square-starts", "0", "--seconds", "1", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    rec = json.loads((out / "targets.json").read_text())
    names = [(r["name"], r["command"]) for r in rec["rows"]]
    assert names == [(n, [v, w]) for n, v, w, _, _ in steer_targets.commands()]
    assert rec["square"] is None and rec["loops"]["track_speed"] is True
    assert all(r["robots"] == 1 for r in rec["rows"])
    assert (out / "targets.md").read_text().startswith("| test |")
    sys.path.insert(0, str(Path(__file__).parents[1] / "experiments"))
    import steer_eval

    other = tmp_path / "eval"
    argv = [str(steer_run_dir), "--starts", "1", "--square-starts", "0",
            "--seconds", "1", "--out", str(other)]  # fmt: skip
    assert steer_eval.main(argv) == 0
    assert json.loads((other / "steer_eval.json").read_text())["rows"] == rec["rows"]


@pytest.mark.parametrize(
    "args, match",
    [
        (["--targets", "--speed", "0.1"], "--targets walks its own commands"),
        (["--targets", "--push", "-1"], "--push must be in [0, 10]"),
        (["--targets", "--starts", "0"], "--starts must be an integer in [1, 256]"),
        (["--targets", "--seconds", "nan"], "--seconds must be in [1, 600]"),
        (["--push", "1"], "--push goes with --targets"),
    ],
)
def test_cpgevo_steer_targets_refuses_bad_input_before_writing(
    steer_run_dir, tmp_path, capsys, args, match
):
    out = tmp_path / "targets"
    rc = cli.main(["steer", str(steer_run_dir), "--out", str(out), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and match in err[-1], err
    assert not out.exists()


def test_a_command_table_is_read_and_checked(tmp_path):
    from cpgevo.analysis import steer_run

    good = tmp_path / "t.csv"
    good.write_text("t,v,w\n0,0.1,0\n5,0.15,0.2\n")
    assert steer_run.read_table(good) == ((0.0, 0.1, 0.0), (5.0, 0.15, 0.2))
    for text, match in (
        ("0,0.1\n", "three numbers"),
        ("1,0.1,0\n", "start at 0"),
        ("0,0.1,0\n0,0.2,0\n", "increase"),
        ("0,x,0\n", "not a table"),
    ):
        bad = tmp_path / "bad.csv"
        bad.write_text(text)
        with pytest.raises(InputFileError, match=match):
            steer_run.read_table(bad)


def test_humanoid_yaw_of_a_turned_trunk():
    a = 0.7
    q = np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])
    assert humanoid.quat_to_yaw(q) == pytest.approx(a)
    assert float(humanoid.quat_to_yaw(jnp.asarray(q, jnp.float32))) == pytest.approx(a)


def test_steer_eval_tiny(steer_run_dir, tmp_path):
    """experiments/steer_eval.py on the tiny run: every target row and the
    square are measured and written."""
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "experiments"))
    import steer_eval

    out = tmp_path / "eval"
    args = [str(steer_run_dir), "--starts", "1", "--square-starts", "1",
            "--seconds", "1", "--square-seconds", "1", "--out", str(out)]  # fmt: skip
    assert steer_eval.main(args) == 0
    rec = json.loads((out / "steer_eval.json").read_text())
    assert len(rec["rows"]) == len(steer_eval.SPEEDS) + len(steer_eval.TURNS)
    assert rec["square"]["robots"] == 1 and rec["push_Ns"] == 0.0
    assert (out / "steer_eval.md").read_text().startswith("| test |")
    bad = tmp_path / "bad"
    assert steer_eval.main([str(steer_run_dir), "--push", "-1", "--out", str(bad)]) == 2
    assert not bad.exists()


def test_prior_gains_and_another_neutral_speed(steer_run_dir, gait3d, tmp_path):
    """``steer_run.load(prior=True, v_ref=V)``: the run's gait with the
    hand-set gains about the neutral speed V; walked in C at the command
    (V, 0) it is the fixed gait's walk bit for bit (the Steerer's cycles
    use V); bad combinations are one line, before anything is written."""
    import sys

    from cpgevo.analysis import steer_run

    g = steer_run.load(steer_run_dir, prior=True, v_ref=0.2)
    assert np.array_equal(g.K, np.float32(command.GENE_START))
    assert g.physics.command_v_ref == 0.2
    with pytest.raises(ConfigError, match="exclude each other"):
        steer_run.load(steer_run_dir, fixed=True, prior=True)
    with pytest.raises(ConfigError, match="must lie in speed_range"):
        steer_run.load(steer_run_dir, prior=True, v_ref=0.3)
    ph = dataclasses.replace(g.physics, command_v_ref=0.2)
    cfg = fterms.default_config()
    walks = []
    for K in (command.GENE_START, (0.0, 0.0, 0.0, 0.0)):
        gait = steer_run.Gait(gait3d, np.float32(K), None, cfg, ph, "default")
        plan = steer_run.Plan("fixed", speed=0.2, turn=0.0, track_turn=False,
                              track_speed=False)  # fmt: skip
        walks.append(steer_run.walk(gait, plan, 1.0, keep_qpos=False)["obs"])
    assert np.array_equal(walks[0], walks[1])
    sys.path.insert(0, str(Path(__file__).parents[1] / "experiments"))
    import steer_eval

    bad = tmp_path / "bad"
    args = [str(steer_run_dir), "--prior", "--v-ref", "0.3", "--out", str(bad)]
    assert steer_eval.main(args) == 2
    assert not bad.exists()


def test_steer_gains_tiny(steer_run_dir, tmp_path, capsys):
    """experiments/steer_gains.py on the tiny run: every pair is walked, the
    tuned folder is a run ``cpgevo steer`` reads with the chosen gains, the
    source untouched; bad input is one line, exit 2, nothing written."""
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "experiments"))
    import steer_gains

    from cpgevo.analysis import steer_run

    src = (steer_run_dir / "best.json").read_text()
    out = tmp_path / "tuned"
    args = [str(steer_run_dir), "--starts", "1", "--seconds", "1",
            "--stride", "0,1", "--rate", "2", "--out", str(out)]  # fmt: skip
    assert steer_gains.main(args) == 0
    rec = json.loads((out / "steer_gains.json").read_text())
    assert [r["K"][:2] for r in rec["rows"]] == [[0.0, 2.0], [1.0, 2.0]]
    assert rec["chosen"] == [0.0, 2.0, *rec["rows"][0]["K"][2:]]  # a tie: smaller
    gait = steer_run.load(out)
    assert np.allclose(gait.K, rec["chosen"])
    assert (steer_run_dir / "best.json").read_text() == src
    bad = tmp_path / "bad"
    assert steer_gains.main([str(steer_run_dir), "--out", str(bad), "--rate", "9"]) == 2
    assert steer_gains.main([str(steer_run_dir), "--out", str(out)]) == 2  # not empty
    assert not bad.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--rate values must be in [0, 5]" in err[0]


def test_steer_gains_from_any_3d_run_with_prior_gains(steer_run_dir, tmp_path):
    """``--prior --v-ref 0.2`` on a 3-D run without command gains: the folder
    written is a steering run (commands on, the neutral speed 0.2, the
    chosen speed gains and the hand-set turn gains after the gait's genes)
    that ``steer_run.load`` reads as it was walked."""
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "experiments"))
    import steer_gains

    from cpgevo.analysis import steer_run

    src = tmp_path / "plain"  # the tiny run's gait as a run without commands
    src.mkdir()
    record = json.loads((steer_run_dir / "config.json").read_text())
    record["config"]["physics"]["commands"] = False
    (src / "config.json").write_text(json.dumps(record))
    best = json.loads((steer_run_dir / "best.json").read_text())
    best["genes"] = best["genes"][: -command.N_GENES]
    for key in ("commands", "command_genes"):
        best.pop(key, None)
    (src / "best.json").write_text(json.dumps(best))
    with pytest.raises(ConfigError, match="was not evolved with commands"):
        steer_run.load(src)
    out = tmp_path / "tuned"
    args = [str(src), "--prior", "--v-ref", "0.2", "--starts", "1", "--seconds",
            "1", "--stride", "1", "--rate", "4", "--out", str(out)]  # fmt: skip
    assert steer_gains.main(args) == 0
    gait = steer_run.load(out)
    want = [1.0, 4.0, *command.GENE_START[2:]]
    assert np.array_equal(gait.K, np.float32(want))
    assert gait.physics.command_v_ref == 0.2 and gait.physics.commands
    assert np.array_equal(gait.genes, np.float32(best["genes"]))
    written = json.loads((out / "best.json").read_text())
    assert written["commands"]["v_ref"] == 0.2 and written["tuned"]["prior"]


def test_fastest_member_picks_the_fastest_that_stays_up(tmp_path, capsys):
    """experiments/fastest_member.py: the fastest member from standing among
    those up from standing and from >= 28 of 32 starts, walking >= 0.05
    m/s; none: exit 1; not a sweep: one line, exit 2."""
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "experiments"))
    import fastest_member

    sweep = tmp_path / "sweep"
    members = (("a", 0.10, False, 32), ("b", 0.25, False, 27), ("s", 0.01, False, 32),
               ("c", 0.21, False, 28), ("d", 0.30, True, 32))  # fmt: skip
    for name, speed, fell, up in members:
        (sweep / "runs" / name).mkdir(parents=True)
        check = {"standing": {"forward_speed": speed, "fell": fell},
                 "perturbed": {"stay_up": up, "starts": 32}}  # fmt: skip
        (sweep / "runs" / name / "walk_check.json").write_text(json.dumps(check))
    assert fastest_member.main([str(sweep)]) == 0
    assert capsys.readouterr().out.strip() == str(sweep / "runs" / "c")
    assert fastest_member.main([str(sweep), "--up", "27"]) == 0
    assert capsys.readouterr().out.strip().endswith("b")
    assert fastest_member.main([str(sweep), "--min-speed", "0.22"]) == 1
    assert fastest_member.main([str(sweep), "--up", "32.5"]) == 2
    assert fastest_member.main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"fastest_member: {tmp_path} is not a finished sweep (no runs/)"
    (sweep / "runs" / "a" / "walk_check.json").write_text('{"standing": {}}')
    assert fastest_member.main([str(sweep)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("walk_check.json is not a walk check of cpgevo")
    (sweep / "runs" / "a" / "walk_check.json").unlink()
    rows = fastest_member.members(sweep)
    assert [r["name"] for r in rows] == ["b", "c", "d", "s"]
    assert fastest_member.fastest(rows, 32) is None
    assert fastest_member.fastest(rows, 32, min_speed=0.0)["name"] == "s"
