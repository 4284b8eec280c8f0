"""Videos of rollouts: MuJoCo's offscreen renderer, headless, to MP4 or GIF.

A rollout is a ``qpos`` trajectory ``[T, nq]`` of a MuJoCo model (for the
humanoid: what ``cpgevo.body.humanoid`` records). Each frame sets ``qpos``, runs
``mj_forward`` and renders it with :class:`mujoco.Renderer` through a tracking
camera that follows the robot's root body.

Headless rendering. On Linux without a display MuJoCo renders through OSMesa
(software OpenGL): Debian's ``libosmesa6`` and PyOpenGL. MuJoCo picks its GL
backend from ``MUJOCO_GL`` when it is first imported, so :func:`setup_gl`
sets ``MUJOCO_GL`` (default ``osmesa``) and, if ``mujoco`` was already
imported with another backend, swaps the context class MuJoCo's renderer uses.
A missing or broken GL library raises one :class:`~cpgevo.errors.CpgevoError`
line saying what to install, wherever it shows: at import, when the context is
created (PyOpenGL leaves the functions of a library it cannot find null, so a
missing libOSMesa is an ``OpenGL.error.NullFunctionError`` inside
``mujoco.Renderer``) or at a frame.

Writing. MP4 (H.264) with imageio's ffmpeg plugin (``imageio-ffmpeg`` ships
its ffmpeg binary); if that fails the same frames go to a GIF beside it.
"""

from __future__ import annotations

import importlib
import os
import platform
import sys
import warnings
from pathlib import Path

import numpy as np

from cpgevo.errors import ConfigError, CpgevoError, InputFileError, MissingPathError

_BACKENDS = {"osmesa": "mujoco.osmesa", "egl": "mujoco.egl", "glfw": "mujoco.glfw"}
_INSTALL_HINT = {
    "osmesa": "libosmesa6 (Debian/Ubuntu: apt-get install -y libosmesa6) and "
    "PyOpenGL, or use MUJOCO_GL=egl on a machine with a GPU",
    "egl": "libegl1 (Debian/Ubuntu: apt-get install -y libegl1) and PyOpenGL, "
    "or use MUJOCO_GL=osmesa (software rendering)",
    "glfw": "pip install glfw, and a display",
}


def _gl_errors() -> tuple[type[BaseException], ...]:
    """What creating or using a GL context raises when the GL library is
    missing or broken: the loader's errors, MuJoCo's, and PyOpenGL's own
    (``OpenGL.error.Error``: ``NullFunctionError``, ``GLError``). Call after
    :func:`setup_gl`: importing PyOpenGL fixes its platform."""
    import mujoco

    errors = [RuntimeError, ImportError, OSError, AttributeError, mujoco.FatalError]
    try:
        from OpenGL.error import Error
    except ImportError:
        pass
    else:
        errors.append(Error)
    return tuple(errors)


def _gl_failure(what: str, err: BaseException) -> CpgevoError:
    backend = os.environ.get("MUJOCO_GL", "")
    # PyOpenGL's messages run on ("... Check bool(f) before calling."): the
    # first sentence says what is missing.
    reason = f"{type(err).__name__}: {str(err).split('. ')[0].strip()}"
    hint = _INSTALL_HINT.get(backend, "a GL library")
    return CpgevoError(f"{what} ({reason}); install {hint}")


def default_backend() -> str:
    """``MUJOCO_GL`` if set, else ``osmesa`` on Linux and ``glfw`` elsewhere."""
    env = os.environ.get("MUJOCO_GL", "").strip().lower()
    if env:
        return env
    return "osmesa" if platform.system() == "Linux" else "glfw"


def setup_gl(backend: str | None = None):
    """Select MuJoCo's OpenGL backend; returns the GL context class.

    Call before the first render. Safe to call after ``mujoco`` was imported:
    the context class MuJoCo's renderer looks up is replaced.

    Raises:
      ConfigError: an unknown backend name.
      CpgevoError: the backend's libraries are missing (one line, what to
        install).
    """
    backend = (backend or default_backend()).lower()
    if backend not in _BACKENDS:
        raise ConfigError(
            f"unknown GL backend {backend!r}; choose one of {sorted(_BACKENDS)}"
        )
    os.environ["MUJOCO_GL"] = backend
    if backend in ("osmesa", "egl"):
        # PyOpenGL reads this once, when OpenGL is first imported.
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    cls = _load_context_class(backend)
    # mujoco.Renderer reads gl_context.GLContext each time it is constructed.
    glc = importlib.import_module("mujoco.rendering.classic.gl_context")
    glc.GLContext = cls
    return cls


