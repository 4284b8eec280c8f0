"""The 3-D fitness: a genome's walk on the humanoid, from K perturbed starts.

**Beyond the paper** (its GA evolves on the planar walker only; the ``paper``
preset keeps ``[physics] kind = "planar"``). With ``kind = "3d"`` the run's
evaluator is :func:`evaluator`, the same signature as ``fitness.evaluate``
(genes -> fitness, terms), so the SSGA, the driver, checkpoints, resume,
sweeps and sharding are unchanged.

One evaluation of N genomes::

    genes[N, 53] -> servo targets [N, T, 12]        (JAX: cpgevo.cpg.controller)
    x K starts (start 0 nominal, the others perturbed) -> [N*K] robots
    physics, arms at 0                               (MuJoCo C or MJX-JAX)
        -> per control step: trunk, CoM, both soles, uprightness  [N*K, T, 15]
    score each walk (JAX), aggregate over the K starts -> fitness[N], terms[N, 9]

The walks are ``cpgevo.body.walk3d``'s. Physics (``impl``): ``"c"`` is MuJoCo C
(float64) called from inside the jitted program with ``jax.pure_callback``:
the oscillator and the fitness stay in JAX, the rollout is one host call per
evaluation (the paper's oscillator is open-loop: its targets do not depend on
the body). With sensory feedback (``physics.feedback``, beyond the paper;
its evolved gains are genes 53.., ``genes[N, 53 + E]``) the walks are closed
loop: oscillator and physics alternate every control cycle
(``walk3d.closed_loop``). ``"mjx"`` is MJX (float32) in the same program,
vmapped. ``"auto"`` picks C on a CPU backend (5-11x faster there,
docs/benchmarks.md) and MJX on an accelerator. Both step the one model
(``humanoid.HumanoidEnv.make_mj_model``) with its options,
so a gait scored here is what ``humanoid.HumanoidEnv`` and
``walk3d.c_first_fall`` run.

A walk ends at its first fall (``humanoid.fallen``: tilt, height, non-finite;
the starts are ``humanoid.starts``'): nothing after
it is scored, and in MuJoCo C nothing after it is simulated either (an
open-loop walk stops within ``walk3d.FALL_CHUNK`` cycles of it, a closed-loop
one at the next cycle: the same score). Per walk::

    f = Eq. (13)'s terms and the ZMP term, measured in 3-D, over the scored
        steps before the fall (``fitness.combine`` with the run's weights)
      + fall_weight * (1 - t_fall / (2 S))   if it falls (0 for a walk that stays up)
      + progress_weight * (1 - clip(x_fwd / (d_v S), -1, 1))

``t_fall`` is the time of the first fall, ``x_fwd`` the trunk's forward
progress up to it. Survival dominates (weight 1 against terms of a few
hundredths): any fall costs at least half the weight, an earlier one more
(a plain ``1 - t_fall / S`` let a late fall in one start of K cost less than
a little more speed: measured, docs/results.md); then walking forward at d_v,
then the paper's gait quality. The genome's fitness is the mean over the K
starts (``aggregate = "worst"`` takes the maximum).

The K starts are drawn once per run from its seed (common random numbers): a
genome keeps its fitness, so the steady-state GA's elitism is not fooled by a
lucky draw that would otherwise stay in the population forever, and a resumed
run is the same run. With ``physics.redraw_every = R`` the draw changes every
R generations (the evaluator's ``draw``, traced: one program for every draw;
the driver walks the whole population again on each new draw, so within a
block every genome is scored on the same starts). Robustness to starts not
seen in evolution is checked separately (``check_walk``; in MJX
``walk3d.robustness``, docs/results.md; pushes, model errors and slopes:
``cpgevo.body.check``). With ``[physics]`` disturbances (``push_impulse``,
...) each start k > 0 also walks with its own ``walk3d.Disturbance``, drawn
with the starts (:func:`disturbances`).

3-D measurements (docs/decisions.md, "Beyond the paper"): support is the lower
sole, switching when it rises ``SUPPORT_SWITCH_HEIGHT`` above the other; a
step's length is the forward distance between successive supports; its
height the swing sole's highest point while the trunk is behind it (Eq. 10);
CoM offsets from the support sole's centre (both planes); the ZMP is the
walker's cart-table ZMP of the measured CoM against axis-aligned soles.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cpgevo.body import feedback, humanoid, steer, walk3d
from cpgevo.body.physics import PhysicsConfig, resolve_impl, term_names
from cpgevo.cpg import command, genome
from cpgevo.cpg.controller import Controller
from cpgevo.cpg.oscillator import CONTROL_PERIOD_S
from cpgevo.errors import ConfigError
from cpgevo.measure import terms as fterms
from cpgevo.measure import zmp as zmp_model

DT = CONTROL_PERIOD_S
SUPPORT_SWITCH_HEIGHT = 0.003  # m: support passes when its sole rises this much


def env_config(fitness_config: fterms.FitnessConfig) -> humanoid.HumanoidConfig:
    """The humanoid settings of a 3-D evaluation: the run's robot and its
    physics options (the model's own ``<option>`` where the run sets none,
    ``humanoid.HumanoidConfig.resolved``), the run's joint reading and
    crossing rule, no reset (a walk ends at its first fall)."""
    f = fitness_config
    return humanoid.default_config().replace(
        model_path=f.model or None,
        joint_map=f.joint_map or None,
        timestep=f.timestep or None,
        iterations=f.iterations or None,
        ls_iterations=f.ls_iterations or None,
        reading=fitness_config.reading,
        foot_clearance=fitness_config.foot_clearance,
        reset_on_fall=False,
    )


# -- starts -----------------------------------------------------------------------


def starts(physics: PhysicsConfig, seed: int, robot,
           draw: int = 0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The K start states of a run: ``qpos[K, nq]`` and ``qvel[K, nv]``
    (``humanoid.starts``, the ``"run"`` stream; ``draw`` > 0: the run's
    draw of that number, ``physics.redraw_every``).

    Start 0 is the ``stand`` keyframe at rest; starts 1..K-1 add
    ``joint_noise`` rad of Gaussian noise to every leg and arm joint and
    ``push`` m/s to the trunk's horizontal velocity, drawn from the run's
    ``seed`` (the same K starts for every evaluation of the run).
    """
    return humanoid.starts(robot, physics.starts, physics.joint_noise,
                           physics.push, seed, stream="run", draw=draw)  # fmt: skip


