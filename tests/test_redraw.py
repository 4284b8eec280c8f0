"""Fresh draws of the 3-D evaluation (``physics.redraw_every``, issue 21).

Tiny: populations of 6, 2-3 starts, horizons of 0.3-0.5 s, MuJoCo C.
"""

import dataclasses
import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo.body import fitness3d, humanoid, physics, walk3d
from cpgevo.cpg import oscillator
from cpgevo.errors import ConfigError
from cpgevo.evolve import checkpoint, config, evolution, halloffame
from cpgevo.measure import terms as fterms


def tiny(**phys):
    p = {"seconds": 0.3, "starts": 2, "impl": "c", "redraw_every": 2}
    p.update(phys)
    return config.from_dict(
        {
            "preset": "quick3d",
            "evolution": {"population": 6, "generations": 5, "children": 2, "seed": 3},
            "run": {
                "chunk": 3,
                "checkpoint_every": 3,
                "log_every": 1,
                "figures": False,
            },  # fmt: skip
            "fitness": {"warmup_steps": 10},
            "physics": p,
        }
    )


def quiet(**kw):
    return dict(progress=False, log=lambda s: None, **kw)


@pytest.fixture(scope="module")
def genes():
    d = Path(__file__).parent / "fixtures"
    return jnp.asarray(
        np.stack([json.loads((d / f).read_text())["genes"]
                  for f in ("walking_genome_3d.json", "walking_genome.json")]),
        jnp.float32,
    )  # fmt: skip


def scores(ph, genes, draw):
    ev = fitness3d.evaluator(ph, 0)
    fp, fc = fterms.default_params(), fterms.default_config()
    osc = oscillator.default_params()
    f = jax.jit(lambda g, d: ev(g, fp, fc, osc, draw=d))
    return np.asarray(f(genes, jnp.int32(draw))[0])


@pytest.mark.parametrize("disturbed", [False, True])
def test_draw_zero_is_the_fixed_runs_draw_and_others_differ(genes, disturbed):
    """Draw 0 through the host callbacks scores bit for bit as the run's one
    draw (constants); draw 1 draws other starts (and disturbances)."""
    extra = {"push_impulse": 3.0, "push_window": (0.1, 0.2), "latency": 1,
             "mass_range": 0.2} if disturbed else {}  # fmt: skip
    ph = physics.PhysicsConfig(kind="3d", impl="c", seconds=0.5, starts=3,
                               joint_noise=0.05, redraw_every=1, **extra)  # fmt: skip
    fixed = physics.PhysicsConfig(**{**ph.__dict__, "redraw_every": 0})
    plain = fitness3d.walk_metrics(np.asarray(genes), fixed)["fitness"]
    np.testing.assert_array_equal(scores(ph, genes, 0), plain)
    assert not np.array_equal(scores(ph, genes, 1), plain)
    robot = walk3d.env(fitness3d.env_config(fterms.default_config())).robot
    q0, _ = fitness3d.starts(ph, 0, robot, 0)
    q1, _ = fitness3d.starts(ph, 0, robot, 1)
    np.testing.assert_array_equal(q0[0], q1[0])  # start 0 stands in every draw
    assert not np.array_equal(q0[1:], q1[1:])
    if disturbed:
        d0, d1 = fitness3d.disturbances(ph, 0, 0), fitness3d.disturbances(ph, 0, 1)
        assert d0[0] == d1[0] == walk3d.NO_DISTURBANCE and d0[1:] != d1[1:]


def test_the_starts_stream_of_draw_zero_is_unchanged():
    robot = walk3d.env(fitness3d.env_config(fterms.default_config())).robot
    a = humanoid.starts(robot, 4, 0.02, 0.1, 7, stream="run")
    b = humanoid.starts(robot, 4, 0.02, 0.1, 7, stream="run", draw=0)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_chunk_plan_ends_chunks_at_blocks():
    cfg = tiny()  # R = 2, chunk 3, 5 generations
    assert evolution._chunk_plan(cfg, 0, 5) == (2, 0, False)
    assert evolution._chunk_plan(cfg, 2, 5) == (4, 1, True)
    assert evolution._chunk_plan(cfg, 4, 5) == (5, 2, True)
    fixed = tiny(redraw_every=0)
    assert evolution._chunk_plan(fixed, 0, 5) == (5, 0, False)


