"""Joint maps: another MJCF biped read as the canonical robot (issue 22).

The test robot ``fixtures/robots/kid.xml`` is cpgevo's humanoid written the way
public models are (own joint names, mirrored and flipped axes, hinges off
their bodies' origins, mesh feet, welded extras, a bent-knee keyframe, no
floor, no IMU); ``kid.joints.toml`` maps it.
"""

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from cpgevo.cpg.gait import LEG_JOINT_NAMES
from cpgevo.errors import InputFileError, MissingPathError
from cpgevo.model import jointmap, robot

ROBOTS = Path(__file__).parent / "fixtures" / "robots"
KID = ROBOTS / "kid.xml"
KID_MAP = ROBOTS / "kid.joints.toml"


@pytest.fixture(scope="module")
def kid():
    return robot.load_robot(KID)


@pytest.fixture(scope="module")
def default():
    return robot.load_robot()


def test_the_default_robot_reads_through_its_identity_map(default):
    jm = default.joint_map
    assert jm.path == robot.DEFAULT_PATH.with_name("humanoid.joints.toml")
    assert jm.identity
    # Its model is the XML compiled as it always was: nothing rewritten.
    plain = mujoco.MjModel.from_xml_path(str(robot.DEFAULT_PATH))
    for field in ("body_pos", "jnt_axis", "jnt_range", "geom_size", "key_qpos"):
        assert np.array_equal(getattr(default.mj_model, field), getattr(plain, field))


def test_the_map_beside_the_model_is_found(kid):
    assert kid.joint_map.path == KID_MAP
    assert "joint map" in kid.label


def test_mapped_model_has_the_default_robots_legs(kid, default):
    """The rewrite is physical: offsets, axes, soles, masses and ranges of
    the canonical legs are the default robot's (kid.xml is the same body)."""
    for field in ("leg_offsets", "leg_axes", "sole_offset", "foot_half_size",
                  "link_mass", "link_com", "leg_range", "arm_range"):  # fmt: skip
        np.testing.assert_allclose(
            getattr(kid, field), getattr(default, field), atol=1e-12, err_msg=field
        )
    assert kid.standing_height == pytest.approx(default.standing_height, abs=1e-12)
    assert kid.total_mass == pytest.approx(default.total_mass, abs=1e-12)
    m = kid.mj_model
    assert m.nu == 16  # the welded elbows' and head's servos are gone
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "l_el") < 0
    # Only the added soles and the floor collide; the mesh feet are visuals.
    colliding = {m.geom(g).name for g in range(m.ngeom)
                 if m.geom_contype[g] or m.geom_conaffinity[g]}  # fmt: skip
    assert colliding == {"l_sole", "r_sole", "floor"}


def _sole_positions(r, q_legs: np.ndarray) -> np.ndarray:
    """World positions of the two soles' centres with the canonical leg
    angles ``q_legs[12]``, the trunk at the origin."""
    m = r.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = 0
    d.qpos[3] = 1
    d.qpos[r.leg_qpos_adr] = q_legs
    mujoco.mj_kinematics(m, d)
    return d.geom_xpos[r.foot_geoms].copy()


def test_mirrored_axes_walk_the_same_joint_angles(kid, default):
    """Forward kinematics agree: the same canonical angles put both robots'
    soles at the same places, though kid.xml turns most joints the other
    way in its own coordinates."""
    rng = np.random.default_rng(3)
    lo, hi = default.leg_range[:, 0], default.leg_range[:, 1]
    for _ in range(20):
        q = rng.uniform(np.maximum(lo, -1.0), np.minimum(hi, 1.0))
        np.testing.assert_allclose(
            _sole_positions(kid, q), _sole_positions(default, q), atol=1e-12
        )
    # A positive hip roll (about +x) swings the left foot out to the left.
    q = np.zeros(12)
    q[LEG_JOINT_NAMES.index("l_hip_roll")] = 0.3
    assert (
        _sole_positions(kid, q)[0, 1] > _sole_positions(kid, np.zeros(12))[0, 1] + 0.05
    )


def test_standing_keyframe_is_the_maps(kid):
    """kid.xml stands on bent knees ('init'): the canonical 'stand' keyframe
    holds it in canonical signs, the soles on the floor."""
    q = kid.stand_qpos[kid.leg_qpos_adr]
    knee = LEG_JOINT_NAMES.index("l_knee")
    assert q[knee] == pytest.approx(-0.4)  # bent, in the convention's sign
    assert q[knee - 1] == pytest.approx(0.2) and q[knee + 1] == pytest.approx(0.2)
    soles = jointmap._soles_z(kid.mj_model, kid.stand_qpos, kid.foot_geoms)
    assert np.all(np.abs(soles) < 1e-5)


