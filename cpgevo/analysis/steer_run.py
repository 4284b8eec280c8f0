"""``cpgevo steer``: a steering run's gait driven by commands in MuJoCo C
(beyond the paper).

A run evolved with ``[physics] commands = true`` (``cpgevo.body.steer``)
walks in MuJoCo C (float64) with commands chosen each control cycle by a
:class:`Plan`:

* ``fixed``: one speed and yaw rate for the whole walk;
* ``table``: a time table of ``(t, v, w)`` rows (a CSV with those three
  columns, or a JSON list of triples), each row holding from its time on;
* ``heading``: hold a heading (rad, in the start's frame) at a speed, the
  yaw rate from a proportional controller (``steer.heading_command``);
* ``waypoints``: visit points ``(x, y)`` (m, in the start's frame: x
  ahead, y to the left) in order at a speed, each reached within ``reach``
  m, steering toward the next with the same controller.

Between the plan and the gait, two loops (on unless ``track_turn`` /
``track_speed`` are off; ``cpgevo steer --open-loop``): the fixed and table
plans' yaw rates are held by a heading loop (``steer.track_rate``: the
reference heading the command integrates to, ``gain`` rad/s per rad), and
every plan's speed by a PI loop on the CoM's speed along the heading over
the last second (``steer.SpeedTracker``), both sending commands inside the
run's evolved ranges. The speed loop lets go of a robot whose speed does
not answer (capped 2 s without the speed moving; ``speed_give_up``, the
trace's ``speed_let_go``) and takes it back once its speed crosses the
command (``speed_take_back``). The speed loop reads the CoM's true position, as
the waypoint follower does: a robot would need an estimate of it (odometry).
The trace keeps the plan's commands (``cmd``, what is measured against)
and what the loops sent to the gait (``sent``).

From standing (one robot), or from ``starts`` perturbed starts (``noise``
rad on every joint, the check's own stream from ``seed``) walked together.
Measured per robot: the speed along the heading and the yaw rate over
``WINDOW_S`` windows after ``SETTLE_S`` s (commanded: the window's mean
command), the heading's drift, the first fall, for waypoints the closest
approach to each and when it was reached. :func:`steer_run` writes into its
``out`` folder ``steer.json``, ``steer.png`` (path, commanded against
measured speed and yaw rate of robot 0) and ``steer.mp4`` of robot 0 (GIF if
MP4 fails; without OpenGL ``steer.json`` says why).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from cpgevo.body import fitness3d, humanoid, steer, walk3d
from cpgevo.cpg.command import GENE_NAMES, GENE_START
from cpgevo.errors import ConfigError, CpgevoError, InputFileError, MissingPathError

DT = walk3d.DT
SETTLE_S = 2.0  # s before the first measured window
WINDOW_S = 5.0  # s per measured window
GAIN = 1.0  # rad/s of yaw rate per rad of heading error
REACH = 0.15  # m: a waypoint closer than this is reached
PLANS = ("fixed", "table", "heading", "waypoints")
FILES = ("steer.json", "steer.png")
VIDEO_FILE = "steer.mp4"


@dataclasses.dataclass(frozen=True)
class Plan:
    """How the commands are chosen each cycle (module docstring)."""

    kind: str = "fixed"
    speed: float = 0.1
    turn: float = 0.0
    table: tuple[tuple[float, float, float], ...] = ()
    heading: float = 0.0
    waypoints: tuple[tuple[float, float], ...] = ()
    gain: float = GAIN
    reach: float = REACH
    track_turn: bool = True
    track_speed: bool = True
    speed_give_up: bool = True
    speed_take_back: bool = True

    def __post_init__(self):
        if self.kind not in PLANS:
            raise ConfigError(f"steer: unknown plan {self.kind!r}; choose from {PLANS}")
        for name in ("speed", "turn", "heading", "gain", "reach"):
            if not np.isfinite(getattr(self, name)):
                raise ConfigError(f"--{name} must be finite, got {getattr(self, name)}")
        if self.gain <= 0 or self.reach <= 0:
            raise ConfigError("--gain and --reach must be > 0")
        if self.kind == "table" and not self.table:
            raise ConfigError("steer: a command table needs at least one row")
        if self.kind == "waypoints" and not self.waypoints:
            raise ConfigError("steer: waypoints need at least one point")
        pts = np.asarray(self.waypoints, np.float64).reshape(-1, 2)
        if not np.all(np.isfinite(pts)):
            raise ConfigError("steer: waypoints must be finite numbers")

    def speeds_and_turns(self, w_max: float) -> tuple[np.ndarray, np.ndarray]:
        """Every speed and yaw rate the plan can command (for the range check)."""
        if self.kind == "table":
            rows = np.asarray(self.table, np.float64)
            return rows[:, 1], rows[:, 2]
        if self.kind == "fixed":
            return np.array([self.speed]), np.array([self.turn])
        return np.array([self.speed]), np.array([-w_max, w_max])


def square(side: float) -> tuple[tuple[float, float], ...]:
    """The corners of a ``side`` m square walked to the left (counterclockwise),
    ending where it starts."""
    if not (np.isfinite(side) and side > 0):
        raise ConfigError(f"--square must be a side > 0 in m, got {side}")
    return ((side, 0.0), (side, side), (0.0, side), (0.0, 0.0))


def read_table(path) -> tuple[tuple[float, float, float], ...]:
    """A command time table: CSV ``t,v,w`` (a header line allowed) or a JSON
    list of ``[t, v, w]``; times ascending from 0."""
    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"command table not found: {path}")
    text = p.read_text()
    try:
        if p.suffix.lower() == ".json":
            rows = json.loads(text)
        else:
            lines = [r for r in csv.reader(text.splitlines()) if r and r[0].strip()]
            if lines and not _is_number(lines[0][0]):
                lines = lines[1:]
            rows = [[float(x) for x in r] for r in lines]
        rows = np.asarray(rows, np.float64)
    except (ValueError, TypeError, json.JSONDecodeError) as err:
        raise InputFileError(
            f"{path}: not a table of t, v, w numbers ({err})"
        ) from None
    if rows.ndim != 2 or rows.shape[1] != 3 or not len(rows):
        raise InputFileError(f"{path}: expected rows of three numbers t, v, w")
    if not np.all(np.isfinite(rows)):
        raise InputFileError(f"{path}: the table's numbers must be finite")
    if rows[0, 0] != 0 or np.any(np.diff(rows[:, 0]) <= 0):
        raise InputFileError(f"{path}: times must start at 0 and increase")
    return tuple(map(tuple, rows.tolist()))


def read_waypoints(path) -> tuple[tuple[float, float], ...]:
    """A JSON list of ``[x, y]`` (m, the start's frame)."""
    p = Path(path)
    if not p.is_file():
        raise MissingPathError(f"waypoints file not found: {path}")
    try:
        pts = np.asarray(json.loads(p.read_text()), np.float64)
    except (ValueError, TypeError) as err:
        raise InputFileError(
            f"{path}: expected a JSON list of [x, y] ({err})"
        ) from None
    if (
        pts.ndim != 2
        or pts.shape[1] != 2
        or not len(pts)
        or not np.all(np.isfinite(pts))
    ):
        raise InputFileError(f"{path}: expected a JSON list of finite [x, y] pairs")
    return tuple(map(tuple, pts.tolist()))


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


@dataclasses.dataclass
class Gait:
    """A steering run's best: its gait, command gains, feedback and settings."""

    genes: np.ndarray
    K: np.ndarray
    fb: object
    fconfig: object
    physics: object
    label: str


def load(
    run_dir,
    model: str | None = None,
    joint_map: str | None = None,
    fixed: bool = False,
    prior: bool = False,
    v_ref: float | None = None,
) -> Gait:
    """The best of a finished steering run (``ConfigError`` in one line if it
    is not one). ``fixed``: any 3-D run's best with every command gain 0
    (commands do nothing: the fixed gait, for comparison); ``prior``: any
    3-D run's best with the gains a steering run seeded from it starts at
    (``command.GENE_START``: the hand-set gains, no steering evolution).
    Both are checked against the default command ranges. ``v_ref``: the
    neutral speed command in place of the run's ``command_v_ref`` (a gait
    evolved at another d_v steers about its own speed)."""
    from cpgevo.evolve import artifacts, runfolder

    if fixed and prior:
        raise ConfigError("steer: fixed and prior gains exclude each other")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MissingPathError(f"run folder not found: {run_dir}")
    _, cfg = runfolder.read_config(run_dir)
    if cfg.physics is None or not cfg.physics.three_d:
        raise ConfigError(f"{run_dir} is not a 3-D run: nothing to steer")
    physics = cfg.physics
    if (fixed or prior) and not physics.commands:
        physics = dataclasses.replace(physics, commands=True)
    else:
        steer.require_commands(physics, run_dir)
    if v_ref is not None:
        physics = dataclasses.replace(physics, command_v_ref=v_ref)  # checked
    best = runfolder.best_file(run_dir)
    if best is None:
        raise MissingPathError(f"{run_dir} has no best.json (not finished)")
    data = json.loads(Path(best).read_text())
    genes, fb, K = artifacts.split_genes(data["genes"], cfg.physics)
    if K is None or fixed:
        K = np.zeros(len(GENE_NAMES), np.float32)
    if prior:
        K = np.asarray(GENE_START, np.float32)
    fconfig = cfg.fitness
    if model is not None or joint_map is not None:
        fconfig = dataclasses.replace(
            fconfig, model=model or fconfig.model, joint_map=joint_map or ""
        )
    return Gait(genes, K, fb, fconfig, physics, fconfig.robot.label)


def check_plan(plan: Plan, gait: Gait) -> None:
    """Every command the plan gives, inside the run's evolved ranges."""
    w_max = max(abs(x) for x in gait.physics.turn_range)
    v, w = plan.speeds_and_turns(w_max)
    steer.check_commands(v, w, gait.physics)


def walk(
    gait: Gait,
    plan: Plan,
    seconds: float,
    starts: int = 0,
    noise: float = 0.02,
    seed: int = 1,
    keep_qpos: bool = True,
    disturbances: tuple | None = None,
) -> dict:
    """Walk the plan: the traces ``obs[B, T, 15]``, ``cmd[B, T, 2]`` (the
    plan's), ``sent[B, T, 2]`` (what the loops sent to the gait), robot 0's
    ``qpos[T, nq]``, and ``fell_s[B]`` (None: stayed up). ``disturbances``:
    one ``walk3d.Disturbance`` per robot (pushes, model errors), or None."""
    cfg = fitness3d.env_config(gait.fconfig)
    r = walk3d.env(cfg).robot
    if starts:
        qpos0, qvel0 = humanoid.starts(r, starts, noise, seed=seed)
    else:
        qpos0, qvel0 = r.stand_qpos[None], np.zeros((1, r.mj_model.nv))
    if disturbances is not None and len(disturbances) != len(qpos0):
        raise ConfigError(
            f"steer: {len(disturbances)} disturbances for {len(qpos0)} robots"
        )
    s = steer.Steerer(
        gait.genes, gait.K, gait.fb, cfg, qpos0, qvel0,
        None if disturbances is None else tuple(disturbances),
        gait.physics.command_v_ref,
    )  # fmt: skip
    t_n = walk3d.n_steps(seconds)
    b = s.n
    w_max = max(abs(x) for x in gait.physics.turn_range)
    obs = np.zeros((b, t_n, walk3d.N_OBS), np.float32)
    cmds = np.zeros((b, t_n, 2), np.float32)
    sent = np.zeros((b, t_n, 2), np.float32)
    rate_plan = plan.kind in ("fixed", "table")
    ref = yaw_u = None  # the reference and measured headings, unwrapped
    speed = (
        steer.SpeedTracker(
            tuple(gait.physics.speed_range),
            b,
            give_up_s=steer.SPEED_GIVE_UP_S if plan.speed_give_up else np.inf,
            take_back=plan.speed_take_back,
        )
        if plan.track_speed
        else None
    )
    qpos = np.zeros((t_n, r.mj_model.nq)) if keep_qpos else None
    fell = np.full(b, -1)
    idx = np.zeros(b, int)  # the waypoint each robot heads for
    reached = np.full((b, len(plan.waypoints)), np.nan)
    pts = np.asarray(plan.waypoints, np.float64).reshape(-1, 2)
    table = np.asarray(plan.table, np.float64).reshape(-1, 3)
    # The start's frame: origin at the robot's CoM, x along its heading.
    last = None
    origin = heading0 = None
    for k in range(t_n):
        t = k * DT
        cmd = np.zeros((b, 2))
        if plan.kind == "fixed":
            cmd[:] = (plan.speed, plan.turn)
        elif plan.kind == "table":
            row = table[np.searchsorted(table[:, 0], t + 1e-9, side="right") - 1]
            cmd[:] = row[1:]
        else:
            cmd[:, 0] = plan.speed
            if last is not None:
                yaw = last[:, walk3d.YAW] - heading0
                pos = _in_frame(last[:, 5:7] - origin, heading0)
                for i in range(b):
                    if plan.kind == "heading":
                        target = plan.heading
                    else:
                        target = _waypoint_heading(
                            i, pos[i], pts, idx, reached, plan.reach, t
                        )
                    cmd[i, 1] = steer.heading_command(target, yaw[i], plan.gain, w_max)
                    if plan.kind == "waypoints" and idx[i] >= len(pts):
                        # done: walk on straight at the neutral command
                        cmd[i] = (gait.physics.command_v_ref, 0.0)
        out = cmd.copy()
        if rate_plan and plan.track_turn and last is not None:
            out[:, 1], ref = steer.track_rate(cmd[:, 1], ref, yaw_u, plan.gain, w_max)
        if speed is not None:
            out[:, 0] = speed.step(cmd[:, 0], last) if last is not None else cmd[:, 0]
        o = s.step(out)
        y = o[:, walk3d.YAW].astype(np.float64)
        if yaw_u is None:
            yaw_u = ref = y
        else:
            yaw_u = yaw_u + steer.wrap(y - yaw_u)
        if origin is None:
            origin, heading0 = (
                o[:, 5:7].astype(np.float64),
                o[:, walk3d.YAW].astype(np.float64),
            )
        obs[:, k], cmds[:, k], sent[:, k], last = o, cmd, out, o
        if keep_qpos:
            qpos[k] = s.qpos[0]
        down = s.fallen(o) & (fell < 0)
        fell[down] = k
    return {
        "obs": obs,
        "cmd": cmds,
        "sent": sent,
        "qpos": qpos,
        "fell_s": [None if f < 0 else (f + 1) * DT for f in fell],
        "origin": origin,
        "heading0": heading0,
        "reached_s": reached,
        "waypoints": pts,
        "speed_let_go": None if speed is None else speed.released.tolist(),
    }


def _in_frame(d, heading0):
    c, s = np.cos(heading0), np.sin(heading0)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def _waypoint_heading(i, pos, pts, idx, reached, reach, t):
    """Robot ``i``'s heading to its next waypoint; marks waypoints reached."""
    while idx[i] < len(pts):
        j = idx[i]
        dist = float(np.hypot(*(pts[j] - pos)))
        if dist >= reach:
            d = pts[j] - pos
            return float(np.arctan2(d[1], d[0]))
        reached[i, j] = t
        idx[i] += 1
    return 0.0


def measure(trace: dict, seconds: float) -> dict:
    """Per robot: speed and yaw rate per window (commanded and measured),
    the heading's drift over the walk, falls, waypoints (module docstring)."""
    obs, cmd = trace["obs"], trace["cmd"]
    b, t_n = obs.shape[:2]
    settle, width = int(round(SETTLE_S / DT)), int(round(WINDOW_S / DT))
    wins = [(a, a + width - 1) for a in range(settle, t_n - width + 1, width)]
    robots = []
    for i in range(b):
        f = trace["fell_s"][i]
        end = t_n if f is None else int(round(f / DT)) - 1
        rows = []
        walk = obs[i].astype(np.float64)
        yaw = steer.unwrap(walk[:, walk3d.YAW])
        for a, z in wins:
            if z >= end:
                break
            v, w = steer.measure(walk, (a, z), yaw)
            rows.append(
                {
                    "t_s": [a * DT, (z + 1) * DT],
                    "speed_cmd": float(cmd[i, a : z + 1, 0].mean()),
                    "speed": float(v),
                    "turn_cmd": float(cmd[i, a : z + 1, 1].mean()),
                    "turn": float(w),
                }
            )
        yaw = yaw[: max(end, 1)]
        robot = {
            "fell_s": f,
            "windows": rows,
            "heading_drift_deg": float(np.degrees(yaw[-1] - yaw[0])),
        }
        if trace["reached_s"].shape[1]:
            robot["reached_s"] = [
                None if np.isnan(x) else float(x) for x in trace["reached_s"][i]
            ]
            # The path's closest approach to each waypoint before any fall.
            pos = _in_frame(
                obs[i, : max(end, 1), 5:7] - trace["origin"][i], trace["heading0"][i]
            )
            gap = np.hypot(
                *(pos[None] - trace["waypoints"][:, None]).transpose(2, 0, 1)
            )
            robot["closest_m"] = [float(x) for x in gap.min(axis=1)]
            robot["closed"] = f is None and not np.isnan(trace["reached_s"][i]).any()
        robots.append(robot)
    return {"robots": robots, "summary": summarise(robots)}


def windows_within(robots: list[dict], key: str, tol: float):
    """Over every robot's windows (:func:`measure`): the measured ``key``
    ("speed" or "turn") of each and whether it is within ``tol`` of its
    command."""
    wins = [w for r in robots for w in r["windows"]]
    return [w[key] for w in wins], [abs(w[key] - w[key + "_cmd"]) <= tol for w in wins]


def summarise(robots: list[dict]) -> dict:
    """Over the robots: how many stayed up, the windows' tracking errors."""
    errs_v = [abs(w["speed"] - w["speed_cmd"]) for r in robots for w in r["windows"]]
    errs_w = [abs(w["turn"] - w["turn_cmd"]) for r in robots for w in r["windows"]]
    out = {
        "robots": len(robots),
        "stay_up": sum(r["fell_s"] is None for r in robots),
        "windows": len(errs_v),
    }
    if errs_v:
        out.update(
            {
                "speed_error_median": float(np.median(errs_v)),
                "speed_error_max": float(np.max(errs_v)),
                "turn_error_median": float(np.median(errs_w)),
                "turn_error_max": float(np.max(errs_w)),
                "speed_mean": float(
                    np.mean([w["speed"] for r in robots for w in r["windows"]])
                ),
                "turn_mean": float(
                    np.mean([w["turn"] for r in robots for w in r["windows"]])
                ),
            }
        )
    up = [r for r in robots if r["fell_s"] is None]
    if up:
        drift = [abs(r["heading_drift_deg"]) for r in up]
        out["heading_drift_deg_max"] = float(np.max(drift))
    if robots and "closed" in robots[0]:
        out["closed"] = sum(bool(r["closed"]) for r in robots)
        worst = [max(r["closest_m"]) for r in robots]
        out["closest_m_max"] = float(np.max(worst))
    return out


def steer_run(
    run_dir,
    plan: Plan,
    seconds: float,
    *,
    starts: int = 0,
    noise: float = 0.02,
    seed: int = 1,
    out=None,
    video: bool = True,
    model=None,
    joint_map=None,
    log=print,
) -> tuple[dict, list[Path]]:
    """``cpgevo steer``: load, check the plan, walk, measure, write (module
    docstring). Everything is checked before anything is walked or written."""
    t0 = time.perf_counter()
    if not (np.isfinite(seconds) and 1.0 <= seconds <= 600.0):
        raise ConfigError(f"--seconds must be in [1, 600], got {seconds}")
    if not (isinstance(starts, int) and 0 <= starts <= 256):
        raise ConfigError(f"--starts must be 0..256, got {starts}")
    if not (np.isfinite(noise) and 0 <= noise <= 0.5):
        raise ConfigError(f"--noise must be in [0, 0.5] rad, got {noise}")
    gait = load(run_dir, model, joint_map)
    check_plan(plan, gait)
    out = Path(run_dir) / "steer" if out is None else Path(out)
    trace = walk(gait, plan, seconds, starts, noise, seed)
    rec = {
        "run": str(Path(run_dir)),
        "robot": gait.label,
        "physics": "MuJoCo C (float64), arms at 0",
        "plan": dataclasses.asdict(plan),
        "seconds": seconds,
        "starts": starts or "standing",
        "joint_noise_rad": noise if starts else 0.0,
        "seed": seed,
        "command_gains": [float(x) for x in gait.K],
        **measure(trace, seconds),
        # per robot, whether the speed loop let go of it (None: no loop)
        "speed_let_go": trace["speed_let_go"],
        "path": _path_record(trace),
    }
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / FILES[0]]
    paths[0].write_text(json.dumps(rec, indent=1) + "\n")
    paths.append(_figure(rec, trace, out / FILES[1]))
    if video:
        _video(rec, trace, gait, out, paths)
    rec["wall_s"] = time.perf_counter() - t0
    paths[0].write_text(json.dumps(rec, indent=1) + "\n")
    log(f"cpgevo steer: {describe(rec)}")
    return rec, paths


