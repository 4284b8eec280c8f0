"""The Section V.B experiment: the evolved gait in 3-D, with and without the arm
learner (what ``cpgevo balance`` and ``experiments/balance_3d.py`` run).

The oscillator (genes: the paper's Table IV by default) drives the legs of the
MJX humanoid (``cpgevo.body.humanoid``); the arm-balance network of Eqs. (15)-(20)
(``cpgevo.analysis.balance``) reads the trunk IMU's tilt every 0.01 s, learns online
(eta = 0.01) and moves the shoulders. Robots fall, are counted and put back
standing; the learner keeps its weights across falls. The learner step and the
physics step run in one jitted ``lax.scan``, vmapped over robots; learners and
frozen baselines (the same initial network with eta = 0, arms within about
0.1 rad of 0) run in the same batch.

Reported per condition (docs/balance.md): falls over time, the time of the last
fall (the paper's "learning time": 21 s), the steady tilt while walking (the
paper: 0.138 rad), distance walked, and the return-map fixed point of the pitch
tilt (Fig. 11, ``cpgevo.measure.stability``). :func:`run_balance` writes into
``out_dir``::

    summary.json                 config, genes source, per-robot metrics
    fig10_learn.png, fig10_frozen.png     Fig. 10 (robot 0 of each condition)
    fig11a_poincare.png, fig11b_cobweb.png  Fig. 11 (robot 0, learner)
    rollout.npz                  qpos [B, T, nq], dt, learning rates
    video.mp4                    robot 0 with the learner (GIF if MP4 fails)

``summary.json`` is written before the video is attempted and again after it;
a machine without OpenGL (no libOSMesa) gets everything but the video, and the
summary says why (``video_error``); ``cpgevo render rollout.npz`` can make the
video later elsewhere.

No physics is altered for the experiment: a free-floating robot, no external
forces, the thresholds of ``HumanoidConfig`` for every run. If the gait falls
anyway, the numbers say so.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.analysis import balance
from cpgevo.body import feedback, humanoid
from cpgevo.cpg import genome, oscillator
from cpgevo.cpg.oscillator import CONTROL_PERIOD_S
from cpgevo.errors import ConfigError, CpgevoError, MissingPathError
from cpgevo.evolve import sharding
from cpgevo.measure import stability
from cpgevo.model.robot import load_robot

DT = CONTROL_PERIOD_S
CHUNK_S = 5.0  # one compiled scan of this length, run back to back
SETTLE_S = 1.0  # after a reset, samples this young are left out of the section
L_HIP_PITCH = 2  # index of l_hip_pitch in the 12 leg joints (docs/conventions.md)


def load_genes(genes=None, run_dir=None) -> tuple[np.ndarray, str]:
    """The genome to walk with and a label for it.

    Args:
      genes: None or ``"paper"`` (Table IV), a path to a JSON genes file (a
        list or ``{"genes": [...]}``), or an array of 53 numbers.
      run_dir: a ``cpgevo evolve`` run folder; its ``best.json``.
    """
    arr, source, _ = load_gait(genes, run_dir)
    return arr, source


def load_gait(genes=None, run_dir=None) -> tuple[np.ndarray, str, str | None]:
    """:func:`load_genes` and the feedback spec a ``best.json`` carries (its
    evolved gains set, ``genome.load_gait``), or None."""
    if run_dir is not None:
        from cpgevo.evolve import runfolder  # the run folder's one reader

        path = runfolder.best_file(run_dir)
        if path is None:
            raise MissingPathError(f"no best.json in run folder {run_dir}")
        arr, spec = genome.load_gait(path)
        return arr, str(path), spec
    if genes is None or (isinstance(genes, str) and genes == "paper"):
        return np.asarray(genome.paper_genome(), np.float32), "paper Table IV", None
    if isinstance(genes, str | os.PathLike):
        arr, spec = genome.load_gait(genes)
        return arr, str(genes), spec
    arr = np.asarray(genes, np.float32)
    if arr.shape != (genome.N_GENES,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"genes must be {genome.N_GENES} finite numbers")
    return arr, "array", None


def simulate(
    genes: np.ndarray,
    seconds: float,
    learning_rates,
    seed: int = 0,
    env_config: humanoid.HumanoidConfig | None = None,
    balance_config: balance.BalanceConfig | None = None,
    progress: bool = False,
    n_networks: int | None = None,
    devices: int | None = None,
) -> dict:
    """Walk B robots, one per learning rate, for ``seconds``; numpy traces.

    The robot axis is split over ``devices`` devices (0/None: all; B padded to
    a multiple by repeating the last robot, whose copies are dropped).

    Robot b starts from initial network (and reset key) ``b % n_networks``
    (``None``: all different), so a learner and its frozen twin share them.

    The run is cut into chunks of ``CHUNK_S`` (one compiled, vmapped scan) so
    long runs keep memory flat; ``seconds`` is rounded up to whole chunks
    when it is longer than one.

    Returns:
      dict of numpy arrays: ``tilt`` [B, T, 2], ``gyro`` [B, T, 3],
      ``torso_pos`` [B, T, 3], ``fell`` [B, T], ``qpos`` [B, T, nq],
      ``phase`` [B, T] (left hip pitch command, rad), ``arms`` [B, T, 4]
      (shoulder commands), ``time`` [T], ``falls`` [B], ``distance`` [B],
      ``learning_rate`` [B], plus ``wall_s``.
    """
    if not (seconds > 0 and math.isfinite(seconds)):
        raise ConfigError(f"seconds must be positive, got {seconds}")
    bcfg = balance.default_config() if balance_config is None else balance_config
    env = humanoid.HumanoidEnv(env_config)
    etas = jnp.asarray(learning_rates, jnp.float32)
    n_robots = etas.shape[0]
    total = max(1, int(round(seconds / DT)))
    chunk = min(total, int(round(CHUNK_S / DT)))
    n_chunks = -(-total // chunk)

    key = jax.random.key(seed)
    key_env, key_net = jax.random.split(key)
    genes_b = jnp.tile(jnp.asarray(genes, jnp.float32), (n_robots, 1))
    n_keys = n_robots if n_networks is None else n_networks
    keys_env = jax.random.split(key_env, n_keys)[jnp.arange(n_robots) % n_keys]
    states = jax.vmap(env.reset)(keys_env, genes_b)
    learners = balance.init_batch(key_net, bcfg, etas, n_networks)
    # Commit every leaf to the device: mixed committed / uncommitted inputs
    # compile the chunk a second time on the second call.
    mesh = sharding.make_mesh(devices)
    if mesh.devices.size == 1:
        states, learners = jax.device_put((states, learners), mesh.devices.flat[0])
    else:  # robots split over the mesh; the vmapped rollout follows the split
        (states, learners), _ = sharding.pad((states, learners), mesh.devices.size)
        states, learners = jax.tree.map(
            lambda x: jax.device_put(x, sharding.batch_sharding(mesh, x.ndim)),
            (states, learners),
        )
    run = humanoid.make_rollout(
        env, chunk, balance.learner_policy(env, bcfg), trace=True
    )
    leg_hip = int(env.robot.leg_actuator[L_HIP_PITCH])
    arm_act = np.asarray(env.robot.arm_actuator)
    parts, falls, distance = [], 0, 0.0
    t0 = time.time()
    for i in range(n_chunks):
        states, learners, summary, tr = run(states, learners)
        tr = jax.device_get(sharding.unpad(tr, n_robots))
        summary = sharding.unpad(summary, n_robots)
        ctrl = tr.pop("ctrl")
        tr["phase"] = ctrl[..., leg_hip]
        tr["arms"] = ctrl[..., arm_act]
        parts.append(tr)
        falls = falls + np.asarray(summary["falls"])
        distance = distance + np.asarray(summary["distance"])
        if progress:
            print(
                f"  {(i + 1) * chunk * DT:6.1f} s simulated, falls "
                f"{falls.tolist()}, {time.time() - t0:6.1f} s wall",
                file=sys.stderr,
            )
    out = {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}
    out["time"] = out["time"][0]
    out["falls"] = falls
    out["distance"] = distance
    out["learning_rate"] = np.asarray(etas)
    out["wall_s"] = time.time() - t0
    final_rate = np.asarray(balance.learning_rate(learners))
    out["final_learning_rate"] = final_rate[:n_robots]
    return out


def _since_reset(fell: np.ndarray) -> np.ndarray:
    """Seconds since the last fall (or the start) at each step, [T]."""
    idx = np.arange(fell.shape[0])
    last = np.maximum.accumulate(np.where(fell, idx, -1))
    start = np.where(last < 0, -1, last)
    return (idx - start) * DT


def analyse_robot(tr: dict, b: int, window_s: float) -> dict:
    """Metrics of robot ``b`` of a :func:`simulate` result."""
    fell = tr["fell"][b].astype(bool)
    tilt = tr["tilt"][b]
    seconds = tr["time"].shape[0] * DT
    last_fall = stability.learning_time(fell, DT, t0=DT)
    steady = stability.steady_tilt(tilt, DT, window_s, falls=fell)
    young = _since_reset(fell) < SETTLE_S
    valid = ~young & ~fell
    phase = tr["phase"][b]
    phase = phase - np.mean(phase[valid]) if valid.any() else phase
    sec = stability.poincare_section(tilt, phase, DT, valid=valid, t0=DT)
    x_n, x_next = stability.return_map(sec)
    fits = {}
    for axis, name in ((0, "pitch"), (1, "roll")):
        try:
            fp = stability.fit_fixed_point(x_n[:, axis], x_next[:, axis])
            fits[name] = {
                "point": fp.point,
                "slope": fp.slope,
                "stable": fp.stable,
                "pairs": fp.n_pairs,
            }
        except ConfigError as err:
            fits[name] = {"error": str(err)}
    x = tr["torso_pos"][b, :, 0]
    # The last fall-free stretch: from the last fall to the end.
    i_last = int(np.nonzero(fell)[0][-1]) + 1 if fell.any() else 0
    stretch_s = (fell.shape[0] - i_last) * DT
    stretch_dist = float(x[-1] - x[i_last]) if i_last < fell.shape[0] else 0.0
    # Episode lengths: start (or reset) to each fall, then the open last one.
    ends = np.nonzero(fell)[0] + 1
    episodes = np.diff(np.r_[0, ends]) * DT if ends.size else np.zeros(0)
    return {
        "learning_rate": float(tr["learning_rate"][b]),
        "falls": int(fell.sum()),
        "episode_s_mean": float(episodes.mean()) if episodes.size else seconds,
        "episode_s_max": float(episodes.max()) if episodes.size else seconds,
        "fall_times_s": [round(v, 2) for v in stability.fall_times(fell, DT, DT)],
        "last_fall_s": last_fall,
        "no_fall_in_last_window": bool(steady["falls_in_window"] == 0),
        "steady_window_s": steady["window_s"],
        "steady_tilt_mean": np.round(steady["mean"], 4).tolist(),
        "steady_tilt_abs_mean": np.round(steady["mean_abs"], 4).tolist(),
        "distance_m": float(tr["distance"][b]),
        "last_stretch_s": round(stretch_s, 2),
        "last_stretch_distance_m": stretch_dist,
        "poincare_samples": int(sec.times.shape[0]),
        "poincare": fits,
        "seconds": seconds,
    }


def write_figures(tr: dict, b: int, name: str, out: Path, figure_11: bool) -> list[str]:
    """Fig. 10 of robot ``b`` (``fig10_<name>.png``) and, with ``figure_11``,
    its Fig. 11 (Poincare section and cobweb); returns the paths written."""
    from cpgevo.plots import balance as plots

    fell = tr["fell"][b].astype(bool)
    t = tr["time"]
    # gyro is in the trunk frame: pitch rate about y, roll rate about x.
    gyro = tr["gyro"][b][:, [1, 0]]
    tilt = tr["tilt"][b]
    written = [
        plots.plot_learning_signals(
            t,
            gyro,
            tilt,
            out / f"fig10_{name}.png",
            fall_times=stability.fall_times(fell, DT, DT),
            learning_time=stability.learning_time(fell, DT, DT),
            title=f"Fig. 10 ({name}, eta = {tr['learning_rate'][b]:g})",
        )  # fmt: skip
    ]
    if figure_11:
        valid = ~(_since_reset(fell) < SETTLE_S) & ~fell
        phase = tr["phase"][b]
        phase = phase - np.mean(phase[valid]) if valid.any() else phase
        sec = stability.poincare_section(tilt[:, 0], phase, DT, valid=valid, t0=DT)
        rate = stability.poincare_section(gyro[:, 0], phase, DT, valid=valid, t0=DT)
        x_n, x_next = stability.return_map(sec)
        try:
            fit = stability.fit_fixed_point(x_n, x_next)
        except ConfigError:
            fit = None
        # The cobweb follows the final fall-free segment.
        last = sec.values[sec.segment == sec.segment[-1]] if sec.times.size else []
        written.append(
            plots.plot_poincare(
                # The portrait shows every cycle but the falls themselves.
                tilt[~fell, 0],
                gyro[~fell, 0],
                sec.values,
                x_n,
                x_next,
                fit,
                out / "fig11a_poincare.png",
                section_rates=rate.values,
            )  # fmt: skip
        )
        written.append(plots.plot_cobweb(last, fit, out / "fig11b_cobweb.png"))
    return [str(p) for p in written]


def run_balance(
    out_dir,
    genes=None,
    seconds: float = 60.0,
    robots: int = 2,
    learn: bool = True,
    baseline: bool = True,
    seed: int = 0,
    run_dir=None,
    learning_rate: float | None = None,
    window_s: float = 5.0,
    video: bool = True,
    video_size: tuple[int, int] = (480, 360),
    video_seconds: float | None = 20.0,
    video_fps: int = 25,
    env_config: humanoid.HumanoidConfig | None = None,
    balance_config: balance.BalanceConfig | None = None,
    progress: bool = False,
    devices: int | None = None,
    gait_feedback: bool = True,
) -> dict:
    """Run the Section V.B experiment and write its outputs into ``out_dir``.

    Args:
      out_dir: folder for the outputs (created).
      genes: see :func:`load_genes` (default: the paper's Table IV).
      seconds: simulated time per robot.
      robots: robots per condition.
      learn: run the learner condition (eta = ``learning_rate``).
      baseline: run the frozen condition (the same initial networks, eta = 0).
      seed: PRNG seed (network initialisation, reset noise).
      run_dir: take the genes from ``<run_dir>/best.json`` instead.
      learning_rate: eta of the learners (default: the config's, 0.01).
      window_s: the final window for the steady tilt.
      video: render robot 0 (learner, else baseline) to ``video.mp4``.
      video_size: (width, height) in pixels.
      video_seconds: render only the last this many seconds (None: all);
        software rendering costs about 0.1 s a frame on a busy CPU.
      video_fps: frames per second of the video.
      env_config, balance_config: overrides of the defaults.
      progress: print progress to stderr.
      devices: split the robots over this many devices (0/None: all local
        ones; docs/scaling.md).
      gait_feedback: when ``env_config`` has no feedback and the genes file
        is the ``best.json`` of a run that evolved feedback gains, walk with
        that feedback (recorded as ``feedback_source``).

    Returns:
      The summary dict written to ``summary.json``.
    """
    if not (learn or baseline):
        raise ConfigError("nothing to run: learn and baseline are both off")
    if not (isinstance(robots, int) and robots >= 1):
        raise ConfigError(f"robots must be a positive integer, got {robots!r}")
    if not window_s > 0:
        raise ConfigError(f"window_s must be > 0, got {window_s}")
    bcfg = balance.default_config() if balance_config is None else balance_config
    eta = bcfg.learning_rate if learning_rate is None else float(learning_rate)
    if not eta >= 0:
        raise ConfigError(f"learning_rate must be >= 0, got {eta}")
    genes_arr, source, gait_fb = load_gait(genes, run_dir)
    ecfg = humanoid.default_config() if env_config is None else env_config
    fb_source = "given" if ecfg.feedback.terms else "none"
    if gait_feedback and gait_fb and not ecfg.feedback.terms:
        # A gait evolved with feedback walks with its own evolved gains.
        ecfg = ecfg.replace(feedback=feedback.parse(gait_fb))
        fb_source = f"evolved with the gait ({source})"
    # Feedback that makes the oscillator blow up: one line, before any MJX.
    W, _ = genome.decode(jnp.asarray(genes_arr))
    feedback.check_finite(
        ecfg.feedback,
        W,
        load_robot(ecfg.model_path, ecfg.joint_map),
        ecfg.reading,
        oscillator.default_params(),
    )
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise CpgevoError(f"cannot create {out}: {err.strerror}") from None

    conditions = [c for c, on in (("learn", learn), ("frozen", baseline)) if on]
    rates = np.concatenate(
        [np.full(robots, eta if c == "learn" else 0.0) for c in conditions]
    )
    tr = simulate(
        genes_arr, seconds, rates, seed, ecfg, bcfg, progress,
        n_networks=robots, devices=devices,
    )  # fmt: skip
    summary = {
        "genes": source,
        "seconds": float(tr["time"].shape[0] * DT),
        "robots_per_condition": robots,
        "seed": seed,
        "wall_s": round(float(tr["wall_s"]), 1),
        "balance_config": {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(bcfg).items()
        },
        "learner_outputs": list(bcfg.outputs),
        "feedback": ecfg.feedback.describe(),
        "feedback_source": fb_source,
        "init_noise_rad": ecfg.init_noise,
        "conditions": {},
        "figures": [],
    }
    for ci, cond in enumerate(conditions):
        rows = [analyse_robot(tr, ci * robots + r, window_s) for r in range(robots)]
        summary["conditions"][cond] = {
            "robots": rows,
            "falls_mean": float(np.mean([r["falls"] for r in rows])),
            "last_fall_s_mean": float(np.mean([r["last_fall_s"] for r in rows])),
            "steady_tilt_abs_mean": np.mean(
                [r["steady_tilt_abs_mean"] for r in rows], axis=0
            ).tolist(),
            "distance_m_mean": float(np.mean([r["distance_m"] for r in rows])),
        }
        summary["figures"] += write_figures(
            tr, ci * robots, cond, out, figure_11=ci == 0
        )
    np.savez_compressed(
        out / "rollout.npz", qpos=tr["qpos"], dt=DT, learning_rate=tr["learning_rate"],
        tilt=tr["tilt"], fell=tr["fell"], phase=tr["phase"], arms=tr["arms"],
    )  # fmt: skip
    # The summary first: a video that fails (or is interrupted) loses nothing.
    _write_summary(out, summary)
    if video:
        model = load_robot(ecfg.model_path, ecfg.joint_map).mj_model
        summary.update(
            _video(tr["qpos"][0], out, model, video_size, video_seconds, video_fps)
        )
        _write_summary(out, summary)
    return summary


def _write_summary(out: Path, summary: dict) -> None:
    try:
        (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    except OSError as err:
        raise CpgevoError(f"cannot write {out / 'summary.json'}: {err}") from None


def _video(qpos, out: Path, model, size, seconds, fps) -> dict:
    """Render ``qpos`` [T, nq] (its last ``seconds``) to ``out/video.mp4``;
    the summary fields: ``video`` (path or None), ``video_start_s`` and, when
    no video could be made (no OpenGL here), ``video_error``."""
    from cpgevo.body import render
    from cpgevo.model.robot import DEFAULT_PATH

    n_steps = len(qpos)
    if seconds is not None:
        qpos = qpos[-max(1, int(round(seconds / DT))) :]
    fields = {"video_start_s": round((n_steps - len(qpos)) * DT, 2)}
    try:
        path = render.render_rollout(
            model or DEFAULT_PATH, qpos, out / "video.mp4", dt=DT, fps=fps,
            width=size[0], height=size[1],
        )  # fmt: skip
    except CpgevoError as err:
        # render.py turns any GL failure into this one line; the rollout is
        # saved, so `cpgevo render rollout.npz` can make the video elsewhere.
        return {**fields, "video": None, "video_error": str(err)}
    return {**fields, "video": str(path)}


def format_summary(summary: dict) -> str:
    """A few lines for the terminal."""
    lines = [
        f"genes: {summary['genes']}, {summary['seconds']:.1f} s simulated, "
        f"{summary['robots_per_condition']} robot(s) per condition, "
        f"{summary['wall_s']} s wall",
        f"learner outputs: {','.join(summary.get('learner_outputs', ['arms']))}; "
        f"feedback: {summary.get('feedback', 'none')}"
        + (
            f" ({summary['feedback_source']})"
            if summary.get("feedback_source", "").startswith("evolved")
            else ""
        )
        + "; start noise "
        f"{summary.get('init_noise_rad', 0.0):g} rad",
    ]
    for cond, c in summary["conditions"].items():
        for i, r in enumerate(c["robots"]):
            pitch = r["poincare"].get("pitch", {})
            fp = (
                f"x* = {pitch['point']:.3f} rad, slope {pitch['slope']:.2f}"
                if "point" in pitch
                else pitch.get("error", "-")
            )
            lines.append(
                f"{cond:6s} robot {i}: falls {r['falls']:3d} (mean time to fall "
                f"{r['episode_s_mean']:.2f} s), last fall {r['last_fall_s']:6.2f} s, "
                f"steady |tilt| (pitch, roll) {r['steady_tilt_abs_mean']} rad, "
                f"distance {r['distance_m']:.2f} m (summed over falls), "
                f"pitch return map: {fp}"
            )
    lines.append("paper: learning time 21 s, steady tilt 0.138 rad")
    if summary.get("video"):
        lines.append(f"video: {summary['video']}")
    elif "video_error" in summary:
        lines.append(f"video: skipped ({summary['video_error']})")
    return "\n".join(lines)