def _write_map(tmp_path, text: str) -> Path:
    """kid.xml and its mesh copied beside a map made of ``text``."""
    for name in ("kid.xml", "box.obj"):
        shutil.copy(ROBOTS / name, tmp_path / name)
    path = tmp_path / "kid.joints.toml"
    path.write_text(text)
    return path


def _kid_map(**replace) -> str:
    text = KID_MAP.read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return text


def test_a_wrong_sign_is_caught(tmp_path):
    """A flipped sign shows in the axis against the convention's: caught with
    the right sign named (docs/robots.md: every axis must lie along the
    world's, so a sign is never ambiguous)."""
    path = _write_map(tmp_path, _kid_map(**{"r_hip_roll = -1\n": ""}))
    with pytest.raises(InputFileError, match=r"r_hip_roll = 1.*its sign is -1"):
        robot.load_robot(tmp_path / "kid.xml", path)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[joints\n", "not valid TOML"),
        ("[legs]\nx = 1\n", r"unknown section \[legs\]"),
        ("[joints]\nl_toe = 'x'\n", "not a canonical joint"),
        ("[signs]\nl_knee = 2\n", "must be 1 or -1"),
        ("[signs]\nl_knee = true\n", "must be 1 or -1"),
        ("[joints]\nl_knee = 'l_hip_pitch'\n", "two canonical joints to one"),
        ("[stand]\nkeyframe = 'init'\nangles = {}\n", r"\[stand\] takes"),
        ("[imu]\nsite = 'a'\nbody = 'b'\n", r"\[imu\] takes"),
        (
            "[feet]\nsole_half_size = [0.1, 0.1]\nsole_pos = [[0,0,0],[0,0,0]]\n",
            "list of 3 finite numbers",
        ),
        ("[feet]\ncollisions = 'all'\n", "collisions must be one of"),
    ],
)
def test_malformed_maps_are_one_line(tmp_path, text, message):
    path = tmp_path / "bad.joints.toml"
    path.write_text(text)
    with pytest.raises(InputFileError, match=message) as err:
        jointmap.read(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


@pytest.mark.parametrize(
    "old, new, message",
    [
        (
            'l_ankle_pitch = "l_ank_pitch"',
            'l_ankle_pitch = "l_ankle"',
            "no joint 'l_ankle'",
        ),
        (
            '"head_pan", "head_tilt"]',
            '"head_pan"]',
            "'head_tilt' is neither mapped nor fixed",
        ),
        ('keyframe = "init"', 'keyframe = "home"', "no keyframe 'home'"),
        ('body = "body_link"', 'body = "torso"', "no body 'torso'"),
        (
            "sole_pos = [[0.024, 0.013, -0.0265]",
            "sole_pos = [[0.024, 0.013, -0.0165]",
            "soles are .* above the floor",
        ),
    ],
)
def test_maps_that_do_not_fit_the_model_are_one_line(tmp_path, old, new, message):
    path = _write_map(tmp_path, _kid_map(**{old: new}))
    with pytest.raises(InputFileError, match=message) as err:
        robot.load_robot(tmp_path / "kid.xml", path)
    assert "\n" not in str(err.value)


def test_model_collisions_keep_the_models_contacts(tmp_path):
    path = _write_map(
        tmp_path, _kid_map(**{'collisions = "feet"': 'collisions = "model"'})
    )
    m = robot.load_robot(tmp_path / "kid.xml", path).mj_model
    colliding = {m.geom(g).name for g in range(m.ngeom)
                 if m.geom_contype[g] or m.geom_conaffinity[g]}  # fmt: skip
    assert colliding == {"l_sole", "r_sole", "floor", "l_foot_mesh", "r_foot_mesh"}


def test_a_missing_map_is_named(tmp_path):
    with pytest.raises(MissingPathError, match="joint map not found"):
        robot.load_robot(KID, tmp_path / "none.toml")


def test_the_cli_refuses_a_bad_map_before_writing(tmp_path):
    bad = _write_map(tmp_path, _kid_map(**{"r_hip_roll = -1\n": ""}))
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "cpgevo.cli", "evolve", "--preset", "quick",
         "--generations", "1", "--model", str(tmp_path / "kid.xml"),
         "--joint-map", str(bad), "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "its sign is -1" in lines[0]
    assert not out.exists()


def test_a_run_records_its_robot(tmp_path):
    """--model lands in config.json (absolute) and best.json names the robot:
    a tiny planar run on kid.xml."""
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "cpgevo.cli", "evolve", "--preset", "quick",
         "--generations", "2", "--population", "8", "--model", str(KID),
         "--out", str(out), "--no-progress"],
        capture_output=True, text=True, timeout=600,
        cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["fitness"]["model"] == str(KID.resolve())
    best = json.loads((out / "best.json").read_text())
    assert best["robot"] == {"model": str(KID.resolve()), "joint_map": ""}