SMOOTH_S = 1.0  # s: the figure's sliding window


def sliding(obs: np.ndarray, width: int):
    """Speed along the heading and yaw rate of ``obs[T, 15]`` over a sliding
    window of ``width`` cycles (``steer.measure`` of each):
    ``(t_centre[M], v[M], w[M])``."""
    obs = obs.astype(np.float64)
    yaw = steer.unwrap(obs[:, walk3d.YAW])
    starts = np.arange(0, max(len(obs) - width, 0))
    vw = np.array([steer.measure(obs, (a, a + width), yaw) for a in starts])
    vw = vw.reshape(-1, 2)
    return (starts + 0.5 * width + 1) * DT, vw[:, 0], vw[:, 1]


def _figure(rec: dict, trace: dict, path: Path) -> Path:
    """steer.png of robot 0 (``cpgevo.plots.steer``), up to its fall."""
    from cpgevo.plots import steer as plots

    obs, cmd, sent = trace["obs"][0], trace["cmd"][0], trace["sent"][0]
    fell = trace["fell_s"][0]
    if fell is not None:
        n = max(int(round(fell / DT)), 2)
        obs, cmd, sent = obs[:n], cmd[:n], sent[:n]
    loops = rec["plan"]["track_turn"] or rec["plan"]["track_speed"]
    t = (np.arange(len(obs)) + 1) * DT
    tm, v, w = sliding(obs, int(round(SMOOTH_S / DT)))
    title = f"cpgevo steer: {rec['plan']['kind']} ({rec['robot']}, MuJoCo C), robot 0"
    return plots.plot_steer(
        rec["path"]["xy_m"],
        rec["plan"]["waypoints"],
        rec["plan"]["reach"],
        t,
        cmd,
        tm,
        v,
        w,
        fell,
        title,
        path,
        window_s=SMOOTH_S,
        sent=sent if loops else None,
    )