DISTURBANCE_STREAM = 0xD157  # with a run's seed: its starts' disturbances


@functools.lru_cache(maxsize=64)
def disturbances(physics: PhysicsConfig, seed: int, draw: int = 0) -> tuple | None:
    """The K starts' ``walk3d.Disturbance`` of a run (``[physics]``
    ``push_impulse``, ...), None without any: start 0 stays the nominal
    walk; start k draws, from one NumPy stream ``[DISTURBANCE_STREAM, seed]``
    (``[DISTURBANCE_STREAM, seed, draw]`` for a draw > 0)
    (the same K for every evaluation of the run, like the starts), in this
    order: the push's impulse, direction, start; mass, friction and stiffness
    scales; latency; slope (each drawn whether used or not, so one setting
    does not move another's numbers). Its IMU noise stream is ``[seed, k]``
    (``[seed, k, draw]``).
    """
    if not physics.disturbed:
        return None
    extra = [draw] * (draw > 0)
    rng = np.random.default_rng([DISTURBANCE_STREAM, seed] + extra)
    k = physics.starts
    u = rng.random((k, 8))
    lo, hi = physics.push_window
    out = [walk3d.NO_DISTURBANCE]
    for i in range(1, k):
        a = u[i]
        out.append(walk3d.Disturbance(
            push=physics.push_impulse * a[0],
            push_angle=push_angle(physics.push_directions, a[1]),
            push_start=lo + (hi - lo) * a[2],
            mass_scale=1 + physics.mass_range * (2 * a[3] - 1),
            friction=(1 + physics.friction_range * (2 * a[4] - 1)
                      if physics.friction_range > 0 else None),
            stiffness_scale=1 + physics.stiffness_range * (2 * a[5] - 1),
            latency=int(np.floor(a[6] * (physics.latency + 1))),
            slope=physics.slope * (2 * a[7] - 1),
            imu_noise=physics.imu_noise,
            noise_seed=int(
                np.random.SeedSequence([seed, i] + extra).generate_state(1)[0]
            ),
        ))  # fmt: skip
    return tuple(out)