@pytest.fixture(scope="module")
def redrawn(tmp_path_factory):
    path = tmp_path_factory.mktemp("redraw") / "run"
    evolution.evolve(tiny(), path, **quiet())
    return path


def test_a_new_block_walks_the_population_again(redrawn):
    """At a block's start every genome is scored on the new draw: the
    checkpoint of generation 4 holds a population whose fitness is the
    evaluator's on draw 1 (generations 2-3), not the scores of draw 0; so
    does the final one on draw 2."""
    cfg = tiny()
    ev = evolution.default_evaluator(cfg)
    fp = evolution.fitness_params(cfg.fitness_params)
    f = jax.jit(lambda g, d: ev(g, fp, cfg.fitness, cfg.oscillator, draw=d))
    for step, draw in ((4, 1), (5, 2)):
        gen, tree, _, _ = checkpoint.restore(redrawn / "checkpoints", step=step)
        assert gen == step
        got = np.asarray(f(jnp.asarray(tree["genes"]), jnp.int32(draw))[0])
        np.testing.assert_array_equal(got, tree["fitness"])
        assert not np.array_equal(
            got, np.asarray(f(jnp.asarray(tree["genes"]), jnp.int32(0))[0])
        )


def test_resumed_redrawn_run_equals_uninterrupted(tmp_path, redrawn):
    part = tmp_path / "part"
    # Stopped at block boundaries, before their re-walk.
    evolution.evolve(tiny(), part, until=2, **quiet())
    evolution.resume(part, until=4, **quiet())
    assert evolution.resume(part, **quiet()).status == "finished"
    a = checkpoint.restore(redrawn / "checkpoints")[1]
    b = checkpoint.restore(part / "checkpoints")[1]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert (redrawn / "metrics.jsonl").read_text() == (
        part / "metrics.jsonl"
    ).read_text()


def restarting(below: float):
    cfg = tiny()
    ev = {**cfg.evolution.__dict__, "strategy": "cma_es", "restart_below": below,
          "restart_after": 2}  # fmt: skip
    # d_v 2 m/s: every 0.3 s walk is slower than restart_below = 1 of it.
    fp = dataclasses.replace(cfg.fitness_params, desired_speed=2.0)
    return dataclasses.replace(
        cfg, evolution=config.EvolutionConfig(**ev), fitness_params=fp
    )


@pytest.fixture(scope="module")
def restarted(tmp_path_factory):
    """A tiny cma_es run that restarts at every block (its 0.3 s walks are
    slower than d_v = 2 m/s), one that never does, and what the first logged."""
    d = tmp_path_factory.mktemp("restart")
    lines = []
    evolution.evolve(restarting(1.0), d / "on", progress=False, log=lines.append)
    evolution.evolve(restarting(0.0), d / "off", **quiet())
    return d / "on", d / "off", lines


def test_a_strategy_restarts_at_each_block_whose_best_stands(restarted):
    """With restart_below the run restarts at generations 2 and 4 (the block
    starts) and says so; up to the first block it is the run without
    restarts, line for line, and after it another run."""
    on, off, lines = restarted
    notes = [s for s in lines if "the strategy restarts" in s]
    assert [s.split("generation ")[1].split(":")[0] for s in notes] == ["2", "4"]
    assert "at the run's start with sigma 0.2" in notes[0] and "\n" not in notes[0]
    a = (on / "metrics.jsonl").read_text().splitlines()
    b = (off / "metrics.jsonl").read_text().splitlines()
    assert a[:3] == b[:3] and a[3:] != b[3:]
    std_on = checkpoint.restore(on / "checkpoints")[1]["es.std"]
    std_off = checkpoint.restore(off / "checkpoints")[1]["es.std"]
    assert float(std_on) != pytest.approx(float(std_off))


