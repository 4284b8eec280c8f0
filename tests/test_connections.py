"""Connection analysis (cpgevo.analysis.connections, cpgevo connections): ablation,
pruning, structure across genomes, run folders and the command's bad inputs.

Walks are short (a small FitnessConfig); every compiled batch shape is built
once per module.
"""

import json

import numpy as np
import pytest

from cpgevo import cli
from cpgevo.analysis import connections, connections_run
from cpgevo.cpg import genome
from cpgevo.errors import ConfigError
from cpgevo.evolve import config, evolution
from cpgevo.planar import fitness

SMALL = fitness.FitnessConfig(n_steps=200, warmup_steps=50)


@pytest.fixture(scope="module")
def two(walking_genes):
    """The paper's Table IV genome and the walking fixture, ``[2, 53]``."""
    return np.stack([genome.paper_genome(), walking_genes])


@pytest.fixture(scope="module")
def ab2(two):
    return connections.ablate(two, config=SMALL)


@pytest.fixture(scope="module")
def ab_each(two):
    return [connections.ablate(g[None], config=SMALL) for g in two]


@pytest.fixture(scope="module")
def pruned(two):
    return connections.prune(two[:1], 0.05, config=SMALL)


def test_table_i_gives_each_gene_two_weights():
    pairs = connections.connection_pairs()
    assert pairs.shape == (50, 2, 2)
    for g, ((s1, d1), (s2, d2)) in enumerate(pairs):
        assert genome.TABLE_I[s1 - 1, d1 - 1] == g + 1
        assert genome.TABLE_I[s2 - 1, d2 - 1] == g + 1
    W = connections.to_matrix(np.arange(1, 51))
    np.testing.assert_array_equal(
        W, np.where(genome.TABLE_I.T > 0, genome.TABLE_I.T, 0)
    )


def test_removing_an_absent_connection_changes_nothing(two, ab2):
    absent = ~ab2.present
    assert absent.any(axis=-1).all()  # both genomes lack some connections
    same = np.asarray(connections.remove(two, absent))
    np.testing.assert_array_equal(same, two)
    full = np.broadcast_to(ab2.full.fitness[:, None], absent.shape)
    np.testing.assert_array_equal(ab2.removed.fitness[absent], full[absent])
    terms = np.broadcast_to(ab2.full.terms[:, None], ab2.removed.terms.shape)
    np.testing.assert_array_equal(ab2.removed.terms[absent], terms[absent])
    assert np.all(ab2.importance[absent] == 0)


def test_ablation_of_k_genomes_equals_k_separate_calls(ab2, ab_each):
    for k, one in enumerate(ab_each):
        np.testing.assert_allclose(one.full.fitness[0], ab2.full.fitness[k], rtol=1e-6)
        np.testing.assert_allclose(
            one.removed.fitness[0], ab2.removed.fitness[k], rtol=1e-5, atol=1e-7
        )
        np.testing.assert_allclose(
            one.removed.distance[0], ab2.removed.distance[k], atol=1e-6
        )
        np.testing.assert_array_equal(one.removed.steps[0], ab2.removed.steps[k])
        np.testing.assert_array_equal(one.present[0], ab2.present[k])


def test_ablation_sees_each_removal(two, ab2):
    """The paper genome's most important connection: removing it changes the
    fitness, by exactly what a walk of the genome without it gives."""
    imp = ab2.importance[0]
    j = int(np.argmax(np.abs(imp)))
    assert ab2.present[0, j]
    assert abs(imp[j]) > 0.05 * abs(ab2.full.fitness[0])
    mask = np.arange(50) == j
    without = np.asarray(connections.remove(two[0], mask))
    assert without[j] == 0.0 and two[0, j] > 0
    direct = fitness.evaluate_population(without[None], SMALL)
    np.testing.assert_allclose(
        float(direct.fitness[0]), ab2.removed.fitness[0, j], rtol=1e-5
    )
    np.testing.assert_allclose(
        float(fitness.evaluate_population(two[:1], SMALL).fitness[0]),
        ab2.full.fitness[0],
        rtol=1e-6,
    )
    assert ab2.delta_terms.shape == (2, 50, len(fitness.TERM_NAMES))


def test_pruning_stays_within_tolerance_and_only_removes(two, pruned):
    full, small = two[0], pruned.pruned[0]
    f0 = pruned.full.fitness[0]
    assert pruned.final.fitness[0] <= f0 + 0.05 * abs(f0) + 1e-7
    assert np.all(connections.present(small) <= connections.present(full))
    kept = connections.present(small)
    np.testing.assert_array_equal(small[:50][kept], full[:50][kept])
    np.testing.assert_array_equal(small[50:], full[50:])
    assert pruned.n_pruned[0] < pruned.n_full[0]
    assert len(pruned.order[0]) == pruned.n_full[0] - pruned.n_pruned[0]
    # The recorded fitness after the last removal is the pruned genome's.
    np.testing.assert_allclose(
        pruned.order[0][-1][1], pruned.final.fitness[0], rtol=1e-5
    )
    # Stopped because every further removal leaves the tolerance.
    again = connections.ablate(small[None], config=SMALL)
    rest = again.removed.fitness[0][again.present[0]]
    assert np.all(rest > pruned.limit[0]) or not again.present[0].any()


def test_bad_tolerance_is_refused():
    for tol in (0, 1, 1.5, -0.1, float("nan")):
        with pytest.raises(ConfigError):
            connections.check_tolerance(tol)


