"""The experiment scripts and the `cpgevo` main job, run tiny with the real fitness."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import evolve_structure  # noqa: E402
import sweep_weights  # noqa: E402

# A tiny budget: few genomes, short walks, chunks of 2 generations.
TINY = {
    "evolution.population": 6,
    "evolution.generations": 6,
    "run.chunk": 2,
    "run.checkpoint_every": 2,
    "run.log_every": 2,
    "fitness.n_steps": 40,
    "fitness.warmup_steps": 10,
}


def test_evolve_structure_tiny(tmp_path):
    out = evolve_structure.main(tmp_path / "run", overrides=TINY, progress=False)
    best = json.loads((out / "best.json").read_text())
    assert best["generation"] == 6 and len(best["genes"]) == 53
    assert len(best["terms"]) == 6
    rows = [
        json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()
    ]
    assert [r["generation"] for r in rows] == [0, 2, 4, 6]
    assert rows[-1]["best"] <= rows[0]["best"]
    assert (out / "fig7_structure.png").stat().st_size > 0
    assert (out / "fig8_fitness.png").stat().st_size > 0
    record = json.loads((out / "config.json").read_text())
    assert record["config"]["preset"] == "paper"
    assert record["config"]["evolution"]["alpha"] == 0.01
    # Running it again on a finished folder resumes and changes nothing.
    before = (out / "metrics.jsonl").read_text()
    evolve_structure.main(tmp_path / "run", overrides=TINY, progress=False)
    assert (out / "metrics.jsonl").read_text() == before


def test_sweep_weights_tiny(tmp_path):
    out = sweep_weights.main(tmp_path / "sweep", overrides=TINY, progress=False)
    summary = json.loads((out / "summary.json").read_text())
    names = [r["name"] for r in summary["runs"]]
    assert names == ["table3", "speed", "step", "balance", "faster", "stable"]
    for name in names:
        best = json.loads((out / "runs" / name / "best.json").read_text())
        assert best["generation"] == 6
    assert "| table3 |" in (out / "summary.md").read_text()
    assert (out / "tradeoff.png").stat().st_size > 0


def _cli(*args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "cpgevo.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        **kw,
    )


@pytest.mark.slow
def test_cli_sigint_then_resume(tmp_path):
    cfg = tmp_path / "long.toml"
    cfg.write_text(
        'preset = "quick"\n[evolution]\npopulation = 6\ngenerations = 200000\n'
        "[run]\nchunk = 50\ncheckpoint_every = 50000\nfigures = false\n"
        "[fitness]\nn_steps = 20\nwarmup_steps = 5\n"
    )
    out = tmp_path / "run"
    proc = _cli("evolve", "--config", str(cfg), "--out", str(out), "--no-progress")
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "checkpoints" / "0").is_dir():
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, text
    assert f"cpgevo resume {out}" in text
    steps = sorted(
        int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit()
    )
    assert steps[-1] > 0
    show = subprocess.run(
        [sys.executable, "-m", "cpgevo.cli", "show", str(out)],
        capture_output=True,
        text=True,
    )
    assert show.returncode == 0 and f"generation {steps[-1]} of 200000" in show.stdout
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "cpgevo.cli",
            "resume",
            str(out),
            "--no-progress",
            "--generations",
            str(steps[-1] + 10),
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert json.loads((out / "best.json").read_text())["generation"] == steps[-1] + 10


def test_feedback_gains_tiny(capsys):
    """experiments/feedback_gains.py: draw 0 is the gait alone (the open
    loop's fitness), the table and the count print."""
    import feedback_gains

    from cpgevo.body import fitness3d, physics

    genes = ROOT / "tests" / "fixtures" / "walking_genome_3d.json"
    argv = ["--genes", str(genes), "--draws", "3", "--seconds", "0.5",
            "--starts", "1", "--spec", "roll:hip_roll:evolve"]  # fmt: skip
    assert feedback_gains.main(argv) == 0
    out = capsys.readouterr().out
    assert "3 draws x 1 starts x 0.5 s" in out and "draws with every start up" in out
    first = next(line for line in out.splitlines() if line.startswith("| 0.000 |"))
    plain = fitness3d.walk_metrics(
        json.loads(genes.read_text())["genes"],
        physics.PhysicsConfig(kind="mjx", impl="c", seconds=0.5, starts=1),
    )
    assert float(first.split("|")[2]) == pytest.approx(plain["fitness"][0], abs=2e-3)


@pytest.mark.slow
def test_screen_3d_tiny(tmp_path, capsys):
    """experiments/screen_3d.py: the screening of a planar run's genomes in
    MuJoCo C, then the driver's 3-D evolution seeded from that run (its best
    first), with the end-of-run check in MuJoCo C."""
    import numpy as np
    import screen_3d

    from cpgevo.evolve import checkpoint, config, evolution

    planar = tmp_path / "planar"
    cfg = config.from_dict(
        {
            "preset": "quick",
            "evolution": {"population": 8, "generations": 2, "seed": 1},
            "run": {"chunk": 2, "checkpoint_every": 2, "figures": False},
            "fitness": {"n_steps": 20, "warmup_steps": 5},
        }
    )
    evolution.evolve(cfg, planar, progress=False, log=lambda s: None)
    out = tmp_path / "s3d"
    fixture = ROOT / "tests" / "fixtures" / "walking_genome.json"
    argv = ["--out", str(out), "--runs", str(planar), "--genes", str(fixture),
            "--top-k", "2", "--seconds", "0.3", "--physics", "c",
            "--population", "6", "--generations", "2", "--set",
            "evolution.children=2", "run.chunk=2", "run.checkpoint_every=2",
            "run.figures=false", "fitness.warmup_steps=10", "physics.seconds=0.3",
            "physics.starts=2", 'physics.impl="c"']  # fmt: skip
    assert screen_3d.main(argv, progress=False) == 0
    rec = json.loads((out / "screening.json").read_text())
    labels = [r["label"] for r in rec["rows"]]
    assert "planar:best" in labels and "walking_genome" in labels
    assert rec["physics"] == ["c"] and rec["seconds"] == pytest.approx(0.3)
    assert "| rank | genome |" in capsys.readouterr().out
    run = out / "evolve"
    record = json.loads((run / "config.json").read_text())
    assert record["init_from"]["path"] == str(planar.resolve())
    assert record["config"]["physics"]["kind"] == "3d"
    src = checkpoint.restore(planar / "checkpoints")[1]
    gen0 = checkpoint.restore(run / "checkpoints", step=0)[1]
    best = src["genes"][np.argmin(src["fitness"])]
    np.testing.assert_array_equal(gen0["genes"][0], best)
    assert json.loads((run / "best.json").read_text())["generation"] == 2
    assert (run / "walk_check.json").is_file()