def test_a_restart_waits_restart_after_generations():
    """The restart test: slower than restart_below of d_v or fallen from
    every start, and the strategy run at least restart_after generations
    since it (re)started."""
    cfg = restarting(0.5)  # restart_after 2
    names = cfg.term_names
    terms = np.zeros((3, 6, len(names)), np.float32)
    terms[:, 0, names.index("forward_speed")] = [0.9, 1.1, 1.1]  # d_v 2
    terms[:, 0, names.index("upright_fraction")] = [1.0, 0.5, 0.0]  # 3rd falls
    for counter, want in ((1, [False] * 3), (2, [True, False, True]),
                          (9, [True, False, True])):  # fmt: skip
        got = evolution._stands(terms, np.float32(2.0), np.int32(counter), cfg)
        assert list(got) == want


def test_a_resumed_restarting_run_equals_uninterrupted(tmp_path, restarted):
    """Stopped at a block start (before its restart) and resumed: the same
    restarts, the same states and metrics."""
    part = tmp_path / "part"
    evolution.evolve(restarting(1.0), part, until=2, **quiet())
    evolution.resume(part, until=4, **quiet())
    assert evolution.resume(part, **quiet()).status == "finished"
    a = checkpoint.restore(restarted[0] / "checkpoints")[1]
    b = checkpoint.restore(part / "checkpoints")[1]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert (restarted[0] / "metrics.jsonl").read_text() == (
        part / "metrics.jsonl"
    ).read_text()


def test_restarts_need_fresh_draws():
    with pytest.raises(ConfigError, match="set physics.redraw_every > 0") as e:
        config.from_dict({"preset": "cma3d", "evolution": {"restart_below": 0.3},
                          "physics": {"redraw_every": 0}})  # fmt: skip
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    "strategy, match",
    [("ssga", "needs a strategy whose step size adapts"), ("open_es", "not 'open_es'")],
)
def test_3d_restarts_need_an_adapting_step_size(strategy, match):
    with pytest.raises(ConfigError, match=match) as e:
        config.from_dict({"preset": "cma3d", "evolution": {
            "restart_below": 0.3, "strategy": strategy}})  # fmt: skip
    assert "\n" not in str(e.value)


def test_redrawn_sweep_runs(tmp_path):
    sweep = config.sweep_from_dict(
        tiny(hall_of_fame=2),
        {"runs": [{"name": "a"}, {"name": "fast", "desired_speed": 0.2}]},
    )
    r = evolution.run_sweep(sweep, tmp_path / "s", **quiet())
    assert r.status == "finished" and len(r.best_fitness) == 2
    for name in ("a", "fast"):
        best = json.loads((tmp_path / "s" / "runs" / name / "best.json").read_text())
        assert best["hall_of_fame"]["draws"] >= 2


# --- the hall of fame (physics.hall_of_fame) -------------------------------------


def test_hall_update_ranks_means_and_skips_clones():
    """Members add the new draw; the population's best join with two draws
    (old + new), a clone of a member or of a better newcomer does not; the
    best means stay, best first."""
    g = lambda *v: jnp.asarray(v, jnp.float32)[:, None] * jnp.ones((1, 2))  # noqa: E731
    hall = (g(7.0, 0.0), g(1.0, 0.0)[:, 0], jnp.zeros((2, 1)),
            jnp.asarray([1, 0], jnp.int32))  # fmt: skip
    walked = (g(0.5, 9.0)[:, 0], jnp.ones((2, 1)))  # member 7: (1 + 0.5) / 2
    genes = g(3.0, 7.0, 3.0, 5.0)
    old = (g(0.2, 0.1, 0.2, 0.9)[:, 0], jnp.ones((4, 1)))
    new = (g(0.4, 0.1, 0.4, 0.0)[:, 0], jnp.ones((4, 1)))
    gh, fh, th, nh = halloffame.update(hall, walked, genes, old, new)
    # Candidates: 7 (a member: 1.5 over 2), 3 (0.6 over 2; its clone at row 2
    # left out), 7's population row left out as a member.
    np.testing.assert_array_equal(gh[:, 0], [3.0, 7.0])
    np.testing.assert_allclose(np.asarray(fh), [0.6, 1.5], rtol=1e-6)
    np.testing.assert_array_equal(nh, [2, 2])
    np.testing.assert_array_equal(th[:, 0], [2.0, 1.0])
    np.testing.assert_allclose(np.asarray(halloffame.mean(fh, nh)), [0.3, 0.75])


