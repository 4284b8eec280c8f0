"""``cpgevo check`` (cpgevo.body.check, beyond the paper): a 3-D run's best
against disturbances it never saw, on a tiny run folder (the walking 3-D
fixture as a run's best.json), ``--quick`` and short walks; its video of the
pushes (``push.mp4``) short and small."""

import ctypes.util
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from cpgevo import cli
from cpgevo.body import check
from cpgevo.errors import CpgevoError
from cpgevo.evolve import artifacts, config, runfolder

FIXTURE = Path(__file__).parent / "fixtures" / "walking_genome_3d.json"
needs_gl = pytest.mark.skipif(
    ctypes.util.find_library("OSMesa") is None
    or importlib.util.find_spec("OpenGL") is None,
    reason="headless GL missing (libOSMesa, PyOpenGL)",
)
TINY_VIDEO = {"seconds": 1.0, "size": (64, 48), "fps": 10}


def _run_folder(path: Path, preset: str = "quick3d", best: bool = True) -> Path:
    cfg = config.from_dict({"preset": preset})
    path.mkdir(parents=True)
    runfolder.write_json(path / "config.json", runfolder.config_record("run", cfg))
    if best:
        genes = json.loads(FIXTURE.read_text())["genes"]
        runfolder.write_json(path / "best.json", {"genes": genes})
    return path


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    run = _run_folder(tmp_path_factory.mktemp("check") / "run")
    argv = ["check", str(run), "--quick", "--seconds", "1.5", "--starts", "4"]
    code = cli.main([*argv, "--no-video"])
    return run, code


def test_check_writes_its_files(checked, capsys):
    run, code = checked
    assert code == 0
    for f in check.FILES:
        assert (run / f).is_file()
    # --no-video: no video tried
    assert not list(run.glob("push.*"))
    c = json.loads((run / "check.json").read_text())
    assert not {"video", "video_error", "video_walk"} & set(c)
    assert {"starts", "pushes", "variations", "slopes", "straight", "wall_s",
            "gait_period_s", "seed"} <= set(c)  # fmt: skip
    assert [s["joint_noise_rad"] for s in c["starts"]] == list(check.NOISES)
    assert all(s["walks"] == 4 for s in c["starts"])
    for name in check.DIRECTIONS:
        rows = c["pushes"][name]
        assert [r["impulse_Ns"] for r in rows] == [1.0, 3.0]
        assert all(sum(r["stay_up_by_phase"]) == r["stay_up"] for r in rows)
    # A harder push never keeps more walks up (the same starts and phases).
    for name in check.DIRECTIONS:
        weak, strong = c["pushes"][name]
        assert strong["stay_up"] <= weak["stay_up"] or weak["stay_up"] == 4
    st = c["straight"]
    assert {"forward_speed", "lateral_drift_m", "lateral_drift_pct",
            "heading_change_deg"} <= set(st)  # fmt: skip
    assert st["forward_speed"] > 0  # the fixture walks forward
    assert 0.2 < c["gait_period_s"] < 2.0
    md = (run / "check.md").read_text()
    assert "push left 3 N*s" in md and "heading change" in md


def test_check_is_its_seeds(checked, tmp_path):
    """The same seed gives the same check; the run folder does not enter."""
    run, _ = checked
    c = json.loads((run / "check.json").read_text())
    genes = json.loads(FIXTURE.read_text())["genes"]
    again = check.run_check(genes, seconds=1.5, starts=4, quick=True)
    assert again["starts"] == c["starts"] and again["slopes"] == c["slopes"]
    assert check.group_seed(0, "disturbed") != check.group_seed(1, "disturbed")


def test_gait_period_of_the_fixture():
    genes = np.asarray(json.loads(FIXTURE.read_text())["genes"], np.float32)
    from cpgevo.body import fitness3d
    from cpgevo.measure import terms

    p = check.gait_period(genes, fitness3d.env_config(terms.default_config()), 10.0)
    assert 0.2 < p < 2.0  # the fixture steps fast: 0.34 s


