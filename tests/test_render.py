"""Tests of headless rendering (OSMesa) and video writing."""

import ctypes.util
import importlib.util

import numpy as np
import pytest

from cpgevo.body import render
from cpgevo.errors import ConfigError, CpgevoError
from cpgevo.model.robot import DEFAULT_PATH

ASSET = DEFAULT_PATH  # cpgevo/model/assets/humanoid.xml, package data

_SMALL = """
<mujoco>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom type="plane" size="3 3 0.1" rgba="0.3 0.5 0.3 1"/>
    <body name="torso" pos="0 0 0.5">
      <freejoint/>
      <geom type="capsule" fromto="0 0 -0.2 0 0 0.2" size="0.08" rgba="0.9 0.2 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
"""

_GL_MISSING = []
if ctypes.util.find_library("OSMesa") is None:
    _GL_MISSING.append("libOSMesa (apt-get install -y libosmesa6)")
if importlib.util.find_spec("OpenGL") is None:
    _GL_MISSING.append("PyOpenGL (pip install PyOpenGL)")
needs_gl = pytest.mark.skipif(
    bool(_GL_MISSING), reason="headless GL missing: " + ", ".join(_GL_MISSING)
)


def _model():
    import mujoco

    if ASSET.is_file():
        return mujoco.MjModel.from_xml_path(str(ASSET))
    return mujoco.MjModel.from_xml_string(_SMALL)


def _standing_qpos(model, n, dx=0.0):
    q = np.tile(model.qpos0, (n, 1))
    q[:, 0] += dx * np.arange(n)  # walk the root along x
    return q


@needs_gl
def test_frame_is_not_blank_and_tracks_the_robot():
    model = _model()
    frames = render.render_frames(
        model, _standing_qpos(model, 2, dx=2.0), width=160, height=120
    )
    assert frames.shape == (2, 120, 160, 3) and frames.dtype == np.uint8
    for f in frames:
        assert f.astype(float).std() > 10.0  # not blank
    # The tracking camera follows the root 2 m away: the centre of the image
    # (the robot) looks the same in both frames.
    c0, c1 = (f[40:80, 60:100].astype(float) for f in frames)
    assert np.abs(c0 - c1).mean() < 0.25 * np.abs(c0 - c0.mean()).mean() + 5.0


@needs_gl
def test_video_is_written_and_readable(tmp_path):
    import imageio.v3 as iio

    model = _model()
    out = render.render_rollout(
        model, _standing_qpos(model, 30, dx=0.01), tmp_path / "roll.mp4",
        dt=0.01, fps=50, width=160, height=120,
    )  # fmt: skip
    assert out.suffix == ".mp4" and out.stat().st_size > 0
    frames = iio.imread(out, plugin="pyav") if _has_pyav() else _read_ffmpeg(out)
    assert frames.shape[0] == 15  # every 2nd of 30 samples at 50 fps
    assert frames.shape[1:3] == (120, 160)
    assert frames.astype(float).std() > 10.0


@needs_gl
def test_gif_fallback_when_mp4_fails(tmp_path, monkeypatch):
    import imageio.v2
    import imageio.v3 as iio

    def broken(*args, **kwargs):
        raise RuntimeError("no ffmpeg")

    monkeypatch.setattr(imageio.v2, "get_writer", broken)
    model = _model()
    out = render.render_rollout(
        model, _standing_qpos(model, 4, dx=0.05), tmp_path / "roll.mp4",
        dt=0.01, fps=100, width=160, height=120,
    )  # fmt: skip
    assert out.name == "roll.gif" and not (tmp_path / "roll.mp4").exists()
    frames = iio.imread(out, index=None)
    assert frames.shape[0] == 4  # (identical frames would be merged by Pillow)


def test_write_video_gif_without_gl(tmp_path):
    import imageio.v3 as iio

    frames = np.random.default_rng(0).integers(0, 255, (5, 32, 48, 3), np.uint8)
    out = render.write_video(frames, tmp_path / "v.gif", fps=10)
    assert iio.imread(out, index=None).shape[0] == 5
    out = render.write_video(frames, tmp_path / "v.mp4", fps=10)
    assert out.suffix == ".mp4" and _read_ffmpeg(out).shape == (5, 32, 48, 3)


def test_bad_inputs():
    with pytest.raises(ConfigError):
        render.setup_gl("vulkan")