def push_angle(directions: str, u: float) -> float:
    """A push's direction (rad, 0 forward, pi / 2 to the left) from a uniform
    draw ``u`` in [0, 1): uniform over the circle (``"any"``), or within
    pi / 4 of the left (``u < 0.5``) or the right side (``"sides"``)."""
    if directions == "any":
        return 2 * np.pi * u
    side = np.pi / 2 if u < 0.5 else -np.pi / 2
    return side + np.pi / 2 * ((2 * u) % 1.0 - 0.5)


# -- scoring --------------------------------------------------------------------------


def score_walk(obs, params: fterms.FitnessParams, fconfig, physics: PhysicsConfig,
               env_cfg: humanoid.HumanoidConfig, robot, cmd=None):  # fmt: skip
    """One walk's fitness and terms ``[9]`` from its observations
    ``obs[T, 15]`` (module docstring); a steering run's walk (``cmd[T, 2]``,
    its commands) scores its tracking (``steer.tracking``) in place of the
    progress term, and has two more terms."""
    n = obs.shape[0]
    half = jnp.asarray(robot.foot_half_size, jnp.float32)
    sole_drop = jnp.array([0.0, 0.0, half[2]], jnp.float32)
    finite = jnp.all(jnp.isfinite(obs), axis=-1)
    fell = humanoid.fallen(obs[:, 4], obs[:, 2], finite, env_cfg)
    first = jnp.where(jnp.any(fell), jnp.argmax(fell), n)  # index of the fall
    t_fall = jnp.minimum(first + 1, n).astype(jnp.float32) * DT
    t_fall = jnp.where(first < n, t_fall, n * DT)
    obs = jnp.where(finite[:, None], obs, 0.0)
    x0 = obs[0, 0] - obs[0, 3] * DT  # the start (before the first cycle)
    end = jnp.minimum(first, n - 1)
    forward = obs[end, 0] - x0
    omega = fconfig.walk.omega  # the walker's CoM filter
    ds_height = fconfig.double_support_height

    def soles(o):
        return o[8:11] - sole_drop, o[11:14] - sole_drop

    left0, right0 = soles(obs[0])
    support0 = jnp.where(right0[2] < left0[2], 1, 0)
    anchor0 = jnp.where(support0 == 1, right0, left0)

    def body(carry, inp):
        support, anchor, com_f, acc = carry
        o, t = inp
        left, right = soles(o)
        sup_pos = jnp.where(support == 1, right, left)
        oth_pos = jnp.where(support == 1, left, right)
        switched = sup_pos[2] - oth_pos[2] > SUPPORT_SWITCH_HEIGHT
        support = jnp.where(switched, 1 - support, support)
        new_anchor = jnp.where(switched, oth_pos, sup_pos)
        swing = jnp.where(switched, sup_pos, oth_pos)
        step_length = jnp.where(switched, new_anchor[0] - anchor[0], 0.0)
        com = o[5:8]
        wobs = fterms.WalkerObs(
            trunk=o[0:3], com=com, support=support, anchor=new_anchor, swing=swing,
            swing_ankle=swing, speed=o[3], switched=switched,
            step_length=step_length, penetration=jnp.zeros((), jnp.float32),
        )  # fmt: skip
        com_f, cacc = zmp_model.com_filter_step(com_f, com, omega)
        p = zmp_model.zmp(com_f.pos, cacc)
        double = swing[2] <= ds_height
        outside = zmp_model.distance_outside_support(
            p, new_anchor[:2], swing[:2], double, half[:2]
        )
        scored = (t < first) & (t >= fconfig.warmup_steps)
        acc = fterms.accumulate(acc, wobs, outside, params, scored, fconfig)
        return (support, new_anchor, com_f, acc), scored

    carry0 = (support0, anchor0, zmp_model.com_filter_init(obs[0, 5:8]),
              fterms.init_sums())  # fmt: skip
    (_, _, _, acc), scored = jax.lax.scan(body, carry0, (obs, jnp.arange(n)))
    n_scored = jnp.sum(scored).astype(jnp.float32)
    terms6 = fterms.terms_from(acc, params, jnp.maximum(n_scored, 1.0))
    # No scored step (a fall within the warm-up): the terms of not walking.
    none = jnp.stack([params.desired_speed, params.desired_step_length,
                      0.0, 0.0, 0.0, 0.0]).astype(jnp.float32)  # fmt: skip
    terms6 = jnp.where(n_scored > 0, terms6, none)
    horizon = jnp.float32(n * DT)
    f = fterms.combine(terms6, params.weights) + physics.fall_weight * jnp.where(
        first < n, 1.0 - 0.5 * t_fall / horizon, 0.0
    )
    extra = [t_fall, forward / horizon, (first >= n).astype(jnp.float32)]
    if cmd is None:
        progress = jnp.clip(forward / (params.desired_speed * horizon), -1.0, 1.0)
        f = f + physics.progress_weight * (1.0 - progress)
    else:
        err, ev, ew = steer.tracking(obs, cmd, first, physics)
        f = f + physics.command_weight * err
        extra += [ev, ew]
    return f, jnp.concatenate([terms6, jnp.stack(extra)])