def hall_cfg(h=2):
    """``tiny`` with a hall of ``h``, 6 generations and chunks of one
    generation: the last block (generations 4-5) takes two chunks, and only
    the run's last chunk may close the hall."""
    cfg = tiny(hall_of_fame=h)
    return dataclasses.replace(
        cfg,
        run=dataclasses.replace(cfg.run, chunk=1),
        evolution=dataclasses.replace(cfg.evolution, generations=6),
    )


@pytest.fixture(scope="module")
def hall_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("hall") / "run"
    evolution.evolve(hall_cfg(), path, **quiet())
    return path


def test_hall_of_fame_leaves_the_search_alone(hall_run, tmp_path):
    """The same run without a hall: the same metrics and final population,
    bit for bit; only best.json's choice may differ."""
    plain = tmp_path / "plain"
    evolution.evolve(hall_cfg(0), plain, **quiet())
    assert (hall_run / "metrics.jsonl").read_text() == (
        plain / "metrics.jsonl"
    ).read_text()
    a = checkpoint.restore(plain / "checkpoints")[1]
    b = checkpoint.restore(hall_run / "checkpoints")[1]
    assert set(b) - set(a) == set(evolution.HALL_FIELDS)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_hall_scores_are_sums_over_the_last_draws(hall_run):
    """A member walked on n draws holds the evaluator's scores summed over the
    last n (a member joins with the block that ended and the new one, then
    gains one a block; 6 generations in blocks of 2 end with draw 3, after
    the last block's draw 2, once); best.json is the best mean."""
    cfg = hall_cfg()
    tree = checkpoint.restore(hall_run / "checkpoints")[1]
    n = tree["hof_n"]
    assert np.all(n >= 2) and np.all(n <= 4)
    ev = evolution.default_evaluator(cfg)
    fp = evolution.fitness_params(cfg.fitness_params)
    f = jax.jit(lambda g, d: ev(g, fp, cfg.fitness, cfg.oscillator, draw=d))
    genes = jnp.asarray(tree["hof_genes"])
    on = {d: np.asarray(f(genes, jnp.int32(d))[0]) for d in range(4)}
    for i, k in enumerate(n):
        total = np.float32(0)
        for d in range(4 - k, 4):
            total = np.float32(total + on[d][i]) if d > 4 - k else on[d][i]
        np.testing.assert_allclose(tree["hof_fitness"][i], total, rtol=1e-6)
    best = json.loads((hall_run / "best.json").read_text())
    means = tree["hof_fitness"] / n
    h = int(np.argmin(means))
    np.testing.assert_array_equal(np.float32(best["genes"]), tree["hof_genes"][h])
    assert best["fitness"] == pytest.approx(float(means[h]))
    assert best["hall_of_fame"]["draws"] == int(n[h])
    assert best["hall_of_fame"]["last_draw_best"]["fitness"] == pytest.approx(
        float(tree["fitness"].min())
    )


def test_resumed_hall_run_equals_uninterrupted(tmp_path, hall_run):
    part = tmp_path / "part"
    evolution.evolve(hall_cfg(), part, until=2, **quiet())
    evolution.resume(part, until=4, **quiet())
    assert evolution.resume(part, **quiet()).status == "finished"
    a = checkpoint.restore(hall_run / "checkpoints")[1]
    b = checkpoint.restore(part / "checkpoints")[1]
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert json.loads((hall_run / "best.json").read_text()) == json.loads(
        (part / "best.json").read_text()
    )


