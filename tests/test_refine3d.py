"""cpgevo.refine3d run tiny: a 2-generation 3-D refinement (the screening
itself is cpgevo.screen, tests/test_screen.py)."""

import json
from pathlib import Path

import numpy as np
import pytest

from cpgevo import genome, refine3d, screen

FIXTURE = Path(__file__).parent / "fixtures" / "walking_genome.json"
BATCH = 4
SECONDS = 0.7

pytestmark = pytest.mark.slow  # an MJX compile (~20-40 s cold)


@pytest.fixture(scope="module")
def evaluator():
    return screen.make_evaluator(SECONDS)


def test_refine_two_generations(tmp_path, evaluator):
    seeds = np.stack([genome.paper_genome(), genome.load_genes(FIXTURE)])
    rec = refine3d.refine(
        seeds, tmp_path, generations=2, population=6, children=BATCH,
        seconds=SECONDS, evaluator=evaluator,
    )  # fmt: skip
    saved = json.loads((tmp_path / "refine.json").read_text())
    best = json.loads((tmp_path / "best_3d.json").read_text())
    assert saved["generations"] == 2 and len(saved["curve"]) == 3
    assert saved["evaluations"] == 6 + 2 * BATCH
    bests = [c["best"] for c in saved["curve"]]
    assert np.all(np.diff(bests) <= 1e-7)  # elitism
    assert len(best["genes"]) == genome.N_GENES
    assert best["fitness_3d"] == pytest.approx(rec["best"]["fitness_3d"])
    g = np.asarray(best["genes"])
    bounds = genome.GenomeBounds()
    assert np.all(g >= bounds.low() - 1e-6) and np.all(g <= bounds.high() + 1e-6)
    assert -1.2 - 1e-6 <= best["fitness_3d"] <= 0.2
