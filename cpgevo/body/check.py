"""``cpgevo check``: how a 3-D gait stands up to disturbances it never saw in
evolution (beyond the paper).

The run's best walks in MuJoCo C (float64, arms at 0, with its evolved
feedback if any: ``walk3d.c_first_fall``) for ``seconds`` (20 s by default)
in groups, each one batched ``mujoco.rollout`` (a closed-loop group: one
``walk3d.closed_loop``), a walk scored up to its first fall
(``humanoid.fallen``)::

    starts      unseen perturbed starts, 0.02 and 0.05 rad on every joint
    pushes      left, right, front and back pushes of 0.5 .. 3 N*s over 0.1 s
                on the trunk, at 4 phases of the gait cycle after a settling
                time (walks of 0.02 rad starts; the same starts for every
                impulse and direction)
    variations  trunk mass +-10 %, friction 0.6 and 1.2, servo stiffness
                +-20 %, one cycle of latency; each alone and all combined
                (mass +10 %, friction 0.6, stiffness -20 %, latency 1), and
                none: the control, the same starts undisturbed
    slopes      2 and 4 degrees up and down (rotated gravity,
                ``walk3d.Disturbance.slope``)
    straight    one walk from standing: forward speed, lateral drift (m and %
                of the distance walked) and heading change (deg)

A group's survival is the fraction of its walks that stay up to the end.

Random streams: the check's own, not the run's, so the checks of two runs
compare: group ``g`` (:data:`GROUPS` order) draws its starts from
``humanoid.starts``' per-start streams with the seed
``SeedSequence([CHECK_STREAM, seed, g])`` (its first 32-bit word); the
pushes, variations and slopes all use group ``"disturbed"``'s starts, at
0.02 rad.

The gait period (for the push phases) is that of the open-loop servo
targets: the mean interval between upward zero crossings of the left hip
pitch target about its mean, over at least 10 s (the first fifth left out).

The video (:func:`push_video`, ``push.mp4``, after the report is written):
the best from the standing start, pushed on the trunk with
:data:`VIDEO_PUSH_NS` over :data:`PUSH_DURATION` to its left (+y) at
:data:`SETTLE_S` and to its right :data:`VIDEO_GAP_S` later, in one walk of
:data:`VIDEO_SECONDS` (or until :data:`VIDEO_AFTER_FALL_S` after a fall),
``qpos`` every control cycle, rendered by ``render.render_rollout`` (a
camera tracking the trunk from the front, :data:`VIDEO_CAMERA`; no text:
render has no overlays). ``walk3d.Disturbance`` holds one push, so the walk
is stepped a cycle at a time (``CPhysics.start`` / ``step``, each cycle given
the push whose window is on or next: the force in ``xfrc_applied`` before
every physics step, as the closed loop of the report's pushes), open loop or
with the evolved feedback; one push so stepped is ``CPhysics.rollout``'s walk
(tested).
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.body import feedback, fitness3d, humanoid, walk3d
from cpgevo.body.walk3d import Disturbance
from cpgevo.cpg import genome, oscillator
from cpgevo.errors import CpgevoError
from cpgevo.measure import terms as fterms

CHECK_STREAM = 0xC4EC0
GROUPS = ("starts_0", "starts_1", "disturbed")
NOISES = (0.02, 0.05)  # rad: the unseen perturbed starts
DISTURBED_NOISE = 0.02  # rad: the starts of the disturbed walks
IMPULSES = (0.5, 1.0, 1.5, 2.0, 3.0)  # N*s
PUSH_DURATION = 0.1  # s
DIRECTIONS = {"left": np.pi / 2, "right": -np.pi / 2, "front": 0.0, "back": np.pi}
PHASES = 4
SETTLE_S = 4.0  # s of walking before the first push (at most a quarter of the walk)
VARIATIONS = {
    "none (same starts)": Disturbance(),  # the control of the rows below
    "mass +10%": Disturbance(mass_scale=1.1),
    "mass -10%": Disturbance(mass_scale=0.9),
    "friction 0.6": Disturbance(friction=0.6),
    "friction 1.2": Disturbance(friction=1.2),
    "stiffness +20%": Disturbance(stiffness_scale=1.2),
    "stiffness -20%": Disturbance(stiffness_scale=0.8),
    "latency 1 cycle": Disturbance(latency=1),
    # The harder side of each: heavier, slipperier, softer, late.
    "all combined": Disturbance(
        mass_scale=1.1, friction=0.6, stiffness_scale=0.8, latency=1
    ),  # fmt: skip
}
SLOPES_DEG = (-4.0, -2.0, 2.0, 4.0)  # > 0 uphill
# The video (push.mp4): the (#21) side push, to the left then the right.
VIDEO_FILE = "push.mp4"
VIDEO_PUSH_NS = 1.5  # N*s over PUSH_DURATION, the first at SETTLE_S
VIDEO_PUSHES = ("left", "right")  # DIRECTIONS: to the robot's left (+y), then back
VIDEO_GAP_S = 2.0  # s from the first push's start to the second's
VIDEO_SECONDS = 8.0  # s of walk, or until VIDEO_AFTER_FALL_S after a fall
VIDEO_AFTER_FALL_S = 1.0
VIDEO_SIZE = (480, 360)  # px; software GL: about 0.15 s a frame on 2 busy cores
VIDEO_FPS = 25
# render.tracking_camera: in front of the robot, a little to its right (azimuth
# 180 looks back along -x), so a side push moves it across the picture.
VIDEO_CAMERA = {"distance": 1.8, "azimuth": 160.0, "elevation": -15.0}


def group_seed(seed: int, group: str) -> int:
    """The ``humanoid.starts`` seed of a group of the check (module docstring)."""
    ss = np.random.SeedSequence([CHECK_STREAM, int(seed), GROUPS.index(group)])
    return int(ss.generate_state(1)[0])


def gait_period(genes, cfg: humanoid.HumanoidConfig, seconds: float) -> float:
    """The open-loop gait period (s), module docstring; ``nan`` if the hip
    does not oscillate."""
    e = walk3d.env(cfg)
    t = walk3d.n_steps(max(seconds, 10.0))  # targets only: cheap
    q = walk3d.servo_targets(e, np.asarray(genes, np.float32)[None], t)[0, :, 2]
    q = q[len(q) // 5 :] - np.mean(q[len(q) // 5 :])  # past the oscillator's start
    up = np.flatnonzero((q[:-1] < 0) & (q[1:] >= 0))
    return float(np.mean(np.diff(up)) * walk3d.DT) if len(up) > 2 else float("nan")


def _summary(r: dict, n: int) -> dict:
    up = ~r["fell"]
    speed = r["forward_m"] / r["first_fall_s"]
    return {
        "walks": int(n),
        "stay_up": int(up.sum()),
        "survival": float(up.mean()),
        "first_fall_s_median": float(np.median(r["first_fall_s"])),
        "speed_up_median": float(np.median(speed[up])) if up.any() else None,
    }


def heading(obs: np.ndarray, cycles: int) -> float:
    """The robot's heading (rad, 0 along +x) over ``cycles`` control cycles of
    ``obs[T, 15]``: the direction normal to the mean right-to-left foot vector
    (a gait cycle's mean cancels the feet's fore-aft swing)."""
    d = np.mean(obs[:cycles, 8:10] - obs[:cycles, 11:13], axis=0)
    return float(np.arctan2(-d[0], d[1]))


def run_check(
    genes,
    fconfig: fterms.FitnessConfig | None = None,
    fb=None,
    seconds: float = 20.0,
    starts: int = 32,
    seed: int = 0,
    quick: bool = False,
    log=None,
) -> dict:
    """The check of a gait (module docstring): a JSON-able dict.

    Args:
      genes: the 53 gait genes.
      fconfig: the run's fitness config (joint reading, crossing rule).
      fb: its feedback (``feedback.FeedbackConfig``, evolved gains set) or None.
      seconds: each walk's length (s).
      starts: walks per group (pushes: ``starts // 4`` per phase, at least 1).
      seed: the check's seed (not the run's).
      quick: a smaller set (impulses 1 and 3 N*s; variations and slopes one
        each side), for tests.
      log: ``print``-like progress (None for quiet).
    """
    t0 = time.perf_counter()
    fconfig = fterms.default_config() if fconfig is None else fconfig
    cfg = fitness3d.env_config(fconfig)
    fb = fb if fb is not None and fb.on else None
    genes = np.asarray(genes, np.float32).reshape(-1)
    say = log or (lambda *_: None)
    impulses = (1.0, 3.0) if quick else IMPULSES
    variations = (
        {k: VARIATIONS[k] for k in ("none (same starts)", "mass +10%", "all combined")}
        if quick
        else VARIATIONS
    )
    slopes = (-4.0, 4.0) if quick else SLOPES_DEG

    def walks(n, noise, group, dists=None, obs_out=None):
        g = np.repeat(genes[None], n, 0)
        s = group_seed(seed, group)
        return walk3d.c_first_fall(
            g, seconds, cfg, noise, s, fb=fb, disturbances=dists, obs_out=obs_out,
            until_fall=obs_out is None,  # a kept walk (the video) walks on
        )

    out = {
        "physics": "MuJoCo C (float64), arms at 0"
        + (f", feedback {fb.describe()}" if fb is not None else ""),
        "seconds": float(seconds),
        "seed": int(seed),
        "quick": bool(quick),
        "check_stream": CHECK_STREAM,
    }
    say("cpgevo check: perturbed starts")
    out["starts"] = [
        {
            "joint_noise_rad": noise,
            **_summary(walks(starts, noise, f"starts_{i}"), starts),
        }  # fmt: skip
        for i, noise in enumerate(NOISES)
    ]

    period = gait_period(genes, cfg, seconds)
    out["gait_period_s"] = period
    per_phase = max(1, starts // PHASES)
    n_push = per_phase * PHASES
    settle = min(SETTLE_S, seconds / 4)
    cycle = period if np.isfinite(period) else 1.0
    phase_of = np.arange(n_push) % PHASES  # walk i: start i, phase i % 4
    push_at = settle + phase_of * cycle / PHASES
    out["pushes"] = {
        "duration_s": PUSH_DURATION,
        "push_start_s": sorted({round(float(t), 4) for t in push_at}),
        "walks_per_phase": per_phase,
    }
    for name, angle in DIRECTIONS.items():
        say(f"cpgevo check: {name} pushes")
        rows = []
        for imp in impulses:
            push = Disturbance(push=imp, push_angle=angle, push_duration=PUSH_DURATION)
            dists = [push.replace(push_start=float(t)) for t in push_at]
            r = walks(n_push, DISTURBED_NOISE, "disturbed", dists)
            by_phase = [int((~r["fell"][phase_of == p]).sum()) for p in range(PHASES)]
            rows.append({"impulse_Ns": imp, **_summary(r, n_push),
                         "stay_up_by_phase": by_phase})  # fmt: skip
        out["pushes"][name] = rows

    say("cpgevo check: model variations")
    out["variations"] = []
    for name, d in variations.items():
        r = walks(starts, DISTURBED_NOISE, "disturbed", d)
        out["variations"].append(
            {"name": name, "disturbance": _describe(d), **_summary(r, starts)}
        )
    say("cpgevo check: slopes")
    out["slopes"] = []
    for deg in slopes:
        d = Disturbance(slope=float(np.deg2rad(deg)))
        r = walks(starts, DISTURBED_NOISE, "disturbed", d)
        out["slopes"].append({"slope_deg": deg, **_summary(r, starts)})

    say("cpgevo check: straight walk from standing")
    obs = []
    r = walk3d.c_first_fall(genes[None], seconds, cfg, fb=fb, obs_out=obs)
    obs = obs[0][0]
    end = int(round(r["first_fall_s"][0] / walk3d.DT)) - 1
    x0 = humanoid.starts(walk3d.env(cfg).robot, 1)[0][0]
    fwd = float(obs[end, 0] - x0[0])
    lat = float(obs[end, 1] - x0[1])
    k = max(1, int(round(cycle / walk3d.DT)))
    h0 = heading(obs, 1)
    h1 = heading(obs[max(0, end + 1 - k) : end + 1], k)
    dist = float(np.hypot(fwd, lat))
    out["straight"] = {
        "seconds": float(r["first_fall_s"][0]),
        "fell": bool(r["fell"][0]),
        "forward_m": fwd,
        "forward_speed": fwd / float(r["first_fall_s"][0]),
        "lateral_drift_m": lat,
        "lateral_drift_pct": 100.0 * abs(lat) / dist if dist > 0 else None,
        "heading_change_deg": float(np.rad2deg(np.angle(np.exp(1j * (h1 - h0))))),
    }
    out["wall_s"] = time.perf_counter() - t0
    return out


def _describe(d: Disturbance) -> dict:
    """The fields of ``d`` that differ from no disturbance."""
    none = Disturbance()
    return {k: getattr(d, k) for k in d.__dataclass_fields__
            if getattr(d, k) != getattr(none, k)}  # fmt: skip


def _pct(s: dict) -> str:
    return f"{s['stay_up']}/{s['walks']} ({100 * s['survival']:.0f} %)"


def markdown(c: dict) -> str:
    """``check.md``: the check as tables."""
    lines = [
        f"# cpgevo check ({c['physics']}, {c['seconds']:g} s walks, seed {c['seed']})",
        "",
        "| disturbance | stay up | median first fall (s) | median speed up (m/s) |",
        "|---|---|---|---|",
    ]

    def row(name, s):
        sp = "-" if s["speed_up_median"] is None else f"{s['speed_up_median']:.3f}"
        return f"| {name} | {_pct(s)} | {s['first_fall_s_median']:.2f} | {sp} |"

    for s in c["starts"]:
        lines.append(row(f"start noise {s['joint_noise_rad']:g} rad", s))
    for name in DIRECTIONS:
        for s in c["pushes"][name]:
            lines.append(row(f"push {name} {s['impulse_Ns']:g} N*s", s))
    for s in c["variations"]:
        lines.append(row(s["name"], s))
    for s in c["slopes"]:
        lines.append(row(f"slope {s['slope_deg']:+g} deg", s))
    st = c["straight"]
    pct = st["lateral_drift_pct"]
    lines += [
        "",
        f"Pushes over {c['pushes']['duration_s']:g} s at "
        + ", ".join(f"{t:g}" for t in c["pushes"]["push_start_s"])
        + f" s (gait period {c['gait_period_s']:.3f} s), "
        f"{c['pushes']['walks_per_phase']} walks per phase.",
        "",
        "| straight walk from standing | |",
        "|---|---|",
        f"| time up (s) | {st['seconds']:.2f}{' (fell)' if st['fell'] else ''} |",
        f"| forward speed (m/s) | {st['forward_speed']:.3f} |",
        f"| lateral drift (m) | {st['lateral_drift_m']:+.3f}"
        + (f" ({pct:.1f} % of distance) |" if pct is not None else " |"),
        f"| heading change (deg) | {st['heading_change_deg']:+.1f} |",
        "",
    ]
    return "\n".join(lines)


def summary(c: dict) -> str:
    """A few printed lines of the check."""
    st = c["straight"]
    starts = ", ".join(f"{s['joint_noise_rad']:g} rad {_pct(s)}" for s in c["starts"])
    pushes = "; ".join(
        f"{name} "
        + " ".join(
            f"{s['impulse_Ns']:g}:{s['stay_up']}/{s['walks']}"
            for s in c["pushes"][name]
        )  # fmt: skip
        for name in DIRECTIONS
    )
    var = ", ".join(f"{s['name']} {s['stay_up']}/{s['walks']}" for s in c["variations"])
    slopes = ", ".join(
        f"{s['slope_deg']:+g} deg {s['stay_up']}/{s['walks']}" for s in c["slopes"]
    )
    return "\n".join([
        f"perturbed starts stay up: {starts}",
        f"pushes (N*s: up/walks): {pushes}",
        f"variations: {var}",
        f"slopes: {slopes}",
        f"from standing {st['seconds']:.1f} s{' (fell)' if st['fell'] else ''}: "
        f"{st['forward_speed']:.3f} m/s, lateral drift {st['lateral_drift_m']:+.3f} m, "
        f"heading {st['heading_change_deg']:+.1f} deg",
    ])  # fmt: skip


FILES = ("check.json", "check.md", "check.png")


def write(run_dir, c: dict) -> list[Path]:
    """``check.json``, ``check.md`` and ``check.png`` of check ``c`` in
    ``run_dir``; their paths."""
    from cpgevo.plots.check import plot_check

    run_dir = Path(run_dir)
    js, md, png = (run_dir / f for f in FILES)
    js.write_text(json.dumps(c, indent=1) + "\n")
    md.write_text(markdown(c))
    plot_check(c, png, title=f"cpgevo check: {run_dir.name}")
    return [js, md, png]


# -- the video -------------------------------------------------------------------


def video_pushes(seconds: float) -> tuple[Disturbance, ...]:
    """The video's two pushes (module docstring) in a walk of ``seconds``: the
    first at ``SETTLE_S`` (at most half the walk), the second ``VIDEO_GAP_S``
    later (at most a quarter of the walk, at least one push's duration)."""
    first = min(SETTLE_S, seconds / 2)
    gap = max(min(VIDEO_GAP_S, seconds / 4), PUSH_DURATION)
    return tuple(
        Disturbance(push=VIDEO_PUSH_NS, push_angle=DIRECTIONS[name],
                    push_start=first + k * gap, push_duration=PUSH_DURATION)
        for k, name in enumerate(VIDEO_PUSHES)
    )  # fmt: skip


def push_walk(
    genes,
    fconfig: fterms.FitnessConfig | None = None,
    fb=None,
    seconds: float = VIDEO_SECONDS,
    pushes: tuple[Disturbance, ...] | None = None,
) -> dict:
    """The video's walk in MuJoCo C (float64, arms at 0) from the standing
    start, one control cycle at a time (module docstring).

    Args:
      genes, fconfig, fb: as :func:`run_check` (``fb``: the closed loop).
      seconds: the walk's length (s); it ends ``VIDEO_AFTER_FALL_S`` after a
        first fall (``humanoid.fallen``).
      pushes: the pushes, by start time, each one's window before the next's
        (default :func:`video_pushes`; ``()`` for none).

    Returns:
      ``qpos`` [T, nq] (after each 0.01 s cycle), ``seconds`` walked,
      ``fell_s`` (the end of the cycle of the first fall, or None).
    """
    fconfig = fterms.default_config() if fconfig is None else fconfig
    cfg = fitness3d.env_config(fconfig)
    fb = fb if fb is not None and fb.on else None
    genes = np.asarray(genes, np.float32).reshape(-1)
    pushes = video_pushes(seconds) if pushes is None else tuple(pushes)
    e, cphys = walk3d.env(cfg), walk3d.c_physics(cfg)
    t = walk3d.n_steps(seconds)
    qpos0, qvel0 = humanoid.starts(e.robot, 1)
    if fb is None:
        targets = walk3d.servo_targets(e, genes[None], t)[0]
    else:
        # As c_first_fall's closed loop: the start enters JAX as float32.
        qpos0 = qpos0.astype(np.float32).astype(np.float64)
        cycle, osc_state = _feedback_cycle(genes, cfg, fb)
    state, senses = cphys.start(qpos0, qvel0)
    m, n_sub = cphys.model, cfg.n_substeps
    # The physics step after each push's last: a cycle is given the first
    # push not over before it starts, else the last (whose force is then 0:
    # a push is set, or cleared, before every physics step, so none lingers
    # in the state's xfrc_applied).
    ends = [sum(walk3d.push_steps(p, m.opt.timestep)[:2]) for p in pushes]
    nq, after = m.nq, int(round(VIDEO_AFTER_FALL_S / walk3d.DT))
    qpos, fell_at = [], None
    for k in range(t):
        if fb is None:
            q = targets[k]
        else:
            osc_state, q = cycle(osc_state, senses[0])
        on = [p for p, end in zip(pushes, ends, strict=True) if k * n_sub < end]
        dists = (on or pushes[-1:])[:1] or None
        state, obs, senses = cphys.step(state, np.asarray(q)[None], dists)
        qpos.append(state[0, 1 : 1 + nq].copy())
        if not np.all(np.isfinite(qpos[-1])):
            qpos.pop()  # nothing left to show
            fell_at = k if fell_at is None else fell_at
            break
        if fell_at is None and humanoid.fallen(
            obs[0, 4], obs[0, 2], np.all(np.isfinite(obs[0])), cfg
        ):
            fell_at = k
        if fell_at is not None and k - fell_at >= after:
            break
    return {
        "qpos": np.asarray(qpos),
        "seconds": len(qpos) * walk3d.DT,
        "fell_s": None if fell_at is None else (fell_at + 1) * walk3d.DT,
    }


def _feedback_cycle(genes, cfg: humanoid.HumanoidConfig, fb):
    """``(cycle, osc_state)``: ``cycle(osc_state, senses[9]) -> (osc_state,
    q[12])``, jitted, one cycle of ``walk3d.closed_loop``'s oscillator with
    feedback ``fb`` (``closed_loop`` returns no ``qpos``), and the start
    state. Compiled alone, not in ``closed_loop``'s scan, its float32 differs
    in the last digits (a few 1e-6 rad), so the walk follows the report's to
    within millimetres until a fall magnifies it."""
    e = walk3d.env(cfg)
    W, mu = genome.decode(jnp.asarray(genes))
    G = jnp.asarray(feedback.matrix(fb, e.robot, cfg.reading))
    osc = e.osc_params

    @jax.jit
    def cycle(s, senses):
        return walk3d.feedback_step(osc, cfg.reading, e.feet, W, mu, G, s, senses)

    return cycle, oscillator.default_state()


def push_video(
    run_dir,
    c: dict,
    genes,
    fconfig: fterms.FitnessConfig | None = None,
    fb=None,
    seconds: float = VIDEO_SECONDS,
    size: tuple[int, int] = VIDEO_SIZE,
    fps: int = VIDEO_FPS,
) -> dict:
    """``push.mp4`` (GIF if the MP4 writer fails) of :func:`push_walk` in
    ``run_dir``, after the report: its fields are added to check ``c`` and
    ``check.json`` is written again. The fields: ``video`` (the file's name
    in ``run_dir``) or ``video_error`` (one line: no OpenGL here, or no
    writer), and ``video_walk`` (pushes, seconds walked, first fall)."""
    from cpgevo.body import render

    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    fconfig = fterms.default_config() if fconfig is None else fconfig
    pushes = video_pushes(seconds)
    walk = push_walk(genes, fconfig, fb, seconds, pushes)
    fields = {
        "video_walk": {
            "pushes": [
                {
                    "direction": name,
                    "impulse_Ns": p.push,
                    "start_s": p.push_start,
                    "duration_s": p.push_duration,
                }
                for name, p in zip(VIDEO_PUSHES, pushes, strict=True)
            ],
            "seconds": walk["seconds"],
            "fell_s": walk["fell_s"],
            "size": list(size),
            "fps": fps,
        }
    }
    # The physics model itself (floor, options), copied: render sizes its
    # offscreen buffer on the model.
    model = copy.copy(walk3d.env(fitness3d.env_config(fconfig)).mj_model)
    try:
        path = render.render_rollout(
            model, walk["qpos"], run_dir / VIDEO_FILE, dt=walk3d.DT, fps=fps,
            width=size[0], height=size[1],
            camera=render.tracking_camera(model, **VIDEO_CAMERA),
        )  # fmt: skip
    except (CpgevoError, OSError, RuntimeError, ValueError, ImportError) as err:
        # render.py turns a GL failure into one CpgevoError line; the rest
        # are the GIF writer's, after the MP4 writer failed.
        line = str(err).strip().splitlines()[0] if str(err).strip() else ""
        fields["video_error"] = line or type(err).__name__
    else:
        fields["video"] = path.name
    fields["video_walk"]["wall_s"] = time.perf_counter() - t0
    for key in ("video", "video_error"):
        c.pop(key, None)
    c.update(fields)
    (run_dir / FILES[0]).write_text(json.dumps(c, indent=1) + "\n")
    return fields


def describe_video(c: dict, run_dir) -> str | None:
    """The printed line about the video of check ``c`` (None if not tried)."""
    w = c.get("video_walk")
    if w is None:
        return None
    if "video" not in c:
        return f"video: skipped ({c.get('video_error')})"
    # A walk that falls ends VIDEO_AFTER_FALL_S later: maybe before a push.
    pushes = ", ".join(
        f"{p['direction']} at {p['start_s']:g} s"
        for p in w["pushes"] if p["start_s"] < w["seconds"]
    )  # fmt: skip
    fall = f"falls at {w['fell_s']:.2f} s" if w["fell_s"] is not None else "stays up"
    return (
        f"video: {Path(run_dir) / c['video']} ({w['seconds']:.1f} s; "
        f"{w['pushes'][0]['impulse_Ns']:g} N*s pushes {pushes or 'none'}; {fall})"
    )
