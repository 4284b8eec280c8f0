"""Evolution strategies from evosax behind the driver (``[evolution] strategy``):
the archive on a toy problem, a planar run resumed bit for bit, a sweep, the
config checks, and old config.json files (issue 21)."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo.errors import ConfigError
from cpgevo.evolve import checkpoint, config, evolution, runfolder, ssga, strategy

sys.path.insert(0, str(Path(__file__).parent))
from test_evolution import again, final_state, run, tiny, toy  # noqa: E402

G, N, LAMBDA, GENERATIONS = 53, 12, 8, 40
LOW = jnp.asarray(np.linspace(-3.0, 0.0, G), jnp.float32)
HIGH = LOW + jnp.asarray(np.linspace(0.5, 10.0, G), jnp.float32)
TARGET = LOW + 0.3 * (HIGH - LOW)


def sphere(genes):
    """A sphere in normalised units, every 7th candidate a NaN; six terms."""
    f = jnp.sum(((genes - TARGET[None, :]) / (HIGH - LOW)[None, :]) ** 2, -1)
    f = jnp.where(jnp.arange(genes.shape[0]) % 7 == 3, jnp.nan, f)
    return f, jnp.stack([f] * 6, -1)


@pytest.fixture(scope="module", params=list(strategy.ALGORITHMS))
def searched(request):
    """``(name, initial state, states[t], candidates[t, lambda, G], metrics)``
    of GENERATIONS generations on the sphere, in one jitted scan."""
    cfg = strategy.ESConfig(request.param, LAMBDA, 0.1)
    genes = jax.random.uniform(jax.random.key(0), (N, G), minval=LOW, maxval=HIGH)
    fit, terms = sphere(genes)
    s0 = strategy.init(jax.random.key(1), genes, fit, terms, cfg, LOW, HIGH)

    def body(s, _):
        children, z, s = strategy.ask(s, cfg, LOW, HIGH)
        f, t = sphere(children)
        s = strategy.tell(s, cfg, children, z, f, t)
        return s, (s.fitness, children, strategy.summary(s))

    final, (fits, children, metrics) = jax.jit(
        lambda s: jax.lax.scan(body, s, None, length=GENERATIONS)
    )(s0)
    return request.param, s0, final, fits, children, metrics


def test_the_archive_improves_and_never_gets_worse(searched):
    name, s0, final, fits, children, metrics = searched
    best = np.asarray(metrics["best"])
    assert np.all(np.diff(best) <= 0), name
    assert best[-1] < 0.6 * float(s0.fitness[0]), (name, best[[0, -1]])
    # The archive is the N best seen, best first; NaN candidates never enter it.
    assert np.all(np.diff(np.asarray(fits), axis=1) >= 0)
    assert np.all(np.isfinite(np.asarray(final.fitness)))
    assert int(final.generation) == GENERATIONS


def test_candidates_stay_inside_the_bounds(searched):
    name, _, _, _, children, _ = searched
    c = np.asarray(children)
    assert np.all(c >= np.asarray(LOW)) and np.all(c <= np.asarray(HIGH)), name
    assert np.asarray(c).std(axis=(0, 1)).min() > 0  # they do search every gene


def test_summary_has_the_ssga_keys_and_dtypes(searched):
    _, s0, final, *_ = searched
    ours = jax.eval_shape(strategy.summary, final)
    theirs = jax.eval_shape(
        ssga.summary, ssga.init(s0.key, s0.genes, s0.fitness, s0.terms)
    )
    assert jax.tree.map(lambda a: (a.shape, a.dtype), ours) == jax.tree.map(
        lambda a: (a.shape, a.dtype), theirs
    )


def test_init_starts_the_mean_at_the_best_with_sigma(searched):
    name, s0, *_ = searched
    z_best = (s0.genes[0] - LOW) / (HIGH - LOW)
    np.testing.assert_allclose(s0.es["mean"], z_best, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(s0.es["std"], 0.1)
    assert float(s0.fitness[0]) == float(jnp.min(s0.fitness))


def test_a_restart_starts_afresh_at_the_archive_best(searched):
    """``restart``: the archive and fitness kept, the strategy's mean at the
    archive's best with the restart's step size, the key advanced; the next
    candidates are the fresh strategy's, not the old one's."""
    name, _, final, *_ = searched
    if name == "open_es":  # its step size is constant (restarts refuse it)
        return
    cfg = strategy.ESConfig(name, LAMBDA, 0.1)
    r = strategy.restart(final, cfg, 0.3, LOW, HIGH)
    np.testing.assert_array_equal(r.genes, final.genes)
    np.testing.assert_array_equal(r.fitness, final.fitness)
    keys = (jax.random.key_data(k) for k in (r.key, final.key))
    assert not np.array_equal(*keys)
    z_best = (final.genes[0] - LOW) / (HIGH - LOW)
    np.testing.assert_allclose(r.es["mean"], z_best, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(r.es["std"], 0.3)
    assert set(r.es) == set(final.es)
    z_old = strategy.ask(final, cfg, LOW, HIGH)[1]
    z_new = strategy.ask(r, cfg, LOW, HIGH)[1]
    spread = lambda z: float(jnp.mean(jnp.std(z - z_best[None], axis=0)))  # noqa: E731
    assert spread(z_new) > 1.5 * spread(z_old)


def test_a_restart_from_the_start_begins_at_the_initial_mean():
    """With ``origin`` the initial mean is kept through ask and tell (and in
    the checkpoint layout), and a restart begins there, not at the best."""
    cfg = strategy.ESConfig("cma_es", LAMBDA, 0.1, origin=True)
    genes = jax.random.uniform(jax.random.key(0), (N, G), minval=LOW, maxval=HIGH)
    fit, terms = sphere(genes)
    s = strategy.init(jax.random.key(1), genes, fit, terms, cfg, LOW, HIGH)
    z0 = np.asarray(s.es["origin"])
    for _ in range(3):
        children, z, s = strategy.ask(s, cfg, LOW, HIGH)
        s = strategy.tell(s, cfg, children, z, *sphere(children))
    np.testing.assert_array_equal(s.es["origin"], z0)
    assert not np.allclose(s.es["mean"], z0)
    r = strategy.restart(s, cfg, 0.25, LOW, HIGH)
    np.testing.assert_array_equal(r.es["mean"], z0)
    np.testing.assert_allclose(r.es["std"], 0.25)
    assert int(r.es["generation_counter"]) == 0
    assert "es.origin" in strategy.spec(cfg, G)
    assert "es.origin" not in strategy.spec(strategy.ESConfig("cma_es", LAMBDA), G)


def small_planar(**evolution):
    """A tiny planar run of the real walker (T = 40 + 10 steps)."""
    return config.from_dict(
        {
            "preset": "quick",
            "evolution": {
                "population": 8,
                "generations": 6,
                "children": 4,
                "seed": 2,
                "strategy": "cma_es",
                **evolution,
            },
            "run": {"chunk": 2, "checkpoint_every": 2, "log_every": 1},
            "fitness": {"n_steps": 40, "warmup_steps": 10},
        }
    )


@pytest.fixture(scope="module")
def planar_runs(tmp_path_factory):
    """A cma_es run of the planar walker, and the same stopped at 4 and resumed."""
    d = tmp_path_factory.mktemp("planar")
    kw = dict(progress=False, log=lambda s: None)
    a = evolution.evolve(small_planar(), d / "a", **kw)
    b = evolution.evolve(small_planar(), d / "b", until=4, **kw)
    assert b.status == "stopped" and not (d / "b" / "best.json").exists()
    c = evolution.resume(d / "b", **kw)
    return d / "a", d / "b", a, c


def test_a_planar_cma_es_run_finishes_and_writes_best_json(planar_runs):
    a, _, res, _ = planar_runs
    assert res.status == "finished" and res.generation == 6
    best = json.loads((a / "best.json").read_text())
    assert len(best["genes"]) == 53 and best["generation"] == 6
    tree = final_state(a)
    assert best["fitness"] == pytest.approx(float(tree["fitness"].min()))
    assert {"es.mean", "es.C", "es.std"} <= set(tree)
    # The checkpoint has the layout resume expects (runfolder.state_spec).
    ok, why = checkpoint.verify(
        a / "checkpoints" / "6", runfolder.state_spec(small_planar(), None)
    )
    assert ok, why
    rows = runfolder.read_metrics(a / "metrics.jsonl")
    assert [r["generation"] for r in rows] == list(range(7))
    best = [r["best"] for r in rows]
    assert all(b1 <= b0 for b0, b1 in zip(best, best[1:], strict=False))


def test_a_resumed_cma_es_run_equals_the_uninterrupted_one(planar_runs):
    a, b, _, resumed = planar_runs
    assert resumed.status == "finished"
    ta, tb = final_state(a), final_state(b)
    assert set(ta) == set(tb)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    assert (a / "metrics.jsonl").read_text() == (b / "metrics.jsonl").read_text()
    assert json.loads((a / "best.json").read_text()) == json.loads(
        (b / "best.json").read_text()
    )


def test_an_ssga_checkpoint_is_not_a_strategy_layout(planar_runs, tmp_path):
    a, *_ = planar_runs
    ssga_cfg = small_planar(strategy="ssga")
    ok, _ = checkpoint.verify(
        a / "checkpoints" / "6", runfolder.state_spec(ssga_cfg, None)
    )
    assert not ok
    # And the strategy cannot change on resume.
    with pytest.raises(ConfigError, match="evolution.strategy"):
        evolution.resume(
            a, cfg=ssga_cfg, allow_change=["evolution.strategy"], progress=False
        )


def test_a_sweep_with_a_strategy_resumes_and_matches_its_single_runs(tmp_path):
    base = tiny(evolution={"strategy": "snes", "children": 4})
    sweep = config.sweep_from_dict(
        base, {"runs": [{"name": "a"}, {"name": "b", "seed": 7}]}
    )
    kw = dict(progress=False, evaluator=toy, log=lambda s: None)
    evolution.run_sweep(sweep, tmp_path / "s", **kw)
    evolution.run_sweep(sweep, tmp_path / "r", until=10, **kw)
    assert evolution.resume(tmp_path / "r", **kw).status == "finished"
    ts, tr = final_state(tmp_path / "s"), final_state(tmp_path / "r")
    assert ts["es.mean"].shape == (2, 53)
    for k in ts:
        np.testing.assert_array_equal(ts[k], tr[k], err_msg=k)
    for i, r in enumerate(sweep.runs):
        cfg = tiny(evolution={"strategy": "snes", "children": 4, "seed": r.seed})
        run(cfg, tmp_path / f"single{i}")
        one = json.loads((tmp_path / f"single{i}" / "best.json").read_text())
        member = tmp_path / "s" / "runs" / r.name / "best.json"
        np.testing.assert_allclose(
            one["genes"], json.loads(member.read_text())["genes"], rtol=0, atol=1e-5
        )


@pytest.mark.parametrize(
    "evolution_values, match",
    [
        ({"strategy": "cma-es"}, "unknown strategy 'cma-es' \\(did you mean 'cma_es'"),
        ({"strategy": "de"}, "choose one of ssga, cma_es, sep_cma_es, snes, open_es"),
        ({"sigma": 0.0}, "evolution.sigma must be a finite number > 0"),
        ({"sigma": -0.1, "strategy": "snes"}, "evolution.sigma must be"),
        ({"strategy": "cma_es", "children": 1}, "children must be >= 2 with"),
        ({"strategy": "open_es", "children": 5}, "must be even with strategy"),
        ({"strategy": 3}, "evolution.strategy: expected a string"),
        ({"strategy": "cma_es", "restart_below": 1.5}, "restart_below must be in"),
        ({"strategy": "cma_es", "restart_sigma": 0}, "restart_sigma must be a"),
        ({"restart_after": 0}, "restart_after must be an integer >= 1"),
        ({"restart_from": "begin"}, "restart_from: unknown 'begin'"),
    ],
)
def test_bad_strategy_settings_are_one_line(evolution_values, match):
    with pytest.raises(ConfigError, match=match) as err:
        config.from_dict({"preset": "quick", "evolution": evolution_values})
    assert "\n" not in str(err.value)


def test_a_bad_strategy_in_a_toml_names_the_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('[evolution]\nstrategy = "snes"\nchildren = 1\n')
    with pytest.raises(ConfigError) as err:
        config.load(path)
    assert str(err.value).startswith(f"{path}: evolution.children must be >= 2")


def test_the_default_is_the_paper_ssga():
    paper = config.preset("paper")
    assert paper.evolution.strategy == "ssga" and paper.evolution.children == 1
    assert strategy.from_evolution(paper.evolution) is None
    assert not any(k.startswith("es.") for k in runfolder.state_spec(paper, None))
    text = config.to_toml(config.preset("quick"))
    assert 'strategy = "ssga"' in text and "sigma = 0.1" in text


def test_an_old_config_json_without_the_fields_still_resumes(tmp_path):
    d = tmp_path / "old"
    run(tiny(), d, until=10)
    record = json.loads((d / "config.json").read_text())
    for key in ("strategy", "sigma", "restart_below", "restart_sigma",
                "restart_after", "restart_from"):  # fmt: skip
        del record["config"]["evolution"][key]
    (d / "config.json").write_text(json.dumps(record))
    assert config.from_dict(record["config"]) == tiny()
    assert again(d).status == "finished"


def test_importing_cpgevo_does_not_import_evosax():
    code = (
        "import sys, cpgevo.evolve.evolution, cpgevo.cli; "
        "assert 'evosax' not in sys.modules and 'flax' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