def _path_record(trace: dict) -> dict:
    """Robot 0's CoM path in the start's frame, every 0.1 s."""
    o = trace["obs"][0, ::10]
    pos = _in_frame(o[:, 5:7] - trace["origin"][0], trace["heading0"][0])
    yaw = steer.unwrap(trace["obs"][0, :, walk3d.YAW].astype(np.float64))[::10]
    return {
        "t_s": ((np.arange(len(o)) * 10 + 1) * DT).round(2).tolist(),
        "xy_m": pos.round(4).tolist(),
        "heading_rad": (yaw - trace["heading0"][0]).round(4).tolist(),
    }


def _video(rec, trace, gait, out: Path, paths: list) -> None:
    import copy

    from cpgevo.body import check, render

    model = copy.copy(walk3d.env(fitness3d.env_config(gait.fconfig)).mj_model)
    try:
        p = render.render_rollout(
            model,
            trace["qpos"],
            out / VIDEO_FILE,
            dt=DT,
            fps=check.VIDEO_FPS,
            width=check.VIDEO_SIZE[0],
            height=check.VIDEO_SIZE[1],
            camera=render.tracking_camera(model, **check.VIDEO_CAMERA),
        )
    except (CpgevoError, OSError, RuntimeError, ValueError, ImportError) as err:
        line = str(err).strip().splitlines()[0] if str(err).strip() else ""
        rec["video_error"] = line or type(err).__name__
    else:
        rec["video"] = p.name
        paths.append(p)


def describe(rec: dict) -> str:
    """One line: how the walk went."""
    s = rec["summary"]
    parts = [f"{s['stay_up']} of {s['robots']} stay up {rec['seconds']:g} s"]
    if s.get("windows"):
        parts.append(
            f"speed {s['speed_mean']:.3f} m/s (error median "
            f"{s['speed_error_median']:.3f}, max {s['speed_error_max']:.3f}); yaw "
            f"rate {s['turn_mean']:+.3f} rad/s (error median "
            f"{s['turn_error_median']:.3f}, max {s['turn_error_max']:.3f})"
        )
    if "heading_drift_deg_max" in s:
        parts.append(f"heading drift up to {s['heading_drift_deg_max']:.1f} deg")
    if "closed" in s:
        parts.append(
            f"waypoints closed by {s['closed']} of {s['robots']} "
            f"(worst closest approach {s['closest_m_max']:.2f} m)"
        )
    return "; ".join(parts)
