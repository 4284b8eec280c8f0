"""The speculative k = 1 loop (ssga.propose / still_exact / accept inside the
driver's chunk) against the generation-by-generation one: the same population,
fitness, key, snapshots and metrics, bit for bit.

An oracle replays the sequential run with ``ssga.select`` and says where a
batch had to stop (the best changed, or the partner's slot was overwritten),
so each test can assert that the case it is about really happened.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo.errors import ConfigError
from cpgevo.evolve import checkpoint, config, evolution, runfolder, ssga
from cpgevo.planar import fitness


def toy(genes, fparams, fitness_config, osc):
    """Squared distance of the first genes to a target; the best rarely moves
    once found, so most batch stops come from overwritten partner slots."""
    x = genes[:, :6]
    terms = (x - 0.3) ** 2 + 0.01 * jnp.sum(genes[:, 6:50] ** 2, -1)[:, None]
    return jnp.sum(terms * fparams.weights[None, :], -1), terms


def climb(genes, fparams, fitness_config, osc):
    """Lower with every gene's rise: about every other child is a new best."""
    terms = jnp.broadcast_to(-genes[:, :6], (genes.shape[0], 6))
    return -jnp.sum(genes, -1), terms


def make_cfg(population=16, generations=300, chunk=100, batch=16, **evolution_kw):
    return config.from_dict(
        {
            "preset": "quick",
            "evolution": {
                "population": population,
                "generations": generations,
                "seed": 5,
                "speculative": True,
                "speculative_batch": batch,
                **evolution_kw,
            },
            "run": {
                "chunk": chunk,
                "checkpoint_every": chunk,
                "log_every": 7,
                "figures": False,
            },
        }
    )


def off(cfg):
    ev = dataclasses.replace(cfg.evolution, speculative=False)
    return dataclasses.replace(cfg, evolution=ev)


def run_chunks(cfg, evaluator):
    """The initial state and every chunk of a run: (initial, final, metrics)."""
    fp = evolution.fitness_params(cfg.fitness_params)
    rs0 = evolution._initial_fn(cfg, evaluator, False)(
        jax.random.key(cfg.evolution.seed), fp
    )
    chunk = evolution._chunk_fn(cfg, evaluator, False)
    stop, rs, lines = jnp.int32(cfg.evolution.generations), rs0, []
    while int(rs.ga.generation) < cfg.evolution.generations:
        rs, m = chunk(rs, fp, stop, jnp.int32(0), jnp.bool_(False), jnp.bool_(False))
        lines.append(m)
    return rs0, rs, jax.tree.map(lambda *a: np.concatenate(a), *lines)


def assert_same(a, b):
    (_, rs_a, m_a), (_, rs_b, m_b) = a, b
    ta, tb = evolution.state_to_tree(rs_a), evolution.state_to_tree(rs_b)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    assert m_a.keys() == m_b.keys()
    for k in m_a:  # float32 bits, not approximately
        np.testing.assert_array_equal(m_a[k], m_b[k], err_msg=k)


def batch_stops(cfg, evaluator, rs0):
    """Replay the sequential run; count where a batch of
    ``speculative_batch`` children would stop: ``(best changed, partner
    overwritten, batches)``."""
    ga_cfg = evolution._ga_config(cfg)
    low, high = (jnp.asarray(b) for b in cfg.gene_bounds())
    fp = evolution.fitness_params(cfg.fitness_params)

    def evaluate(genes):
        return evaluator(genes, fp, cfg.fitness, cfg.oscillator)

    @jax.jit
    def step(ga):
        key_sel = jax.random.split(ga.key, 4)[1]
        best, partners, worst = ssga.select(key_sel, ga.fitness, 1)
        return ssga.generation(ga, evaluate, ga_cfg, low, high)[0], (
            best,
            partners[0],
            worst[0],
        )

    ga, rows = rs0.ga, []
    for _ in range(cfg.evolution.generations):
        ga, row = step(ga)
        rows.append([int(x) for x in row])
    width, chunk = cfg.evolution.speculative_batch, cfg.run.chunk
    best_stops = partner_stops = batches = 0
    start = 0
    for g, (best, partner, _) in enumerate(rows):
        first = g == start or g % chunk == 0 or g - start == width
        if not first:
            if best != rows[start][0]:
                best_stops += 1
                first = True
            elif partner in [w for _, _, w in rows[start:g]]:
                partner_stops += 1
                first = True
        if first:
            start, batches = g, batches + 1
    return best_stops, partner_stops, batches


@pytest.fixture(scope="module")
def toy_runs():
    cfg = make_cfg()
    return cfg, run_chunks(cfg, toy), run_chunks(off(cfg), toy)


def test_speculative_equals_sequential_partner_overwritten(toy_runs):
    cfg, on, seq = toy_runs
    assert_same(on, seq)
    best_stops, partner_stops, batches = batch_stops(cfg, toy, on[0])
    # N = 16 and B = 16: partner slots are overwritten within a batch often.
    assert partner_stops >= 5
    assert batches < cfg.evolution.generations / 2  # batches did run wide
    assert np.all(on[2]["valid"])