# -- the evaluator -----------------------------------------------------------------


@functools.lru_cache(maxsize=32)
def evaluator(physics: PhysicsConfig, seed: int):
    """The 3-D evaluator of a run: ``(genes[N, G], fparams, fitness_config,
    osc) -> (fitness[N], terms[N, 9])``, jit- and vmap-able, the same object
    for the same arguments (so the driver's compiled chunks are reused).

    ``G`` is 53, plus one per evolved gain of ``physics.feedback``; with
    feedback the walks run closed-loop (``walk3d.closed_loop``). A steering
    run (``physics.commands``) has 4 command gains last, and each walk
    follows its schedule (``steer.schedules``; open loop without feedback).

    ``evaluate(..., draw=d)``, ``d`` an int32 (traced), walks draw ``d`` of
    the starts and disturbances (``physics.redraw_every``); without it (or
    with ``redraw_every = 0``) the run's one draw, as constants."""
    if not physics.three_d:
        raise ConfigError("fitness3d.evaluator needs physics.kind = '3d'")

    impl = resolve_impl(physics.impl)
    fb = physics.feedback_config
    dists = disturbances(physics, seed)

    def evaluate(genes, fparams, fconfig, osc, draw=None):
        env_cfg = env_config(fconfig)
        with jax.ensure_compile_time_eval():  # built once, outside any trace
            env = walk3d.env(env_cfg)
            cphys = walk3d.c_physics(env_cfg) if impl == "c" else None
        robot = env.robot
        n, k, t = genes.shape[0], physics.starts, physics.n_steps
        drawn = draw is not None and physics.redraw_every > 0
        if drawn:
            qpos_k, qvel_k = drawn_starts(physics, seed, robot, draw)
        else:
            qpos_k, qvel_k = starts(physics, seed, robot)
        finite_genes = jnp.all(jnp.isfinite(genes), axis=-1)
        genes = jnp.where(finite_genes[:, None], genes, 0.0)
        qpos0 = jnp.tile(jnp.asarray(qpos_k, jnp.float32), (n, 1))
        qvel0 = jnp.tile(jnp.asarray(qvel_k, jnp.float32), (n, 1))
        # Walk i of the genome-major rows takes disturbance i % K.
        rows, extra = (None if dists is None else dists * n), {}
        if drawn and physics.disturbed:  # draw -> its K disturbances, on the host
            rows = functools.partial(disturbances, physics, seed)
            extra = {"draw": draw}
        cmds, steering = None, {}
        if physics.commands:  # [N*K, T, 2], genome-major like the starts
            per_start = (steer.drawn_schedules(physics, seed, draw) if drawn
                         else jnp.asarray(steer.schedules(physics, seed)))  # fmt: skip
            cmds = jnp.tile(per_start, (n, 1, 1))
            K = command.gains(genes)
            steering = {"K": jnp.repeat(K, k, axis=0), "commands": cmds,
                        "v_ref": physics.command_v_ref}
        if fb.on:
            gait = genes[:, : genes.shape[1] - physics.n_command_genes]
            W, mu, G = feedback_genome(gait, fb, robot, fconfig.reading)
            W, mu, G = (jnp.repeat(x, k, axis=0) for x in (W, mu, G))
            obs = walk3d.closed_loop(impl, env_cfg, W, mu, G, qpos0, qvel0, t, osc,
                                     rows, max_latency=physics.latency,
                                     until_fall=True, **extra,
                                     **steering)  # fmt: skip
        else:
            legs = Controller(osc=osc, reading=fconfig.reading, feet=env.feet)
            if physics.commands:
                targets = steer.rollout_genes(legs, genes, per_start,
                                              physics.command_v_ref)
                targets = targets.reshape((n * k, t, 12))
            else:
                targets = legs.rollout_genes(genes, t)
                targets = jnp.repeat(targets, k, axis=0)  # [N*K, T, 12], genome-major
            if impl == "c":
                # A walk is scored up to its first fall: the physics stops
                # there (the same fitness to the bit, the fallen walks' rest
                # not simulated).
                obs = walk3d.observe_c(cphys, qpos0, qvel0, targets, rows, **extra,
                                       until_fall=True)  # fmt: skip
            else:
                obs = walk3d.observe_mjx(env, qpos0, qvel0, targets, rows, **extra)
        f, terms = jax.vmap(
            lambda o, c: score_walk(o, fparams, fconfig, physics, env_cfg, robot, c)
        )(obs, cmds)
        f, terms = f.reshape(n, k), terms.reshape(n, k, -1)
        fit = jnp.mean(f, axis=1) if physics.aggregate == "mean" else jnp.max(f, 1)
        terms = jnp.mean(terms, axis=1)
        valid = finite_genes & jnp.isfinite(fit) & jnp.all(jnp.isfinite(terms), -1)
        fit = jnp.where(valid, fit, fterms.WORST_FITNESS)
        return fit.astype(jnp.float32), jnp.where(valid[:, None], terms, 0.0)

    return evaluate