@pytest.mark.parametrize(
    "setup, args, message",
    [
        (None, [], "run folder not found"),
        ("planar", [], "is a planar run"),
        ("no best", [], "has no best.json"),
        ("3d", ["--starts", "0"], "--starts must be"),
        ("3d", ["--seconds", "-1"], "--seconds must be"),
    ],
)
def test_check_bad_input_is_one_line(tmp_path, capsys, setup, args, message):
    run = tmp_path / "run"
    if setup == "planar":
        _run_folder(run, preset="quick")
    elif setup == "no best":
        _run_folder(run, best=False)
    elif setup == "3d":
        _run_folder(run)
    before = sorted(p.name for p in run.iterdir()) if run.exists() else None
    assert cli.main(["check", str(run), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cpgevo: error:") and message in err[0]
    after = sorted(p.name for p in run.iterdir()) if run.exists() else None
    assert before == after  # nothing written


def _genes():
    return np.asarray(json.loads(FIXTURE.read_text())["genes"], np.float32)


def test_push_walk_is_the_reports_physics():
    """Stepped a cycle at a time, one push walks CPhysics.rollout's walk bit for
    bit; the second push changes nothing before it starts; +y is the left."""
    from cpgevo.body import fitness3d, humanoid, walk3d
    from cpgevo.measure import terms

    genes = _genes()
    first, second = check.video_pushes(1.0)
    assert (first.push_start, second.push_start) == (0.5, 0.75)
    assert first.push_angle == check.DIRECTIONS["left"] and first.push == 1.5
    one = check.push_walk(genes, seconds=1.0, pushes=(first,))["qpos"]
    two = check.push_walk(genes, seconds=1.0)["qpos"]
    none = check.push_walk(genes, seconds=1.0, pushes=())["qpos"]
    cfg = fitness3d.env_config(terms.default_config())
    e, cphys = walk3d.env(cfg), walk3d.c_physics(cfg)
    ctrl = np.zeros((1, 100, cphys.model.nu))
    ctrl[0, :, e.robot.leg_actuator] = walk3d.servo_targets(e, genes[None], 100)[0].T
    qpos0, qvel0 = humanoid.starts(e.robot, 1)
    ref = cphys.rollout(qpos0, qvel0, ctrl, first)[0][0]
    np.testing.assert_array_equal(one, ref)
    np.testing.assert_array_equal(two[:75], one[:75])
    assert np.abs(two[80:] - one[80:]).max() > 1e-3
    assert one[60, 1] - none[60, 1] > 0.005  # pushed to the robot's left (+y)


def test_push_walk_closed_loop_follows_the_reports():
    """With feedback the video's walk (its oscillator jitted per cycle) keeps
    to the report's closed loop (one scan) within float32 rounding."""
    from cpgevo.body import feedback, fitness3d, walk3d
    from cpgevo.measure import terms

    fb = feedback.parse("roll:hip_roll:1,contact:hip_pitch:0.5")
    walk = check.push_walk(_genes(), fb=fb, seconds=0.5, pushes=())
    obs = []
    cfg = fitness3d.env_config(terms.default_config())
    walk3d.c_first_fall(_genes()[None], 0.5, cfg, fb=fb, obs_out=obs)
    assert walk["qpos"].shape[0] == 50 and walk["fell_s"] is None
    np.testing.assert_allclose(walk["qpos"][:, :3], obs[0][0][:, :3], atol=1e-5)


@needs_gl
def test_check_writes_the_push_video(tmp_path):
    import warnings

    import imageio.v2 as imageio

    run = _run_folder(tmp_path / "run")
    c, paths = artifacts.check_run(
        run, log=lambda *_: None, quick=True, seconds=1.5, starts=1,
        video_options=TINY_VIDEO,
    )  # fmt: skip
    assert c["video"] == check.VIDEO_FILE
    # The reader forks an ffmpeg subprocess, which JAX warns about.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
        with imageio.get_reader(str(run / check.VIDEO_FILE), format="FFMPEG") as r:
            frames = np.stack(list(r.iter_data()))
    assert frames.shape == (10, 48, 64, 3)  # 1 s at 10 fps
    assert frames.astype(float).std() > 10.0  # not blank
    saved = json.loads((run / "check.json").read_text())
    assert saved["video"] == check.VIDEO_FILE and "video_error" not in saved
    walk = saved["video_walk"]
    assert [p["direction"] for p in walk["pushes"]] == ["left", "right"]
    assert walk["seconds"] == pytest.approx(1.0)
    assert "video:" in check.describe_video(c, run)


def test_check_without_gl_writes_the_report(tmp_path, monkeypatch, capsys):
    """No OpenGL: the report, check.json's video_error, one printed line,
    exit 0."""
    from cpgevo.body import render

    def no_gl(backend=None):
        raise CpgevoError(
            "MuJoCo osmesa rendering unavailable (no libOSMesa); install libosmesa6"
        )

    monkeypatch.setattr(render, "setup_gl", no_gl)
    run = _run_folder(tmp_path / "run")
    argv = ["check", str(run), "--quick", "--seconds", "1.5", "--starts", "1"]
    assert cli.main(argv) == 0
    for f in check.FILES:
        assert (run / f).stat().st_size > 0
    assert not list(run.glob("push.*"))
    c = json.loads((run / "check.json").read_text())
    assert "video" not in c and "libosmesa6" in c["video_error"]
    assert "\n" not in c["video_error"] and "straight" in c
    lines = [x for x in capsys.readouterr().out.splitlines() if "video" in x]
    assert len(lines) == 1 and lines[0].startswith("video: skipped")