def test_speculative_equals_sequential_best_changes_often():
    cfg = make_cfg(population=24, generations=200, chunk=50, batch=8)
    on, seq = run_chunks(cfg, climb), run_chunks(off(cfg), climb)
    assert_same(on, seq)
    best_stops, _, _ = batch_stops(cfg, climb, on[0])
    assert best_stops >= 40
    best = on[2]["best"]
    assert np.count_nonzero(np.diff(best) < 0) >= 40  # a new best often


def test_stop_inside_a_batch_and_partial_chunk():
    # 45 of 50 generations in chunks of 20 with batches of 8: the stop falls
    # inside a batch and the last chunk's tail is no-ops, as in the scan.
    cfg = make_cfg(population=12, generations=50, chunk=20, batch=8)
    fp = evolution.fitness_params(cfg.fitness_params)
    out = []
    for c in (cfg, off(cfg)):
        rs = evolution._initial_fn(c, toy, False)(jax.random.key(5), fp)
        chunk = evolution._chunk_fn(c, toy, False)
        lines = []
        for _ in range(3):
            rs, m = chunk(rs, fp, jnp.int32(45), jnp.int32(0), jnp.bool_(False),
                           jnp.bool_(False))
            lines.append(m)
        out.append((None, rs, jax.tree.map(lambda *a: np.concatenate(a), *lines)))
    assert_same(*out)
    assert int(out[0][1].ga.generation) == 45
    assert out[0][2]["valid"].sum() == 45 and not out[0][2]["valid"][45:].any()


def test_resume_inside_a_batch_equals_uninterrupted(tmp_path):
    cfg = make_cfg(population=12, generations=60, chunk=10, batch=8)
    kw = dict(progress=False, evaluator=toy, log=lambda s: None)
    evolution.evolve(cfg, tmp_path / "a", **kw)
    evolution.evolve(off(cfg), tmp_path / "seq", **kw)
    # Stopped at 23: inside the chunk 20-30 and inside its batch 20-27;
    # resumed, the chunks then run 23-33, 33-43, ...
    assert evolution.evolve(cfg, tmp_path / "b", until=23, **kw).generation == 23
    assert evolution.resume(tmp_path / "b", **kw).status == "finished"
    for other in ("b", "seq"):
        a, b = tmp_path / "a", tmp_path / other
        ta = checkpoint.restore(a / "checkpoints")[1]
        tb = checkpoint.restore(b / "checkpoints")[1]
        for k in ta:
            np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
        assert (a / "metrics.jsonl").read_text() == (b / "metrics.jsonl").read_text()


def test_real_planar_fitness_bit_for_bit():
    # The walker's fitness is vmapped per genome: a batch of B gives each
    # genome the float32 bits of a batch of one on CPU, so the runs agree.
    base = make_cfg(population=8, generations=24, chunk=12, batch=6)
    fc = dataclasses.replace(base.fitness, n_steps=30, warmup_steps=10)
    cfg = dataclasses.replace(base, fitness=fc)
    ev = evolution.default_evaluator(cfg)
    on, seq = run_chunks(cfg, ev), run_chunks(off(cfg), ev)
    assert_same(on, seq)
    assert np.all(on[2]["best"] < fitness.WORST_FITNESS)


def test_on_by_default_and_old_run_folders_keep_the_sequential_loop(tmp_path):
    """A new config is speculative; a config.json written before the key
    existed (runs until 2026-12-20) resumes generation by generation."""
    assert config.preset("quick").evolution.speculative is True
    assert config.preset("paper").evolution.speculative is True
    cfg = make_cfg()
    d = config.to_dict(cfg)
    del d["evolution"]["speculative"], d["evolution"]["speculative_batch"]
    assert config.from_dict(d).evolution.speculative is True  # a new TOML
    old = config.from_stored(d)
    assert old.evolution.speculative is False
    assert old.evolution.speculative_batch == config.EvolutionConfig().speculative_batch
    assert evolution._speculative_width(old, False) == 0
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    (run_dir / runfolder.CONFIG_FILE).write_text(
        json.dumps({"kind": "run", "config": d, "layout_version": 1})
    )
    assert runfolder.read_config(run_dir)[1].evolution.speculative is False


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("speculative_batch", 0, "speculative_batch must be >= 1"),
        ("speculative_batch", 2.5, "speculative_batch"),
        ("speculative", "yes", "speculative"),
    ],
)
def test_bad_settings_are_config_errors(key, value, match):
    with pytest.raises(ConfigError, match=match):
        config.from_dict({"preset": "quick", "evolution": {key: value}})


def test_width_is_zero_where_the_loop_is_sequential():
    cfg = make_cfg(batch=500)
    assert evolution._speculative_width(cfg, False) == cfg.run.chunk
    assert evolution._speculative_width(cfg, True) == 0  # a sweep
    assert evolution._speculative_width(off(cfg), False) == 0
    k4 = dataclasses.replace(cfg.evolution, children=4)
    assert evolution._speculative_width(dataclasses.replace(cfg, evolution=k4), 0) == 0