def drawn_starts(physics: PhysicsConfig, seed: int, robot, draw):
    """:func:`starts` of a traced ``draw`` (float32, from a host callback)."""
    nq, nv = robot.mj_model.nq, robot.mj_model.nv
    k = physics.starts

    def host(d):
        q, v = starts(physics, seed, robot, walk3d.draw_of(d))
        lead = np.shape(d)
        return tuple(np.broadcast_to(x.astype(np.float32), lead + x.shape).copy()
                     for x in (q, v))  # fmt: skip

    shapes = (jax.ShapeDtypeStruct((k, nq), jnp.float32),
              jax.ShapeDtypeStruct((k, nv), jnp.float32))  # fmt: skip
    return jax.pure_callback(host, shapes, draw, vmap_method="broadcast_all")


def feedback_genome(genes, fb: feedback.FeedbackConfig, robot, reading: str):
    """``genes[N, 53 + E]`` -> ``W[N, 12, 12]``, ``mu[N, 3]`` and the feedback
    matrices ``G[N, 12, 5]``: the fixed terms' plus each evolved gain (genes
    53.., clipped at 0) times its term's unit matrix (``feedback.matrices``)."""
    with jax.ensure_compile_time_eval():  # from the legs' kinematics, once
        fixed, units = feedback.matrices(fb, robot, reading)
    W, mu = genome.decode(genes[:, : genome.N_GENES])
    gains = jnp.maximum(genes[:, genome.N_GENES :], 0.0)
    G = jnp.asarray(fixed)[None] + jnp.einsum("ne,eij->nij", gains, jnp.asarray(units))
    return W, mu, G