def test_a_tiny_3d_evolution_on_the_mapped_robot(tmp_path):
    """The 3-D stage on kid.xml (MuJoCo C, tiny): it runs, walks the mapped
    model (its run's walk_check in C) and names the robot in best.json."""
    from cpgevo.evolve import config, evolution

    cfg = config.from_dict({
        "preset": "quick3d",
        "evolution": {"population": 4, "generations": 2, "children": 2, "seed": 1},
        "run": {"chunk": 1, "checkpoint_every": 2, "log_every": 1, "figures": False},
        "fitness": {"warmup_steps": 10, "model": str(KID)},
        "physics": {"seconds": 0.3, "starts": 2, "impl": "c"},
    })  # fmt: skip
    out = tmp_path / "run3d"
    result = evolution.evolve(cfg, out, progress=False, log=lambda s: None)
    assert result.status == "finished"
    best = json.loads((out / "best.json").read_text())
    assert best["robot"]["model"] == str(KID)
    check = json.loads((out / "walk_check.json").read_text())
    assert check["standing"]["seconds"] > 0


def test_connections_sources_walk_the_given_robot():
    from cpgevo.analysis import connections_run

    genes = Path(__file__).parent / "fixtures" / "walking_genome.json"
    robot_cfg = {"model": str(KID), "joint_map": ""}
    sources = connections_run.collect_sources((), [genes], True, robot=robot_cfg)
    assert [s.config.model for s in sources] == [str(KID), str(KID)]
    assert sources[0].config.robot.joint_map.path == KID_MAP


# -- the model's own physics options (issue 22) ----------------------------------


def _kid_with_options(tmp_path, option: str) -> Path:
    """kid.xml (and its map and mesh) with its <option> line replaced."""
    _write_map(tmp_path, KID_MAP.read_text())
    xml = (tmp_path / "kid.xml").read_text()
    old = xml[xml.index("<option") : xml.index(">", xml.index("<option")) + 1]
    (tmp_path / "kid.xml").write_text(xml.replace(old, option))
    return tmp_path / "kid.xml"


def test_the_models_own_physics_options_are_used(tmp_path):
    """A model's timestep and iterations are its own unless the run sets
    them; the solver, Jacobian and integrator are the project's (MJX's
    LAPACK-free path), and config.json's record says which is which."""
    from cpgevo.body import fitness3d, walk3d
    from cpgevo.measure import terms

    path = _kid_with_options(
        tmp_path, '<option timestep="0.002" iterations="20" ls_iterations="6" '
        'solver="Newton" integrator="RK4">'
    )
    fc = terms.FitnessConfig(model=str(path))
    cfg = fitness3d.env_config(fc)
    e = walk3d.env(cfg)
    assert e.config.n_substeps == 5 and cfg.n_substeps == 5
    opt = e.mj_model.opt
    assert (opt.timestep, opt.iterations, opt.ls_iterations) == (0.002, 20, 6)
    assert opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    rec = cfg.options_record()
    assert rec["timestep"] == {"value": 0.002, "from": "model"}
    assert rec["solver"] == {"value": "cg", "from": "project", "model_value": "newton"}
    assert rec["integrator"]["model_value"] == "rk4"
    run = fitness3d.env_config(dataclasses.replace(fc, timestep=0.005, iterations=8))
    assert walk3d.env(run).mj_model.opt.timestep == 0.005
    assert run.options_record()["iterations"] == {"value": 8, "from": "run"}
    assert run.options_record()["ls_iterations"] == {"value": 6, "from": "model"}


def test_a_model_timestep_that_does_not_fit_is_one_line(tmp_path):
    """A model stepping 3 ms (not a divisor of the 0.01 s cycle) is refused
    before a 3-D run writes anything, and runs with [fitness] timestep set."""
    path = _kid_with_options(tmp_path, '<option timestep="0.003">')
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "cpgevo.cli", "evolve", "--preset", "quick3d",
           "--generations", "1", "--model", str(path), "--out", str(out),
           "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "the model's own <option timestep>" in lines[0]
    assert "0.003" in lines[0] and "[fitness] timestep" in lines[0]
    assert not out.exists()
    from cpgevo.evolve import config

    cfg = config.from_dict({"preset": "quick3d",
                            "fitness": {"model": str(path), "timestep": 0.005}})
    assert cfg.fitness.timestep == 0.005
