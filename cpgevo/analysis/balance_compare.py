"""The paper's Section V.B beside our balance settings (beyond the paper).

For each gait, three ``balance_run.run_balance`` runs of ``robots`` robots
(different learner seeds, each start and reset with ``init_noise`` rad of
joint noise), each a learner condition and a frozen one (eta = 0):

    run        learner outputs        feedback     -> settings
    arms       arms (the paper)       none         -> paper, frozen
    legs       arms, ankles, hips     none         -> arms + legs
    feedback   arms, ankles, hips     the given    -> feedback + learner,
                                                      feedback only (frozen)

Per setting: falls in the horizon (mean, min-max), the learning time (time
of the last fall; median, max), robots that stop falling within 21 s (the
paper's learning time) and then walk to the end at >= 0.05 m/s, the steady
tilt (pitch, roll; mean of |tilt| over the last window), the pitch return
map's slope and verdict (Fig. 11), and the speed after the last fall.
:func:`table` writes the markdown. ``experiments/balance_compare.py`` is the
command line.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cpgevo.analysis import balance, balance_run
from cpgevo.body import feedback, humanoid

PAPER_LEARNING_S = 21.0  # the paper's learning time (Section V.B)
PAPER_TILT = 0.138  # rad, the paper's steady tilt
MIN_SPEED = 0.05  # m/s, "then walk to the end of the minute"

RUNS = {
    "arms": (("arms",), False),
    "legs": (("arms", "ankles", "hips"), False),
    "feedback": (("arms", "ankles", "hips"), True),
}
SETTINGS = (  # (label, run, condition)
    ("frozen (no learner, no feedback)", "arms", "frozen"),
    ("paper: arm learner", "arms", "learn"),
    ("learner: arms + ankles + hips", "legs", "learn"),
    ("feedback only", "feedback", "frozen"),
    ("feedback + learner (arms + legs)", "feedback", "learn"),
)


def run_gait(out_dir, genes, fb: feedback.FeedbackConfig, seconds=60.0, robots=8,
             init_noise=0.02, seed=0, progress=False) -> dict:  # fmt: skip
    """The three runs of one gait into ``out_dir/<run>``; their summaries.
    ``fb`` is the feedback of the feedback runs only (a gait file's own
    evolved feedback is not used otherwise: the other settings run without)."""
    out = {}
    for name, (outputs, with_fb) in RUNS.items():
        env_cfg = humanoid.default_config().replace(
            init_noise=init_noise, feedback=fb if with_fb else feedback.FeedbackConfig()
        )
        bcfg = balance.default_config().replace(outputs=outputs)
        out[name] = balance_run.run_balance(
            Path(out_dir) / name, genes=genes, seconds=seconds, robots=robots,
            seed=seed, video=False, env_config=env_cfg, balance_config=bcfg,
            progress=progress, gait_feedback=False,
        )  # fmt: skip
    return out


def setting_stats(rows: list[dict]) -> dict:
    """Statistics of one setting's robots (``analyse_robot`` rows)."""
    falls = np.array([r["falls"] for r in rows])
    last = np.array([r["last_fall_s"] for r in rows])
    seconds = rows[0]["seconds"]
    speed = np.array(
        [
            r["last_stretch_distance_m"] / r["last_stretch_s"]
            if r["last_stretch_s"] > 0
            else 0.0
            for r in rows
        ]
    )
    learned = (last < PAPER_LEARNING_S) & (speed >= MIN_SPEED)
    tilt = np.array([r["steady_tilt_abs_mean"] for r in rows])
    slopes, stable = [], []
    for r in rows:
        p = r["poincare"].get("pitch", {})
        if "slope" in p:
            slopes.append(p["slope"])
            stable.append(bool(p["stable"]))
    return {
        "robots": len(rows),
        "seconds": seconds,
        "falls_mean": float(falls.mean()),
        "falls_min": int(falls.min()),
        "falls_max": int(falls.max()),
        "last_fall_median_s": float(np.median(last)),
        "last_fall_max_s": float(last.max()),
        "learned_and_walk": int(learned.sum()),
        "never_fell": int((falls == 0).sum()),
        "speed_after_last_fall_median": float(np.median(speed)),
        "steady_tilt_mean": tilt.mean(axis=0).round(4).tolist(),
        "steady_tilt_std": tilt.std(axis=0).round(4).tolist(),
        "poincare_slope_median": float(np.median(slopes)) if slopes else None,
        "poincare_stable": f"{sum(stable)} of {len(slopes)}" if slopes else "-",
    }


def gait_stats(summaries: dict) -> dict:
    return {
        label: setting_stats(summaries[run]["conditions"][cond]["robots"])
        for label, run, cond in SETTINGS
    }


def table(results: dict) -> str:
    """Markdown: one block per gait, one row per setting, the paper first."""
    lines = []
    for gait, stats in results.items():
        n = next(iter(stats.values()))
        lines += [
            f"**{gait}** ({n['robots']} robots, {n['seconds']:.0f} s each)",
            "",
            "| setting | falls, mean (min-max) | never fell "
            "| last fall, median / max (s) "
            f"| stop < 21 s, then >= {MIN_SPEED} m/s | speed after last fall (m/s) "
            "| steady abs tilt, pitch / roll (rad) | pitch return map: slope, stable |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
            "| the paper (Section V.B) | several, then none | | 21 s | | walking "
            f"| {PAPER_TILT} | stable fixed point |",
        ]
        for label, s in stats.items():
            slope = (
                "-"
                if s["poincare_slope_median"] is None
                else f"{s['poincare_slope_median']:.2f}, {s['poincare_stable']}"
            )
            falls = f"{s['falls_mean']:.1f} ({s['falls_min']}-{s['falls_max']})"
            lines.append(
                f"| {label} | {falls} "
                f"| {s['never_fell']} | {s['last_fall_median_s']:.1f} / "
                f"{s['last_fall_max_s']:.1f} "
                f"| {s['learned_and_walk']} of {s['robots']} "
                f"| {s['speed_after_last_fall_median']:.3f} "
                f"| {s['steady_tilt_mean'][0]:.3f} / {s['steady_tilt_mean'][1]:.3f} "
                f"| {slope} |"
            )
        lines.append("")
    return "\n".join(lines)


def write(out_dir, results: dict, meta: dict) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "comparison.json").write_text(
        json.dumps({"meta": meta, "results": results}, indent=1) + "\n"
    )
    (out / "comparison.md").write_text(table(results) + "\n")


def feedback_sweep(genes, specs, seconds=10.0, robots=8, init_noise=0.02, seed=0):
    """Feedback alone (frozen learner, arms at their initial ~0), one
    ``balance_run.simulate`` of ``robots`` perturbed starts per spec; rows of
    falls and time to the first fall."""
    genes_arr, _ = balance_run.load_genes(genes)
    rows = []
    for spec in specs:
        fb = feedback.parse(spec)
        env_cfg = humanoid.default_config().replace(init_noise=init_noise, feedback=fb)
        tr = balance_run.simulate(
            genes_arr, seconds, np.zeros(robots), seed, env_cfg, n_networks=robots
        )
        fell = tr["fell"].astype(bool)
        first = (
            np.where(fell.any(1), fell.argmax(1) + 1, fell.shape[1]) * balance_run.DT
        )
        rows.append(
            {
                "feedback": fb.describe(),
                "falls_mean": float(fell.sum(1).mean()),
                "never_fell": int((~fell.any(1)).sum()),
                "first_fall_median_s": float(np.median(first)),
                "wall_s": round(float(tr["wall_s"]), 1),
            }
        )
    return rows