def test_structure_across_genomes(ab2):
    st = connections.structure(ab2, ["paper", "fixture"], 0.05)
    np.testing.assert_allclose(st.frequency, ab2.present.mean(0))
    walking = ab2.present[ab2.full.walks]
    for g in st.shared:
        assert walking[:, g].all()
    for g in st.core:
        assert g in st.shared
        assert np.all(st.relative_importance[ab2.full.walks, g] > 0.05)


# --- run folders and the command ----------------------------------------------


def _toy(genes, fparams, fitness_config, osc):
    terms = (genes[:, : len(fitness.TERM_NAMES)] - 1.0) ** 2
    return terms.sum(-1), terms


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished run (stand-in fitness) whose config has short walks."""
    cfg = config.from_dict(
        {
            "preset": "quick",
            "evolution": {"population": 12, "generations": 10, "seed": 1},
            "run": {
                "chunk": 5,
                "checkpoint_every": 5,
                "log_every": 5,
                "figures": False,
            },
            "fitness": {"n_steps": 200, "warmup_steps": 50},
        }
    )
    d = tmp_path_factory.mktemp("conn") / "run"
    evolution.evolve(cfg, d, progress=False, evaluator=_toy, log=lambda s: None)
    return d


def test_run_folder_sources_use_the_runs_fitness(run_dir):
    (best,) = connections_run.load_sources(run_dir)
    stored = json.loads((run_dir / "best.json").read_text())["genes"]
    np.testing.assert_array_equal(best.genes[0], np.float32(stored))
    assert best.config == SMALL
    (top,) = connections_run.load_sources(run_dir, top_k=3)
    assert top.genes.shape == (3, 53) and len(top.labels) == 3
    np.testing.assert_array_equal(top.genes[0], best.genes[0])
    with pytest.raises(ConfigError):
        connections_run.load_sources(run_dir, top_k=13)


def test_command_writes_the_report(run_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert (
        cli.main(["connections", str(run_dir), "--top-k", "2", "--out", str(out)]) == 0
    )
    report = json.loads((out / "connections.json").read_text())
    assert report["term_names"] == list(fitness.TERM_NAMES)
    assert len(report["genomes"]) == 2 and len(report["pruning"]) == 1
    assert report["across"]["labels"] == [f"{run_dir}#1", f"{run_dir}#2"]
    p = report["pruning"][0]
    assert p["n_pruned"] <= p["n_full"]
    assert p["fitness_pruned"] <= p["fitness_full"] + 0.05 * abs(p["fitness_full"])
    for name in ("connections.md", "importance_heatmap.png"):
        assert (out / name).is_file()
    assert len(list(out.glob("fig7_*.png"))) == 2
    assert len(list(out.glob("fig6_pruned_*.png"))) == 1
    pruned = next(out.glob("pruned_*.json"))
    assert len(genome.load_genes(pruned)) == 53
    assert "pruned" in capsys.readouterr().out


def test_sweep_members_keep_their_own_weights(run_dir, tmp_path):
    """A sweep folder gives one source per member, each analysed with its own
    fitness weights; --top-k of a member reads the sweep's checkpoint."""
    record = json.loads((run_dir / "config.json").read_text())
    cfg = config.from_dict(record["config"])
    other = tuple(
        w * 2 if i == 0 else w for i, w in enumerate(cfg.fitness_params.weights)
    )
    sweep = config.sweep_from_dict(
        cfg,
        {
            "runs": [
                {"name": "a", "seed": 1},
                {"name": "b", "seed": 2, "weights": list(other)},
            ]
        },
    )
    d = tmp_path / "sweep"
    evolution.run_sweep(sweep, d, progress=False, evaluator=_toy, log=lambda s: None)
    a, b = connections_run.load_sources(d)
    np.testing.assert_allclose(b.params.weights, np.float32(other))
    (top,) = connections_run.load_sources(d / "runs" / "b", top_k=2)
    np.testing.assert_array_equal(top.genes[0], b.genes[0])
    report = connections_run.analyse(
        [a, b], tmp_path / "out", prune_genomes=False, figures=False
    )
    for rec, src in zip(report["genomes"], (a, b), strict=True):
        f = fitness.evaluate_population(src.genes, src.config, src.params).fitness
        np.testing.assert_allclose(rec["fitness"], float(f[0]), rtol=1e-6)
    assert report["across"]["labels"] == [a.name, b.name]


def _bad_inputs(tmp_path):
    empty = tmp_path / "empty_run"
    empty.mkdir()
    record = {"kind": "run", "config": config.to_dict(config.preset("quick"))}
    (empty / "config.json").write_text(json.dumps(record))
    short = tmp_path / "short.json"
    short.write_text(json.dumps([0.5] * 52))
    return {
        "missing folder": [str(tmp_path / "nope")],
        "no best.json, no checkpoint": [str(empty)],
        "top-k without checkpoint": [str(empty), "--top-k", "2"],
        "genes of the wrong length": ["--genes", str(short)],
        "tolerance 0": ["--paper", "--tolerance", "0"],
        "tolerance 1": ["--paper", "--tolerance", "1"],
        "tolerance nan": ["--paper", "--tolerance", "nan"],
        "top-k 0": [str(empty), "--top-k", "0"],
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing folder",
        "no best.json, no checkpoint",
        "top-k without checkpoint",
        "genes of the wrong length",
        "tolerance 0",
        "tolerance 1",
        "tolerance nan",
        "top-k 0",
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, case):
    argv = _bad_inputs(tmp_path)[case]
    out = tmp_path / "out"
    assert cli.main(["connections", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cpgevo: error: ") and err.count("\n") == 1, err
    assert not out.exists()