def _load_context_class(backend: str):
    try:
        module = importlib.import_module(_BACKENDS[backend])
        cls = module.GLContext
    except Exception as err:  # whatever the GL library raises (_gl_errors)
        missing = "PyOpenGL" if "OpenGL" in str(err) and "No module" in str(err) else ""
        what = "pip install PyOpenGL" if missing else _INSTALL_HINT[backend]
        raise CpgevoError(
            f"MuJoCo {backend} rendering unavailable ({err}); install {what}"
        ) from None
    return cls


def _load_model(model):
    import mujoco

    if isinstance(model, mujoco.MjModel):
        return model
    path = Path(model)
    if not path.is_file():
        raise ConfigError(f"model file not found: {path}")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:
        raise ConfigError(f"{path}: cannot compile model ({err})") from None


def _root_body(model) -> int:
    """The first body with a free joint (the robot's root), else body 1."""
    import mujoco

    for j in range(model.njnt):
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            return int(model.jnt_bodyid[j])
    return 1 if model.nbody > 1 else 0


def tracking_camera(
    model, body: int | str | None = None, distance: float = 1.2,
    azimuth: float = 120.0, elevation: float = -10.0,
):  # fmt: skip
    """An ``MjvCamera`` that tracks ``body`` (default: the root body).

    Args:
      model: the ``MjModel``.
      body: body id or name.
      distance: camera distance in m.
      azimuth, elevation: view angles in degrees (azimuth 90 looks along +y;
        the default 120 stands at the robot's right, slightly ahead, and
        looks back-left at it).
    """
    import mujoco

    if body is None:
        body_id = _root_body(model)
    elif isinstance(body, str):
        body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if body_id < 0:
            raise ConfigError(f"no body named {body!r} in the model")
    else:
        body_id = int(body)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = body_id
    cam.distance = distance
    cam.azimuth = azimuth
    cam.elevation = elevation
    return cam


class _FrameSource:
    """Renders qpos frames; owns one renderer, closed by :meth:`close`."""

    def __init__(self, model, width, height, camera, backend):
        import mujoco

        setup_gl(backend)
        self.model = _load_model(model)
        # The offscreen buffer must hold the frame.
        glob = self.model.vis.global_
        glob.offwidth = max(int(glob.offwidth), int(width))
        glob.offheight = max(int(glob.offheight), int(height))
        self.data = mujoco.MjData(self.model)
        self.camera = tracking_camera(self.model) if camera is None else camera
        self._gl_errors = _gl_errors()
        try:
            self.renderer = mujoco.Renderer(self.model, height=height, width=width)
        except self._gl_errors as err:
            raise _gl_failure("cannot create a MuJoCo GL context", err) from None

    def frame(self, qpos) -> np.ndarray:
        import mujoco

        self.data.qpos[:] = qpos
        mujoco.mj_forward(self.model, self.data)
        try:
            self.renderer.update_scene(self.data, camera=self.camera)
            return self.renderer.render()
        except self._gl_errors as err:
            # A CpgevoError, so the MP4 writer's fallback to GIF leaves it alone.
            raise _gl_failure("MuJoCo rendering failed", err) from None

    def close(self):
        try:
            self.renderer.close()
        except self._gl_errors:
            pass  # a context that failed to render: the error above says why


def _check_qpos(model, qpos) -> np.ndarray:
    qpos = np.asarray(qpos, dtype=float)
    if qpos.ndim == 1:
        qpos = qpos[None]
    if qpos.ndim != 2 or qpos.shape[1] != model.nq or qpos.shape[0] == 0:
        raise ConfigError(f"qpos must have shape [T, {model.nq}], got {np.shape(qpos)}")
    if not np.all(np.isfinite(qpos)):
        raise ConfigError("qpos contains non-finite values")
    return qpos


def render_frames(
    model, qpos, width: int = 320, height: int = 240, camera=None,
    backend: str | None = None,
) -> np.ndarray:  # fmt: skip
    """Render every row of ``qpos`` [T, nq]; returns uint8 frames [T, H, W, 3].

    ``camera``: an ``MjvCamera``, a camera name or id of the model, or None
    for :func:`tracking_camera` on the root body. For long rollouts use
    :func:`render_rollout`, which streams frames to the file.
    """
    src = _FrameSource(model, width, height, camera, backend)
    try:
        qpos = _check_qpos(src.model, qpos)
        return np.stack([src.frame(q) for q in qpos])
    finally:
        src.close()


