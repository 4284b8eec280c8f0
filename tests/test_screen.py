"""cpgevo.analysis.screen: candidates, the 3-D walks in MJX and MuJoCo C, the rank
correlation, and `cpgevo screen`'s bad input.

One compiled MJX rollout (4 robots, 2 s) is shared by the module.
"""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from cpgevo import cli
from cpgevo.analysis import screen
from cpgevo.body import walk3d
from cpgevo.cpg import genome
from cpgevo.planar import fitness, walker2d

FIXTURE = Path(__file__).parent / "fixtures" / "walking_genome.json"
SECONDS = 2.0  # Table IV falls within it in both physics (standing start)


def _fake_run(tmp_path: Path) -> Path:
    rd = tmp_path / "run"
    rd.mkdir()
    genes = np.asarray(genome.paper_genome(), np.float32) * 0.9
    (rd / "best.json").write_text(
        json.dumps({"genes": genes.tolist(), "fitness": 0.01})
    )
    return rd


def test_spearman_matches_scipy(rng):
    for _ in range(5):
        a = rng.integers(0, 6, 40).astype(float)  # ties
        b = a + rng.normal(0, 2, 40)
        assert screen.spearman(a, b) == pytest.approx(
            scipy.stats.spearmanr(a, b).statistic, abs=1e-12
        )
    assert np.isnan(screen.spearman([1, 2], [2, 1]))
    assert np.isnan(screen.spearman([1, 1, 1], [1, 2, 3]))


def test_collect_candidates_dedups(tmp_path):
    rd = _fake_run(tmp_path)
    c = screen.collect_candidates([rd], [FIXTURE, FIXTURE], top_k=2)
    labels = [x["label"] for x in c]
    assert labels == ["run:best", "walking_genome", "paper Table IV"]
    assert all(x["genes"].shape == (genome.N_GENES,) for x in c)


def test_random_walkers_walk_forward():
    walkers = screen.random_walkers(64, seed=3)
    assert 0 < len(walkers) < 64
    fwd = walker2d.forward_distance(np.stack([w["genes"] for w in walkers]))
    assert np.all(fwd >= 0.1)


def test_c_rollout_falls_and_noise_is_seeded():
    genes = np.stack([genome.paper_genome()] * 2)
    clean = walk3d.c_first_fall(genes, SECONDS)
    assert np.all(clean["fell"]) and np.all(clean["first_fall_s"] < SECONDS)
    assert clean["first_fall_s"][0] == clean["first_fall_s"][1]  # deterministic
    a = walk3d.c_first_fall(genes, SECONDS, noise=0.02, seed=1)
    b = walk3d.c_first_fall(genes, SECONDS, noise=0.02, seed=1)
    np.testing.assert_array_equal(a["first_fall_s"], b["first_fall_s"])
    np.testing.assert_array_equal(a["forward_m"], b["forward_m"])
    assert a["forward_m"][0] != a["forward_m"][1]  # one stream per robot


@pytest.mark.slow
def test_screen_writes_ranked_table_in_both_physics(tmp_path):
    cands = screen.collect_candidates([_fake_run(tmp_path)], [FIXTURE])
    settings = screen.ScreenSettings(seconds=SECONDS, batch=4)
    rec = screen.screen(cands, settings, tmp_path / "out")
    saved = json.loads((tmp_path / "out" / "screening.json").read_text())
    md = (tmp_path / "out" / "screening.md").read_text()
    assert saved["n_candidates"] == len(cands) == len(rec["rows"]) == 3
    assert saved["physics"] == ["mjx", "c"]
    firsts = [r["c"]["first_fall_s"] for r in saved["rows"]]
    assert firsts == sorted(firsts, reverse=True)
    assert [r["rank"] for r in saved["rows"]] == [1, 2, 3]
    for r in saved["rows"]:
        for p in ("mjx", "c"):
            assert 0 < r[p]["first_fall_s"] <= SECONDS + 1e-6
        assert set(r["terms_2d"]) == set(fitness.TERM_NAMES)
    paper = next(r for r in saved["rows"] if r["label"] == "paper Table IV")
    # The same controller in both physics: Table IV falls in both, about
    # together (float32 MJX drifts from float64 C, docs/humanoid.md).
    assert paper["mjx"]["falls"] >= 1 and paper["c"]["fell"] == 1
    assert paper["mjx"]["first_fall_s"] == pytest.approx(
        paper["c"]["first_fall_s"], abs=0.3
    )
    f2d = fitness.evaluate_population(genome.paper_genome()[None]).fitness[0]
    assert paper["fitness_2d_paper"] == pytest.approx(float(f2d), rel=1e-6)
    for p in ("mjx", "c"):
        assert set(saved["spearman"][p]) == {"paper", "stable"}
    assert "paper Table IV" in md and "Spearman" in md


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--run", "/nonexistent/run"], "not found"),
        (["--physics", "bullet"], "physics"),
        (["--reading", "sectoin3a"], "did you mean 'section3a'"),
        (["--seconds", "0"], "seconds"),
        (["--top-k", "-1"], "top-k"),
    ],
)
def test_screen_bad_input_is_one_line(argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["screen", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not out.exists()


def test_the_3d_fixture_walks_in_mujoco_c():
    """The planar-evolved gait of docs/results.md walks in MuJoCo C (float64),
    arms at 0, from perturbed starts: the reading, the crossing rule and the
    humanoid's servo targets together (a change to any of them shows here)."""
    g = genome.load_genes(Path(__file__).parent / "fixtures" / "walking_genome_3d.json")
    r = walk3d.c_first_fall(np.stack([g] * 4), 5.0, noise=0.02, seed=0)
    assert not np.any(r["fell"])
    assert np.all(r["forward_m"] / 5.0 > 0.08)
    assert np.all(r["lateral_m"] < 0.1)
