"""Screening: does a gait that the planar walker likes stand up in 3-D?

**Beyond the paper.** The paper evolves on the planar walker and reports the
3-D robot for its one gait; this module asks the question for many genomes at
once, and measures how well the 2-D fitness predicts 3-D survival:

1. candidates: the ``best.json`` of run folders (a sweep's members too), the
   top-K of their checkpointed final populations, genes files, the paper's
   Table IV, and random genomes that walk forward on the walker;
2. each walks on the 3-D robot with the arms held at 0 from the standing
   start, in MJX (float32, one vmapped rollout; a fallen robot is put back
   and the gait goes on, so ``falls`` counts them all) and in MuJoCo C
   (float64, the same model, options and controller, stopped at the first
   fall), the servo targets of the same oscillator, joint reading and
   crossing rule as the walker;
3. rows: the 2-D fitness and its six terms under the paper's weights and
   under the stable weights (``fitness.STABLE_WEIGHTS``), the 3-D time to the
   first fall, falls, forward distance before the first fall; and the
   Spearman rank correlation of 2-D goodness (``-fitness``) with the time to
   the first fall, for each physics and each weighting.

``cpgevo screen`` runs it and writes ``screening.json`` and ``screening.md``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cpgevo import checkpoint, fitness, genome, humanoid, oscillator, walker2d
from cpgevo.controller import Controller
from cpgevo.errors import ConfigError, InputFileError, MissingPathError

DT = oscillator.CONTROL_PERIOD_S
PHYSICS = ("mjx", "c")


# -- candidates ----------------------------------------------------------------


def _population(run_dir: Path):
    """``[(member_name, genes[N, G], fitness[N])]`` of the newest checkpoint."""
    ck = run_dir / "checkpoints"
    if not ck.is_dir():
        return []
    _, tree, _, _ = checkpoint.restore(ck)
    genes, fit = np.asarray(tree["genes"]), np.asarray(tree["fitness"])
    if genes.ndim == 2:
        return [("", genes, fit)]
    names = [str(i) for i in range(genes.shape[0])]
    cfg = run_dir / "config.json"
    if cfg.is_file():  # a sweep: members in config order
        runs = json.loads(cfg.read_text()).get("runs", [])
        if len(runs) == genes.shape[0]:
            names = [r.get("name", str(i)) for i, r in enumerate(runs)]
    return [(names[i], genes[i], fit[i]) for i in range(genes.shape[0])]


def check_sources(run_dirs=(), genes_files=()) -> None:
    """One-line errors for missing or unusable sources, before any work."""
    for rd in map(Path, run_dirs):
        if not rd.is_dir():
            raise MissingPathError(f"run folder not found: {rd}")
        has_best = (rd / "best.json").is_file() or any(rd.glob("runs/*/best.json"))
        if not (has_best or (rd / "checkpoints").is_dir()):
            raise InputFileError(f"{rd}: no best.json and no checkpoints: not a run")
    for gf in genes_files:
        genome.load_genes(gf)


def collect_candidates(
    run_dirs=(), genes_files=(), top_k: int = 8, paper: bool = True, min_dist=1e-3
) -> list[dict]:
    """``[{"label", "source", "genes"}]``, duplicates (max |gene difference|
    below ``min_dist``) dropped.

    From each run folder: ``best.json`` (a sweep's per-member ``*/best.json``
    too) and the ``top_k`` of every checkpointed population by its stored 2-D
    fitness.
    """
    out: list[dict] = []

    def add(label, source, genes):
        genes = np.asarray(genes, np.float32)
        if genes.shape != (genome.N_GENES,) or not np.all(np.isfinite(genes)):
            return
        for c in out:
            if np.max(np.abs(c["genes"] - genes)) < min_dist:
                return
        out.append({"label": label, "source": source, "genes": genes})

    for rd in map(Path, run_dirs):
        for best in sorted([rd / "best.json", *rd.glob("runs/*/best.json")]):
            if best.is_file():
                member = best.parent.name if best.parent != rd else ""
                label = f"{rd.name}/{member}" if member else rd.name
                add(f"{label}:best", str(best), genome.load_genes(best))
        for name, genes, fit in _population(rd) if top_k else ():
            order = np.argsort(np.where(np.isfinite(fit), fit, np.inf))
            taken = 0
            for rank, i in enumerate(order):
                if taken >= top_k:
                    break
                n0 = len(out)
                label = f"{rd.name}{'/' + name if name else ''}:pop#{rank}"
                add(label, str(rd / "checkpoints"), genes[i])
                taken += len(out) > n0
    for gf in map(Path, genes_files):
        add(gf.stem, str(gf), genome.load_genes(gf))
    if paper:
        add("paper Table IV", "genome.paper_genome()", genome.paper_genome())
    return out


def random_walkers(
    n: int, seed: int = 0, min_forward: float = 0.1, config=None
) -> list[dict]:
    """Of ``n`` genomes drawn uniformly in the bounds, those that walk at
    least ``min_forward`` m forward in the scored part of a walk."""
    config = fitness.default_config() if config is None else config
    genes = genome.sample(jax.random.key(seed), n)
    fwd = np.asarray(forward_distance(genes, config))
    keep = np.flatnonzero(fwd >= min_forward)
    return [
        {
            "label": f"random#{i}",
            "source": f"genome.sample(seed={seed})",
            "genes": np.asarray(genes[i]),
        }  # fmt: skip
        for i in keep
    ]


def forward_distance(genes, config=None) -> np.ndarray:
    """Forward trunk distance (m) on the walker over the scored steps,
    ``[N]``, for ``genes[N, 53]``."""
    config = fitness.default_config() if config is None else config
    return np.asarray(_forward_jit(jnp.asarray(genes, jnp.float32), config))


def _forward(genes, config):
    geom = walker2d.geometry()
    osc = oscillator.default_params()
    walk = config.walk

    def one(g):
        W, mu = genome.decode(g)

        def body(carry, _):
            carry, out = walker2d.walk_step(geom, walk, osc, W, mu, carry)
            return carry, out.obs.trunk[0]

        n = config.warmup_steps + config.n_steps
        _, x = jax.lax.scan(body, walker2d.walk_start(geom, walk, mu), None, length=n)
        start = x[config.warmup_steps - 1] if config.warmup_steps else 0.0
        return x[-1] - start

    return jax.vmap(one)(genes)


_forward_jit = jax.jit(_forward, static_argnums=(1,))


# -- 3-D: MJX --------------------------------------------------------------------


def make_evaluator(
    seconds: float,
    env_config: humanoid.HumanoidConfig | None = None,
    keyed: bool = False,
):
    """A jitted ``f(genes[B, 53]) -> metrics`` of B robots walking ``seconds``
    in MJX, and the simulated seconds.

    Arms held at 0; the env resets a fallen robot and the gait goes on, so
    ``falls`` counts every fall. Metrics per robot: ``falls``,
    ``first_fall_s`` (``seconds`` if none), ``mean_time_to_fall_s`` (time of the
    last fall / falls; ``seconds`` if none), ``distance_m`` (root x travelled,
    summed over resets, as ``humanoid.rollout``), ``forward_m`` (root x at the
    first fall, or at the end, minus the start), ``lateral_m`` (|y| there).
    The whole batch is one ``lax.scan`` of ``env.step``, vmapped.

    ``keyed``: ``f(genes, keys)`` with a reset key per robot (for
    ``env_config.init_noise > 0``); otherwise every robot resets with key 0.
    """
    env = humanoid.HumanoidEnv(env_config)
    n = _n_steps(seconds)
    t_end = jnp.float32(n * DT)

    def one(genes, key):
        s0 = env.reset(key, genes)
        p0 = s0.data.qpos[:3]

        def body(c, _):
            s, acc = c
            x_before = s.data.qpos[0]
            s = env.step(s, jnp.zeros(4, jnp.float32))
            m = s.metrics
            fell = m["fell"]
            first = fell & (acc["falls"] == 0)
            up = acc["falls"] == 0
            acc = {
                "falls": acc["falls"] + fell.astype(jnp.int32),
                "first_fall_s": jnp.where(first, s.time, acc["first_fall_s"]),
                "last_fall_s": jnp.where(fell, s.time, acc["last_fall_s"]),
                "distance_m": acc["distance_m"] + (m["torso_pos"][0] - x_before),
                # Where the robot was before its first fall (the falling step
                # itself included: its metrics precede the reset).
                "pos_up": jnp.where(up, m["torso_pos"], acc["pos_up"]),
            }
            return (s, acc), None

        acc0 = {
            "falls": jnp.zeros((), jnp.int32),
            "first_fall_s": t_end,
            "last_fall_s": jnp.zeros((), jnp.float32),
            "distance_m": jnp.zeros((), jnp.float32),
            "pos_up": s0.metrics["torso_pos"],
        }
        (_, acc), _ = jax.lax.scan(body, (s0, acc0), None, length=n)
        falls = acc["falls"]
        return {
            "falls": falls,
            "first_fall_s": acc["first_fall_s"],
            "mean_time_to_fall_s": jnp.where(
                falls > 0, acc["last_fall_s"] / jnp.maximum(falls, 1), t_end
            ),
            "distance_m": acc["distance_m"],
            "forward_m": acc["pos_up"][0] - p0[0],
            "lateral_m": jnp.abs(acc["pos_up"][1] - p0[1]),
        }

    if keyed:
        return jax.jit(jax.vmap(one)), float(n * DT)

    def unkeyed(genes):
        return jax.vmap(lambda g: one(g, jax.random.key(0)))(genes)

    return jax.jit(unkeyed), float(n * DT)


def evaluate_padded(f, genes: np.ndarray, batch: int) -> dict:
    """Run ``f`` over ``genes[M, 53]`` in batches of exactly ``batch`` (the last
    padded with copies), so one compiled shape serves every call."""
    genes = np.asarray(genes, np.float32)
    parts = []
    for i in range(0, len(genes), batch):
        g = genes[i : i + batch]
        pad = batch - len(g)
        if pad:
            g = np.concatenate([g, np.repeat(g[-1:], pad, 0)])
        r = jax.device_get(f(jnp.asarray(g)))
        parts.append({k: np.asarray(v)[: batch - pad] for k, v in r.items()})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _n_steps(seconds: float) -> int:
    if not (np.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"seconds must be positive, got {seconds}")
    return max(1, int(round(seconds / DT)))


# -- 3-D: MuJoCo C -------------------------------------------------------------


def servo_targets(env: humanoid.HumanoidEnv, genes, n_steps: int) -> np.ndarray:
    """The leg servo targets ``[N, n_steps, 12]`` that ``env`` gives its legs
    (oscillator from rest, the env's joint reading and crossing rule)."""
    return np.asarray(
        _targets_jit(
            jnp.asarray(genes, jnp.float32),
            env.osc_params,
            env.config.reading,
            env.feet,
            n_steps,
        )  # fmt: skip
    )


def _targets(genes, osc, reading, feet, n_steps):
    legs = Controller(osc=osc, reading=reading, feet=feet)
    return legs.rollout_genes(genes, n_steps)  # as the 3-D fitness computes them


_targets_jit = jax.jit(_targets, static_argnums=(2, 4))


def c_first_fall(
    genes,
    seconds: float,
    env_config: humanoid.HumanoidConfig | None = None,
    noise: float = 0.0,
    seed: int = 0,
) -> dict:
    """The same walk in MuJoCo C (float64), stopped at the first fall.

    Arms at 0, the ``stand`` keyframe plus, with ``noise > 0``, Gaussian noise
    of that many rad on every joint (one NumPy stream per robot from
    ``seed``). Returns ``first_fall_s``, ``fell`` (bool), ``forward_m`` and
    ``lateral_m`` (root at the first fall or the end, from the start), each
    ``[N]``. The fall test is the env's (tilt, height).
    """
    env = humanoid.HumanoidEnv(env_config)
    genes = np.atleast_2d(np.asarray(genes, np.float32))
    targets = servo_targets(env, genes, _n_steps(seconds))
    return c_walk(env, targets, noise, seed)


def perturbed_stands(robot, n: int, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """``qpos[n, nq]``: the ``stand`` keyframe plus, with ``noise > 0``,
    Gaussian noise of that many rad on every leg and arm joint (robot ``i``
    from the NumPy stream ``[seed, i]``): the starts of :func:`c_walk`."""
    qpos = np.tile(np.asarray(robot.stand_qpos, np.float64), (n, 1))
    if noise > 0:
        joints = np.concatenate([robot.leg_qpos_adr, robot.arm_qpos_adr])
        for i in range(n):
            rng = np.random.default_rng([seed, i])
            qpos[i, joints] += noise * rng.standard_normal(len(joints))
    return qpos


def c_walk(env: humanoid.HumanoidEnv, targets, noise: float = 0.0, seed: int = 0):
    """MuJoCo C walks of given leg servo targets ``[N, T, 12]`` (arms at 0),
    stopped at the first fall; what :func:`c_first_fall` returns."""
    targets = np.asarray(targets, np.float64)
    n = targets.shape[1]
    r, cfg = env.robot, env.config
    m = env.make_mj_model(cfg, r)
    d = mujoco.MjData(m)
    cos_tilt = np.cos(cfg.fall_tilt)
    qpos0 = perturbed_stands(r, len(targets), noise, seed)
    out = {
        k: np.zeros(len(targets)) for k in ("first_fall_s", "forward_m", "lateral_m")
    }
    out["fell"] = np.zeros(len(targets), bool)
    for i in range(len(targets)):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos0[i]
        mujoco.mj_forward(m, d)
        start = d.qpos[:2].copy()
        t_fall, fell = n * DT, False
        for t in range(n):
            d.ctrl[:] = 0.0
            d.ctrl[r.leg_actuator] = targets[i, t]
            mujoco.mj_step(m, d, nstep=cfg.n_substeps)
            q = d.sensordata[r.quat_adr : r.quat_adr + 4]
            upright = 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)
            if upright < cos_tilt or d.qpos[2] < cfg.fall_height:
                t_fall, fell = (t + 1) * DT, True
                break
        out["first_fall_s"][i] = t_fall
        out["fell"][i] = fell
        out["forward_m"][i] = d.qpos[0] - start[0]
        out["lateral_m"][i] = abs(d.qpos[1] - start[1])
    return out


def time_to_fall(genes, seconds: float, physics: str = "c") -> np.ndarray:
    """Time (s) to the first fall of each of ``genes[N, 53]`` from the standing
    start, arms at 0 (``seconds`` if it does not fall)."""
    if physics == "c":
        return c_first_fall(genes, seconds)["first_fall_s"]
    if physics == "mjx":
        f, _ = make_evaluator(seconds)
        genes = np.atleast_2d(np.asarray(genes, np.float32))
        return evaluate_padded(f, genes, len(genes))["first_fall_s"]
    raise ConfigError(f"physics must be one of {PHYSICS}, got {physics!r}")


# -- statistics ------------------------------------------------------------------


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n, ties sharing their mean rank."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    for v in np.unique(x):
        tie = x == v
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(a, b) -> float:
    """Spearman's rank correlation (NaN with fewer than 3 points or a
    constant input)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 3:
        return float("nan")
    ra, rb = _ranks(a), _ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


# -- the screening -----------------------------------------------------------------


def fitness_2d(genes, weights, config=None) -> tuple[np.ndarray, np.ndarray]:
    """2-D fitness ``[N]`` and terms ``[N, 6]`` under ``weights``."""
    params = fitness.default_params(weights=tuple(weights))
    res = fitness.evaluate_population(jnp.asarray(genes), config=config, params=params)
    return np.asarray(res.fitness), np.asarray(res.terms)


@dataclasses.dataclass(frozen=True)
class ScreenSettings:
    """What ``screen`` does: seconds simulated, MJX batch size, which
    physics (``PHYSICS``), and the walker settings of the 2-D fitness."""

    seconds: float = 5.0
    batch: int = 32
    physics: tuple[str, ...] = PHYSICS
    fitness_config: fitness.FitnessConfig = dataclasses.field(
        default_factory=fitness.default_config
    )

    def __post_init__(self):
        _n_steps(self.seconds)
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ConfigError(f"batch must be a positive integer, got {self.batch}")
        for p in self.physics:
            if p not in PHYSICS:
                raise ConfigError(f"physics must be among {PHYSICS}, got {p!r}")
        if not self.physics:
            raise ConfigError("physics: choose at least one of mjx, c")


def screen(candidates, settings: ScreenSettings, out_dir=None, log=None) -> dict:
    """Screen ``candidates`` (``collect_candidates`` rows) on the 3-D robot.

    Returns the record written to ``out_dir/screening.json`` (and the table to
    ``screening.md``) when ``out_dir`` is given: ``rows`` (one per candidate,
    ranked by C time to first fall, else MJX), ``spearman`` (per physics and
    weighting), and the settings.
    """
    if not candidates:
        raise ConfigError("nothing to screen: no candidate genomes")
    log = log or (lambda message: None)
    genes = np.stack([c["genes"] for c in candidates])
    cfg = settings.fitness_config
    f_paper, t_paper = fitness_2d(genes, fitness.PAPER_WEIGHTS, cfg)
    f_stable, _ = fitness_2d(genes, fitness.STABLE_WEIGHTS, cfg)
    fwd_2d = forward_distance(genes, cfg)
    env_config = humanoid.default_config().replace(
        reading=cfg.reading, foot_clearance=cfg.foot_clearance
    )
    results, wall = {}, {}
    if "mjx" in settings.physics:
        log(f"MJX: {len(genes)} genomes x {settings.seconds:g} s")
        t0 = time.time()
        f, _ = make_evaluator(settings.seconds, env_config)
        results["mjx"] = evaluate_padded(f, genes, min(settings.batch, len(genes)))
        wall["mjx"] = time.time() - t0
    if "c" in settings.physics:
        log(f"MuJoCo C: {len(genes)} genomes x {settings.seconds:g} s")
        t0 = time.time()
        results["c"] = c_first_fall(genes, settings.seconds, env_config)
        wall["c"] = time.time() - t0
    rows = []
    for i, c in enumerate(candidates):
        row = {
            "label": c["label"],
            "source": c["source"],
            "fitness_2d_paper": float(f_paper[i]),
            "fitness_2d_stable": float(f_stable[i]),
            "terms_2d": dict(
                zip(fitness.TERM_NAMES, map(float, t_paper[i]), strict=True)
            ),
            "forward_2d_m": float(fwd_2d[i]),
        }
        for p, m in results.items():
            row[p] = {
                k: (int(v[i]) if k in ("falls", "fell") else float(v[i]))
                for k, v in m.items()
            }
        row["genes"] = c["genes"].tolist()
        rows.append(row)
    key = "c" if "c" in results else "mjx"
    rows.sort(key=lambda r: (-r[key]["first_fall_s"], -r[key]["forward_m"]))
    for rank, row in enumerate(rows):
        row["rank"] = rank + 1
    rho = {
        p: {
            w: spearman(
                [-r[f"fitness_2d_{w}"] for r in rows],
                [r[p]["first_fall_s"] for r in rows],
            )  # fmt: skip
            for w in ("paper", "stable")
        }
        for p in results
    }
    record = {
        "what": "3-D screening: arms at 0, standing start (beyond the paper)",
        "seconds": float(_n_steps(settings.seconds) * DT),
        "physics": list(results),
        "reading": cfg.reading,
        "foot_clearance": cfg.foot_clearance,
        "paper_weights": list(fitness.PAPER_WEIGHTS),
        "stable_weights": list(fitness.STABLE_WEIGHTS),
        "n_candidates": len(rows),
        "wall_s": {p: round(w, 1) for p, w in wall.items()},
        "spearman": rho,
        "rows": rows,
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "screening.json").write_text(json.dumps(record, indent=1) + "\n")
        (out / "screening.md").write_text(screening_table(record) + "\n")
    return record


def screening_table(record: dict, top: int | None = None) -> str:
    """The screening as markdown: the correlations, then one row per genome."""
    s = record["seconds"]
    phys = record["physics"]
    lines = [
        f"3-D screening, {s:g} s, arms at 0, standing start; reading "
        f"{record['reading']}; {record['n_candidates']} genomes.",
        "",
        "Spearman rank correlation of 2-D goodness (-fitness) with the time to "
        "the first fall:",
        "",
        "| physics | paper weights | stable weights |",
        "| --- | --- | --- |",
    ]
    for p in phys:
        r = record["spearman"][p]
        lines.append(f"| {p} | {r['paper']:+.2f} | {r['stable']:+.2f} |")
    head = (
        "| rank | genome | 2-D fitness (paper) | 2-D fitness (stable) | 2-D fwd (m) |"
    )
    sep = "| --- | --- | --- | --- | --- |"
    for p in phys:
        head += f" {p} first fall (s) | {p} fwd before fall (m) |"
        sep += " --- | --- |"
        if p == "mjx":
            head += f" mjx falls in {s:g} s |"
            sep += " --- |"
    lines += ["", head, sep]
    for r in record["rows"][:top]:
        line = (
            f"| {r['rank']} | {r['label']} | {r['fitness_2d_paper']:.4f} | "
            f"{r['fitness_2d_stable']:.4f} | {r['forward_2d_m']:+.3f} |"
        )
        for p in phys:
            line += f" {r[p]['first_fall_s']:.2f} | {r[p]['forward_m']:+.3f} |"
            if p == "mjx":
                line += f" {r[p]['falls']} |"
        lines.append(line)
    return "\n".join(lines)