def walk_metrics(genes, physics: PhysicsConfig, fconfig=None, params=None,
                 seed: int = 0, osc=None) -> dict:  # fmt: skip
    """Host-side convenience: the evaluator on ``genes[N, 53]`` (jitted),
    returning ``{"fitness": [N], name: [N] for each term}``."""
    from cpgevo.cpg import oscillator

    fconfig = fterms.default_config() if fconfig is None else fconfig
    params = fterms.default_params() if params is None else params
    osc = oscillator.default_params() if osc is None else osc
    ev = evaluator(physics, seed)
    fit, terms = jax.jit(lambda g: ev(g, params, fconfig, osc))(
        jnp.asarray(np.atleast_2d(genes), jnp.float32)
    )
    out = {"fitness": np.asarray(fit)}
    out.update({n: np.asarray(terms[:, i]) for i, n in enumerate(term_names(physics))})
    return out


# -- the check of a result ---------------------------------------------------------


def check_walk(
    genes,
    fconfig: fterms.FitnessConfig | None = None,
    standing_s: float = 10.0,
    perturbed_s: float = 20.0,
    n_perturbed: int = 32,
    noise: float = 0.02,
    seed: int = 1,
    fb: feedback.FeedbackConfig | None = None,
) -> dict:
    """Does ``genes`` walk in MuJoCo C (float64), arms at 0, with the servo
    targets the evaluator computes (``walk3d.c_first_fall``)? From the standing
    start for ``standing_s``, and from ``n_perturbed`` starts with ``noise``
    rad on every joint (a NumPy stream per start from ``seed``, not the
    run's own starts) for ``perturbed_s``. Speeds are forward progress over
    the time up (m/s). With feedback ``fb`` (every gain set) the walks run
    closed-loop in MuJoCo C (``walk3d.closed_loop``) from the same starts;
    ``genes`` are then the 53 of the gait."""
    fconfig = fterms.default_config() if fconfig is None else fconfig
    cfg = env_config(fconfig)
    genes = np.asarray(genes, np.float32).reshape(1, -1)
    fb = fb if fb is not None and fb.on else None  # None: the open loop
    stand = walk3d.c_first_fall(genes, standing_s, cfg, fb=fb, until_fall=True)
    pert = walk3d.c_first_fall(np.repeat(genes, n_perturbed, 0), perturbed_s, cfg,
                               noise, seed, fb=fb, until_fall=True)  # fmt: skip
    up = ~pert["fell"]
    speed = pert["forward_m"] / pert["first_fall_s"]
    return {
        "physics": "MuJoCo C (float64), arms at 0"
        + (f", feedback {fb.describe()}" if fb is not None else ""),
        "standing": {
            "seconds": standing_s,
            "first_fall_s": float(stand["first_fall_s"][0]),
            "fell": bool(stand["fell"][0]),
            "forward_speed": float(stand["forward_m"][0] / stand["first_fall_s"][0]),
        },
        "perturbed": {
            "seconds": perturbed_s,
            "starts": n_perturbed,
            "joint_noise_rad": noise,
            "seed": seed,
            "stay_up": int(up.sum()),
            "first_fall_s": pert["first_fall_s"].tolist(),
            "forward_speed": speed.tolist(),
            "speed_up_min": float(speed[up].min()) if up.any() else None,
            "speed_up_median": float(np.median(speed[up])) if up.any() else None,
        },
    }