def test_a_finished_hall_run_is_not_extended(tmp_path, hall_run, capsys):
    """Its last chunk walked the hall on the draw after the last block, which
    more generations would walk again: refused in one line, nothing written."""
    import shutil

    from cpgevo import cli

    done = tmp_path / "done"
    shutil.copytree(hall_run, done)
    before = {p.name: p.read_bytes() for p in done.iterdir() if p.is_file()}
    steps = checkpoint.list_steps(done / "checkpoints")
    with pytest.raises(ConfigError, match="finished with a hall of fame") as e:
        evolution.resume(done, generations=8, **quiet())
    assert "\n" not in str(e.value) and "--init-from" in str(e.value)
    assert cli.main(["resume", str(done), "--generations", "8"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "finished with a hall of fame" in err[0]
    assert {p.name: p.read_bytes() for p in done.iterdir() if p.is_file()} == before
    assert checkpoint.list_steps(done / "checkpoints") == steps


@pytest.mark.parametrize(
    "values, message",
    [
        ({"redraw_every": -1}, "redraw_every must be an integer >= 0"),
        ({"redraw_every": 1.5}, "redraw_every must be an integer >= 0"),
        ({"redraw_every": 2, "starts": 1}, "needs starts >= 2"),
        ({"redraw_every": 2, "kind": "planar"}, 'needs kind = "3d"'),
        ({"redraw_every": 2, "hall_of_fame": -1}, "hall_of_fame must be an integer"),
        ({"redraw_every": 2, "hall_of_fame": 1.5}, "hall_of_fame must be an integer"),
        ({"hall_of_fame": 4}, "hall_of_fame needs redraw_every > 0"),
    ],
)
def test_bad_redraw_is_one_line(values, message):
    with pytest.raises(ConfigError, match=message) as e:
        physics.PhysicsConfig(**{"kind": "3d", **values})
    assert "\n" not in str(e.value)


def test_drawn_disturbed_closed_loop(genes):
    """The closed loop (MuJoCo C, a host call per cycle) takes the draw's
    disturbances from the host: draw 0 scores as the fixed draw, bit for
    bit, and another draw differs."""
    ph = physics.PhysicsConfig(kind="3d", impl="c", seconds=0.3, starts=2,
                               feedback="roll:hip_roll:0.5", push_impulse=3.0,
                               push_window=(0.1, 0.15), latency=1, imu_noise=0.05,
                               redraw_every=1)  # fmt: skip
    fixed = physics.PhysicsConfig(**{**ph.__dict__, "redraw_every": 0})
    g = genes[:1]
    plain = fitness3d.walk_metrics(np.asarray(g), fixed)["fitness"]
    np.testing.assert_array_equal(scores(ph, g, 0), plain)
    assert scores(ph, g, 3)[0] != plain[0]


@pytest.mark.slow
def test_drawn_disturbances_in_mjx(genes):
    """MJX takes the draw's model fields, pushes and latencies as arrays from
    one host callback: draw 0 walks as the fixed disturbances, bit for bit
    (one program holds both), and another draw differs."""
    ph = physics.PhysicsConfig(kind="3d", impl="mjx", seconds=0.2, starts=2,
                               push_impulse=3.0, push_window=(0.05, 0.1), latency=1,
                               mass_range=0.2, redraw_every=1)  # fmt: skip
    env = walk3d.env(fitness3d.env_config(fterms.default_config()))
    q, v = (jnp.asarray(x, jnp.float32) for x in fitness3d.starts(ph, 0, env.robot))
    targets = jnp.asarray(walk3d.servo_targets(env, np.asarray(genes[:1]), 20))
    targets = jnp.repeat(targets, 2, axis=0)
    dists_of = functools.partial(fitness3d.disturbances, ph, 0)

    @jax.jit
    def both(d):
        fixed = walk3d.observe_mjx(env, q, v, targets, dists_of(0))
        return fixed, walk3d.observe_mjx(env, q, v, targets, dists_of, draw=d)

    fixed, drawn = both(jnp.int32(0))
    np.testing.assert_array_equal(np.asarray(fixed), np.asarray(drawn))
    other = np.asarray(both(jnp.int32(3))[1])
    np.testing.assert_array_equal(other[0], np.asarray(fixed)[0])  # start 0: none
    assert not np.array_equal(other[1], np.asarray(fixed)[1])