def test_missing_gl_library_is_one_clear_error(monkeypatch):
    real = render.importlib.import_module

    def fake(name, *args):
        if name == "mujoco.osmesa":
            raise ImportError("Unable to load OpenGL library: libOSMesa.so")
        return real(name, *args)

    monkeypatch.setattr(render.importlib, "import_module", fake)
    with pytest.raises(CpgevoError, match="libosmesa6"):
        render.setup_gl("osmesa")


@needs_gl
def test_bad_qpos_shape():
    model = _model()
    with pytest.raises(ConfigError):
        render.render_frames(model, np.zeros((3, model.nq + 1)), width=64, height=48)


def _has_pyav():
    return importlib.util.find_spec("av") is not None


def _read_ffmpeg(path):
    import warnings

    import imageio.v2 as imageio

    # The reader forks an ffmpeg subprocess, which JAX warns about.
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
        with imageio.get_reader(str(path), format="FFMPEG") as r:
            return np.stack([f for f in r.iter_data()])


@needs_gl
def test_cli_render(tmp_path, capsys):
    from cpgevo import cli

    model = _model()
    roll = tmp_path / "rollout.npz"
    np.savez(roll, qpos=_standing_qpos(model, 6, dx=0.01)[None], dt=0.01)
    model_arg = ["--model", str(ASSET)] if ASSET.is_file() else None
    if model_arg is None:
        xml = tmp_path / "small.xml"
        xml.write_text(_SMALL)
        model_arg = ["--model", str(xml)]
    argv = ["render", str(roll), *model_arg, "--width", "96", "--height", "64"]
    assert cli.main(argv) == 0
    assert (tmp_path / "rollout.mp4").stat().st_size > 0
    assert cli.main(["render", str(tmp_path / "missing.npz")]) == 2
    assert "not found" in capsys.readouterr().err


# Run first in a subprocess: PyOpenGL then finds no libOSMesa, as on a machine
# without libosmesa6 (nothing uninstalled). PyOpenGL does not fail at import:
# it leaves the OSMesa functions null, and the first call raises
# OpenGL.error.NullFunctionError (inside mujoco.Renderer).
_NO_OSMESA = """
import ctypes
_load = ctypes.CDLL.__init__
def _hide(self, name, *args, **kw):
    if name and "OSMesa" in str(name):
        raise OSError(f"{name}: cannot open shared object file: No such file")
    _load(self, name, *args, **kw)
ctypes.CDLL.__init__ = _hide
"""


def _run_without_osmesa(code: str, tmp_path, timeout=120):
    import os
    import subprocess
    import sys

    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    return subprocess.run(
        [sys.executable, "-c", _NO_OSMESA + code], cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_missing_osmesa_is_one_clear_error(tmp_path):
    proc = _run_without_osmesa(
        "import numpy as np\n"
        "from cpgevo.body import render\nfrom cpgevo.model import robot\n"
        "from cpgevo.errors import CpgevoError\n"
        "q = np.tile(robot.load_robot().mj_model.qpos0, (2, 1))\n"
        "try:\n"
        "    render.render_rollout(robot.DEFAULT_PATH, q, 'v.mp4', width=32,\n"
        "                          height=24)\n"
        "except CpgevoError as err:\n"
        "    print('ERROR', err)\n",
        tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    (line,) = proc.stdout.splitlines()
    assert line.startswith("ERROR ") and "NullFunctionError" in line
    assert "libosmesa6" in line and "MUJOCO_GL=egl" in line
    assert not (tmp_path / "v.mp4").exists()


@pytest.mark.slow
def test_balance_without_osmesa_skips_only_the_video(tmp_path):
    """`cpgevo balance` on a machine without libOSMesa: everything but the video,
    one line saying why, exit 0 (MJX compile, cached)."""
    import json

    out = tmp_path / "bal"
    argv = ["balance", "--paper", "--seconds", "0.5", "--robots", "1"]
    argv += ["--no-baseline", "--out", str(out)]
    proc = _run_without_osmesa(
        f"import sys\nfrom cpgevo import cli\nsys.exit(cli.main({argv!r}))\n",
        tmp_path,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    (line,) = [x for x in proc.stdout.splitlines() if x.startswith("video")]
    assert line.startswith("video: skipped") and "libosmesa6" in line
    summary = json.loads((out / "summary.json").read_text())
    assert summary["video"] is None and "libosmesa6" in summary["video_error"]
    for name in ("fig10_learn", "fig11a_poincare", "fig11b_cobweb"):
        assert (out / f"{name}.png").stat().st_size > 0
    assert (out / "rollout.npz").is_file() and not (out / "video.mp4").exists()
