"""Sensory feedback into the oscillator and the balance learner's reach into
the legs (beyond the paper): config, signs (measured on the model), the env."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cpgevo import cli
from cpgevo.analysis import balance
from cpgevo.body import feedback, humanoid
from cpgevo.cpg import gait, genome, oscillator
from cpgevo.cpg.controller import Controller
from cpgevo.errors import ConfigError
from cpgevo.model.robot import load_robot
from cpgevo.planar import walker2d


@pytest.mark.parametrize(
    "spec, message",
    [
        ("yaw:hip_roll:1", "unknown signal 'yaw'"),
        ("roll:knee:1", "unknown joint 'knee'"),
        ("roll:hip_pitch:1", "roll feeds hip_roll, not hip_pitch"),
        ("roll:hip_roll:-0.5", "must be a finite number >= 0"),
        ("roll:hip_roll:nan", "must be a finite number >= 0"),
        ("roll:hip_roll", "is not SIGNAL:JOINT:GAIN"),
        ("roll:hip_roll:big", "is not a number"),
    ],
)
def test_bad_feedback_specs(spec, message):
    with pytest.raises(ConfigError, match=message):
        feedback.parse(spec)


def test_parse_round_trip():
    fb = feedback.parse("roll:hip_roll:0.5, pitch_rate:hip_pitch:0.1")
    assert fb.terms == (("roll", "hip_roll", 0.5), ("pitch_rate", "hip_pitch", 0.1))
    assert feedback.parse(fb.describe()) == fb
    assert not feedback.parse("none").on and feedback.parse(None).terms == ()


def _mean_pose(g_matrix, s, genes, n=300):
    """Mean leg targets over n cycles with a constant feedback signal s[4]."""
    W, mu = genome.decode(jnp.asarray(genes))
    osc = oscillator.default_params()
    osc = osc.replace(tonic=osc.tonic + jnp.asarray(g_matrix) @ jnp.asarray(s))
    q = Controller(osc=osc).rollout(W, mu, n)
    return np.asarray(q)[100:].mean(axis=0)


@pytest.mark.parametrize(
    "signal, joint", [("roll", "hip_roll"), ("pitch", "hip_pitch")]
)
def test_feedback_moves_the_com_against_the_lean(signal, joint, walking_genes):
    """A lean (positive signal) held through the oscillator shifts the gait's
    mean pose so that the CoM moves back over the soles: left of them for a
    lean to the right (roll > 0), behind them for a forward lean."""
    robot = load_robot()
    g = feedback.matrix(feedback.FeedbackConfig(((signal, joint, 1.0),)), robot,
                        gait.DEFAULT_READING)  # fmt: skip
    s = np.zeros(len(feedback.SIGNALS), np.float32)
    s[feedback.SIGNALS.index(signal)] = 0.2
    geom = walker2d.geometry(robot)

    def com_rel(q):
        k = walker2d.leg_kinematics(geom, jnp.asarray(q))
        return np.asarray(k.com - k.sole.mean(axis=0))

    d = com_rel(_mean_pose(g, s, walking_genes)) - com_rel(
        _mean_pose(g, np.zeros(len(feedback.SIGNALS), np.float32), walking_genes)
    )
    if joint == "hip_roll":
        assert d[1] > 1e-4  # CoM to +y (left) for a lean to the right
    else:
        assert d[0] < -1e-4  # CoM backward for a forward lean


def test_env_feedback_reads_the_imu(walking_genes):
    """With feedback, the env's targets follow the trunk's tilt; upright and
    still, they are the targets without feedback."""
    fb = feedback.parse("roll:hip_roll:2")
    plain = humanoid.HumanoidEnv()
    fed = humanoid.HumanoidEnv(humanoid.default_config().replace(feedback=fb))
    state = plain.reset(_key(), walking_genes)
    a = np.asarray(plain.targets(state, jnp.zeros(4))[1])
    b = np.asarray(fed.targets(state, jnp.zeros(4))[1])
    np.testing.assert_allclose(a, b, atol=1e-6)
    r = plain.robot
    quat = np.array([np.cos(0.1), np.sin(0.1), 0.0, 0.0], np.float32)  # roll 0.2
    sd = state.data.sensordata.at[r.quat_adr : r.quat_adr + 4].set(quat)
    tilted = state.replace(data=state.data.replace(sensordata=sd))
    c = np.asarray(fed.targets(tilted, jnp.zeros(4))[1])
    assert not np.allclose(a, c)
    legs = r.leg_actuator
    # Within the cycle the fed pairs move first: both hip rolls shift the
    # corrective way (joint space, the same for both legs: corrective_signs).
    sign = feedback.corrective_signs(r, gait.DEFAULT_READING)["hip_roll"]
    hip_roll = legs[[gait.HIP_ROLL, 6 + gait.HIP_ROLL]]
    assert np.all(sign * (c[hip_roll] - a[hip_roll]) > 1e-3)


def _key():
    import jax

    return jax.random.key(0)


# -- the learner's reach -------------------------------------------------------------


def test_leg_offsets_and_policy_shapes():
    cfg = balance.default_config().replace(outputs=("ankles", "hips"), leg_gain=0.1)
    off = np.asarray(balance.leg_offsets(jnp.array([0.2, 0.0]), cfg))
    per = off[:6]
    np.testing.assert_allclose(off[6:], per)
    assert per[gait.ANKLE_PITCH] == pytest.approx(0.02)
    assert per[gait.HIP_PITCH] == pytest.approx(0.02)
    assert per[gait.ANKLE_ROLL] == 0 and per[gait.HIP_ROLL] == 0
    off = np.asarray(balance.leg_offsets(jnp.array([0.0, 0.2]), cfg))
    assert off[gait.ANKLE_ROLL] == pytest.approx(-0.02)
    assert off[gait.HIP_ROLL] == pytest.approx(-0.02)
    params = balance.init(_key(), cfg).params
    act = np.asarray(balance.policy(params, jnp.zeros(2), cfg))
    assert act.shape == (16,) and np.all(act[:4] == 0)  # no arms in the outputs
    paper = balance.default_config()
    assert balance.policy(params, jnp.zeros(2), paper).shape == (4,)
    with pytest.raises(ConfigError, match="learner outputs"):
        balance.default_config().replace(outputs=("arms", "feet"))


@pytest.mark.parametrize("joint, k", [(gait.ANKLE_PITCH, 0), (gait.ANKLE_ROLL, 1)])
def test_a_positive_output_leans_the_robot_toward_positive_tilt(joint, k):
    """Measured in MuJoCo C: standing, the ankles offset by the reach of a
    positive output k for 0.3 s tilt the trunk toward positive tilt k (pitch
    forward, roll to the right): the sign the learning rule assumes."""
    env = humanoid.HumanoidEnv()
    r = env.robot
    m = env.make_mj_model(env.config, r)
    d = mujoco.MjData(m)
    cfg = balance.default_config().replace(outputs=("ankles",), leg_gain=0.1)
    out = np.zeros(2, np.float32)
    out[k] = 0.5
    offset = np.asarray(balance.leg_offsets(jnp.asarray(out), cfg), np.float64)
    tilts = []
    for sign in (1.0, -1.0):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = r.stand_qpos
        for _ in range(30):
            d.ctrl[:] = 0.0
            d.ctrl[r.leg_actuator] = r.stand_qpos[r.leg_qpos_adr] + sign * offset
            mujoco.mj_step(m, d, nstep=env.config.n_substeps)
        q = d.sensordata[r.quat_adr : r.quat_adr + 4]
        tilts.append(float(humanoid.quat_to_tilt(jnp.asarray(q))[k]))
    assert tilts[0] > 0.005 and tilts[1] < -0.005


# -- the command line ------------------------------------------------------------------


def test_balance_bad_feedback_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "b"
    code = cli.main(["balance", "--seconds", "1", "--robots", "1", "--no-video",
                     "--feedback", "roll:hip_roll:-1", "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and ">= 0" in err[0]
    assert not out.exists()
    code = cli.main(["balance", "--seconds", "1", "--robots", "1", "--no-video",
                     "--learner-outputs", "arms,wings", "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "learner outputs" in err[0]
    assert not out.exists()


def test_balance_help_documents_the_options(capsys):
    with pytest.raises(SystemExit):
        cli.main(["balance", "--help"])
    text = capsys.readouterr().out
    for flag in ("--feedback", "--learner-outputs", "--init-noise"):
        assert flag in text


def test_comparison_statistics_and_table():
    from cpgevo.analysis import balance_compare as bc

    def row(falls, last, dist, stretch, slope=0.4):
        return {
            "falls": falls, "last_fall_s": last, "seconds": 60.0,
            "last_stretch_distance_m": dist, "last_stretch_s": stretch,
            "steady_tilt_abs_mean": [0.1, 0.05],
            "poincare": {"pitch": {"slope": slope, "stable": abs(slope) < 1}},
        }  # fmt: skip

    rows = [row(3, 12.0, 3.0, 48.0), row(0, 0.0, 6.0, 60.0), row(9, 40.0, 1.0, 20.0)]
    s = bc.setting_stats(rows)
    assert (s["falls_min"], s["falls_max"], s["never_fell"]) == (0, 9, 1)
    # Stopped falling before 21 s and then walked >= 0.05 m/s: the first two.
    assert s["learned_and_walk"] == 2
    assert s["last_fall_median_s"] == 12.0 and s["poincare_stable"] == "3 of 3"
    text = bc.table({"gait": {"frozen": s}})
    assert "the paper (Section V.B)" in text and "| frozen | 4.0 (0-9) | 1 |" in text