def render_rollout(
    model, qpos, path, dt: float = 0.01, fps: int = 30, width: int = 640,
    height: int = 480, camera=None, backend: str | None = None,
) -> Path:  # fmt: skip
    """Write a video of a ``qpos`` trajectory [T, nq] sampled every ``dt`` s.

    Frames are taken every ``round(1 / (fps dt))`` samples so the video plays
    in real time. Writes MP4 (``path`` should end in ``.mp4``); if the MP4
    writer fails, a GIF with the same name and suffix ``.gif``.

    Returns:
      The path written.
    """
    if not (dt > 0 and fps > 0):
        raise ConfigError(f"dt and fps must be > 0, got dt={dt}, fps={fps}")
    path = Path(path)
    stride = max(1, int(round(1.0 / (fps * dt))))
    fps_out = 1.0 / (stride * dt)
    src = _FrameSource(model, width, height, camera, backend)
    try:
        qpos = _check_qpos(src.model, qpos)[::stride]
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise CpgevoError(f"cannot write video {path}: {err.strerror}") from None
        if path.suffix.lower() != ".gif":
            try:
                return _write(path, (src.frame(q) for q in qpos), fps_out, "mp4")
            except (OSError, RuntimeError, ValueError, ImportError) as err:
                print(
                    f"cpgevo: MP4 writing failed ({err}); writing a GIF",
                    file=sys.stderr,
                )
                path.unlink(missing_ok=True)
                path = path.with_suffix(".gif")
        return _write(path, (src.frame(q) for q in qpos), fps_out, "gif")
    finally:
        src.close()


def write_video(frames, path, fps: float = 30.0) -> Path:
    """Write uint8 frames [T, H, W, 3] (an array or list) to ``path``.

    MP4 unless ``path`` ends in ``.gif``; a GIF if the MP4 writer fails.
    Returns the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() != ".gif":
        try:
            return _write(path, iter(frames), fps, "mp4")
        except (OSError, RuntimeError, ValueError, ImportError) as err:
            print(f"cpgevo: MP4 writing failed ({err}); writing a GIF", file=sys.stderr)
            path.unlink(missing_ok=True)
            path = path.with_suffix(".gif")
    return _write(path, iter(frames), fps, "gif")


def _write(path: Path, frames, fps: float, kind: str) -> Path:
    if kind == "gif":
        return _write_gif(path, frames, fps)
    import imageio.v2 as imageio

    # macro_block_size=1: no silent resize (H.264 needs even sizes: _even).
    # The writer starts ffmpeg as a subprocess (at the first frame); JAX warns
    # about any fork, but a fork that execs at once is safe.
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
        )
        writer = imageio.get_writer(
            str(path), format="FFMPEG", mode="I", fps=fps, codec="libx264",
            macro_block_size=1, pixelformat="yuv420p",
        )  # fmt: skip
        try:
            for f in frames:
                writer.append_data(_even(f))
        finally:
            writer.close()
    return path


def _write_gif(path: Path, frames, fps: float) -> Path:
    import imageio.v3 as iio

    # GIF frames are kept in memory until the file is closed: halve them.
    with iio.imopen(str(path), "w", plugin="pillow") as f:
        for frame in frames:
            f.write(
                np.asarray(frame)[::2, ::2], is_batch=False,
                duration=1000.0 / fps, loop=0,
            )  # fmt: skip
    return path


def _even(frame) -> np.ndarray:
    frame = np.asarray(frame)
    h, w = frame.shape[0] // 2 * 2, frame.shape[1] // 2 * 2
    return frame[:h, :w]


def load_rollout(path, robot: int = 0) -> tuple[np.ndarray, float]:
    """``(qpos[T, nq], dt)`` of a rollout saved by ``cpgevo balance`` (an .npz
    with ``qpos`` ``[T, nq]`` or ``[robots, T, nq]`` and ``dt``); ``robot``
    picks one robot of a batch. A missing or unreadable file, or a robot
    index out of range, is a one-line ``CpgevoError``."""
    path = Path(path)
    if not path.is_file():
        raise MissingPathError(f"rollout file not found: {path}")
    try:
        with np.load(path) as data:
            qpos, dt = np.asarray(data["qpos"]), float(data["dt"])
    except (OSError, ValueError, KeyError) as err:
        raise InputFileError(
            f"{path}: not a rollout .npz with qpos and dt ({err})"
        ) from None
    if qpos.ndim == 3:
        if not 0 <= robot < qpos.shape[0]:
            raise ConfigError(f"--robot must be in [0, {qpos.shape[0]}), got {robot}")
        qpos = qpos[robot]
    return qpos, dt
