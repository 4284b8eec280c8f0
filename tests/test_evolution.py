"""The run driver: files, exact resume, signals, config diffs, locks, sweeps.

A stand-in fitness of the real signature keeps these fast; tests/test_experiments
runs the real fitness end to end.
"""

import json
import os
import shutil
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo.errors import CheckpointError, ConfigError, MissingPathError, RunLockedError
from cpgevo.evolve import artifacts, checkpoint, config, evolution, memory, runfolder


def toy(genes, fparams, fitness_config, osc):
    """Six terms from the first genes; Eq. (13)-style weighted sum."""
    x = genes[:, :6]
    target = jnp.stack(
        [fparams.desired_speed, fparams.desired_step_length, 0.0, 0.0, 0.0, 0.0]
    )
    terms = (x - target[None, :]) ** 2 + 0.01 * jnp.sum(genes[:, 6:50] ** 2, -1)[
        :, None
    ]
    return jnp.sum(terms * fparams.weights[None, :], -1), terms


def tiny(**overrides):
    base = {
        "preset": "quick",
        "evolution": {"population": 12, "generations": 30, "children": 1, "seed": 3},
        "run": {
            "chunk": 5,
            "checkpoint_every": 10,
            "log_every": 5,
            "figures": False,
            "keep_checkpoints": 2,
        },
    }
    for section, values in overrides.items():
        base.setdefault(section, {}).update(values)
    return config.from_dict(base)


def run(cfg, path, **kw):
    return evolution.evolve(
        cfg, path, progress=False, evaluator=toy, log=lambda s: None, **kw
    )


def again(path, **kw):
    return evolution.resume(
        path, progress=False, evaluator=toy, log=lambda s: None, **kw
    )


def final_state(path):
    return checkpoint.restore(path / "checkpoints")[1]


def assert_same_run(a, b):
    ta, tb = final_state(a), final_state(b)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    assert (a / "metrics.jsonl").read_text() == (b / "metrics.jsonl").read_text()
    assert json.loads((a / "best.json").read_text()) == json.loads(
        (b / "best.json").read_text()
    )


def test_run_folder_contents(tmp_path):
    res = run(tiny(), tmp_path / "r")
    d = tmp_path / "r"
    assert res.status == "finished" and res.exit_code == 0 and res.generation == 30
    assert checkpoint.list_steps(d / "checkpoints") == [20, 30]
    rows = runfolder.read_metrics(d / "metrics.jsonl")
    assert [r["generation"] for r in rows] == [0, 5, 10, 15, 20, 25, 30]
    assert set(rows[1]) >= {"best", "mean", "terms", "diversity"}
    best = [r["best"] for r in rows]
    assert all(b1 <= b0 for b0, b1 in zip(best, best[1:], strict=False))
    b = json.loads((d / "best.json").read_text())
    assert b["generation"] == 30 and len(b["genes"]) == 53
    assert np.array(b["W"]).shape == (12, 12) and len(b["mu"]) == 3
    assert b["fitness"] == pytest.approx(best[-1])
    assert [s["generation"] for s in b["snapshots"]] == [10, 20, 30]
    assert b["snapshots"][-1]["fitness"] == pytest.approx(b["fitness"])
    assert (
        json.loads((d / "config.json").read_text())["config"]["evolution"]["population"]
        == 12
    )
    text = artifacts.describe(d)
    assert "generation 30 of 30" in text and "best fitness" in text


def test_resume_equals_uninterrupted(tmp_path):
    run(tiny(), tmp_path / "a")
    res = run(tiny(), tmp_path / "b", until=15)
    assert res.status == "stopped" and res.generation == 15
    assert not (tmp_path / "b" / "best.json").exists()
    assert again(tmp_path / "b").status == "finished"
    assert_same_run(tmp_path / "a", tmp_path / "b")


def test_resume_after_kill_and_corrupt_latest(tmp_path):
    # A kill after checkpoint 20 left metrics past it, a torn line and a
    # partial checkpoint folder; then checkpoint 20 itself turns out corrupt.
    run(tiny(), tmp_path / "a")
    b = tmp_path / "b"
    run(tiny(), b, until=25)
    ck = b / "checkpoints"
    assert checkpoint.list_steps(ck) == [20, 25]
    (ck / "25" / "meta.json").write_text("garbage")
    (ck / "30.partial-12345").mkdir()
    with open(b / "metrics.jsonl", "a") as f:
        f.write('{"generation": 27, "be')
    messages = []
    evolution.resume(b, progress=False, evaluator=toy, log=messages.append)
    assert any("checkpoint 25 is unusable" in m for m in messages)
    assert any("from generation 20" in m for m in messages)
    assert (ck / "25").is_dir(), "a bad checkpoint is kept, not deleted"
    assert_same_run(tmp_path / "a", b)


@pytest.mark.parametrize(
    "signum, code",
    [(signal.SIGINT, evolution.EXIT_SIGINT), (signal.SIGTERM, evolution.EXIT_SIGTERM)],
)
def test_signal_checkpoints_and_resumes(tmp_path, signum, code):
    # The run restores the handlers it found: SIG_IGN where the tests were
    # started in the background (`make test &`, nohup), Python's own otherwise.
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    run(tiny(), tmp_path / "a")
    sent = []

    def log(msg):
        if not sent:  # twice: the second must not tear the checkpoint
            sent.append(msg)
            os.kill(os.getpid(), signum)
            os.kill(os.getpid(), signum)

    res = evolution.evolve(
        tiny(), tmp_path / "b", progress=False, evaluator=toy, log=log
    )
    assert res.status == "interrupted" and res.exit_code == code
    assert "cpgevo resume" in res.message
    assert again(tmp_path / "b").status == "finished"
    assert_same_run(tmp_path / "a", tmp_path / "b")
    assert {s: signal.getsignal(s) for s in before} == before


def test_resume_refuses_config_change_with_diff(tmp_path):
    d = tmp_path / "r"
    run(tiny(), d, until=10)
    changed = tiny(evolution={"population": 16, "alpha": 0.02})
    with pytest.raises(ConfigError) as err:
        again(d, cfg=changed)
    msg = str(err.value)
    assert "evolution.population: 12 -> 16" in msg and "evolution.alpha" in msg
    assert "cannot change on resume" in msg
    longer = tiny(run={"log_every": 10})
    with pytest.raises(ConfigError, match="--allow-change run.log_every"):
        again(d, cfg=longer)
    assert again(d, cfg=longer, allow_change=["run.log_every"]).status == "finished"


def test_resume_with_more_generations(tmp_path):
    d = tmp_path / "r"
    run(tiny(), d)
    res = again(d, generations=40)
    assert res.status == "finished" and res.generation == 40
    stored = json.loads((d / "config.json").read_text())
    assert stored["config"]["evolution"]["generations"] == 40
    with pytest.raises(ConfigError, match="at generation 40"):
        again(d, generations=35)
    unchanged = json.loads((d / "config.json").read_text())
    assert unchanged == stored, "a refused resume must not touch config.json"


def test_layout_version_refused(tmp_path):
    d = tmp_path / "r"
    run(tiny(), d, until=10)
    record = json.loads((d / "config.json").read_text())
    record["layout_version"] = 0
    (d / "config.json").write_text(json.dumps(record))
    with pytest.raises(CheckpointError, match="state layout 0"):
        again(d)


def test_existing_missing_and_locked_folders(tmp_path):
    d = tmp_path / "r"
    run(tiny(), d, until=10)
    with pytest.raises(ConfigError, match="already holds a run"):
        run(tiny(), d)
    with pytest.raises(MissingPathError, match="not found"):
        again(tmp_path / "nope")
    with pytest.raises(MissingPathError, match="not a run folder"):
        artifacts.describe(tmp_path)
    with checkpoint.RunLock(d):
        with pytest.raises(RunLockedError, match="another process"):
            again(d)


def test_k_children_batched(tmp_path):
    res = run(tiny(evolution={"children": 4}), tmp_path / "r")
    rows = runfolder.read_metrics(tmp_path / "r" / "metrics.jsonl")
    assert res.status == "finished" and rows[-1]["best"] <= rows[0]["best"]


def sweep_cfg():
    base = tiny()
    return config.sweep_from_dict(
        base,
        {
            "runs": [
                {"name": "table3"},
                {"name": "speed", "weights": [1.0, 0.1, 0.1, 0.1, 0.1, 0.0], "seed": 7},
            ]
        },
    )


def test_sweep_equals_single_runs(tmp_path):
    sw = sweep_cfg()
    res = evolution.run_sweep(
        sw, tmp_path / "s", progress=False, evaluator=toy, log=lambda s: None
    )
    assert res.status == "finished" and len(res.best_fitness) == 2
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert [r["name"] for r in summary["runs"]] == ["table3", "speed"]
    assert (tmp_path / "s" / "summary.md").is_file()
    assert (tmp_path / "s" / "tradeoff.png").is_file()
    for i, r in enumerate(sw.runs):
        cfg = config.from_dict(
            {
                "preset": "quick",
                "evolution": {**config.to_dict(sw.base)["evolution"], "seed": r.seed},
                "run": config.to_dict(sw.base)["run"],
                "fitness_params": {
                    "weights": list(r.fitness_params.weights),
                },
            }
        )
        single = tmp_path / f"single{i}"
        run(cfg, single)
        a = json.loads((single / "best.json").read_text())
        b = json.loads((tmp_path / "s" / "runs" / r.name / "best.json").read_text())
        np.testing.assert_allclose(a["genes"], b["genes"], rtol=0, atol=1e-6)
        assert a["fitness"] == pytest.approx(b["fitness"], rel=1e-6)
    assert "table3" in artifacts.describe(tmp_path / "s")


def test_sweep_resume_equals_uninterrupted(tmp_path):
    kw = dict(progress=False, evaluator=toy, log=lambda s: None)
    evolution.run_sweep(sweep_cfg(), tmp_path / "a", **kw)
    evolution.run_sweep(sweep_cfg(), tmp_path / "b", until=10, **kw)
    assert evolution.resume(tmp_path / "b", **kw).status == "finished"
    ta, tb = final_state(tmp_path / "a"), final_state(tmp_path / "b")
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    for name in ("table3", "speed"):
        ma = (tmp_path / "a" / "runs" / name / "metrics.jsonl").read_text()
        mb = (tmp_path / "b" / "runs" / name / "metrics.jsonl").read_text()
        assert ma == mb


def test_state_round_trip_keeps_key():
    cfg = tiny()
    fp = evolution.fitness_params(cfg.fitness_params)
    rs = evolution._initial_fn(cfg, toy, False)(jax.random.key(1), fp)
    back = evolution.tree_to_state(evolution.state_to_tree(rs))
    np.testing.assert_array_equal(
        jax.random.key_data(back.ga.key), jax.random.key_data(rs.ga.key)
    )


CHILD = """
import sys
sys.path.insert(0, {tests!r})
from test_evolution import run, tiny
run(tiny(), {out!r})
"""


def test_sigkill_while_writing_checkpoint(tmp_path):
    # The writer dies with checkpoint 20 written but not published: resume
    # continues from 10 and ends equal to the run never interrupted.
    import subprocess
    import sys
    import time

    run(tiny(), tmp_path / "a")
    out = tmp_path / "b"
    env = dict(os.environ, CPGEVO_TEST_CHECKPOINT_PAUSE="60@20")
    code = CHILD.format(tests=os.path.dirname(__file__), out=str(out))
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stderr=subprocess.PIPE, text=True, env=env
    )
    seen = []
    deadline = time.time() + 120
    while time.time() < deadline:
        line = proc.stderr.readline()
        seen.append(line)
        if "checkpoint 20 paused" in line or (not line and proc.poll() is not None):
            break
    proc.kill()
    proc.wait()
    assert any("checkpoint 20 paused" in s for s in seen), "".join(seen)
    ck = out / "checkpoints"
    assert checkpoint.list_steps(ck) == [0, 10]
    assert list(ck.glob("20.partial-*")), "the unpublished write is left partial"
    res = again(out)
    assert res.status == "finished"
    assert not list(ck.glob("*.partial-*"))
    assert_same_run(tmp_path / "a", out)


# --- memory and a corrupt best.json ---------------------------------------------


def test_huge_population_is_refused_before_anything_is_written(tmp_path, capsys):
    from cpgevo import cli

    cfg = tiny(evolution={"population": 300_000_000})
    with pytest.raises(ConfigError, match="the largest population that fits is about"):
        run(cfg, tmp_path / "r")  # arithmetic only: nothing is allocated
    sweep = config.sweep_from_dict(cfg, {"runs": [{"name": "a"}, {"name": "b"}]})
    with pytest.raises(ConfigError, match="300,000,000 x 2 runs needs about"):
        evolution.run_sweep(sweep, tmp_path / "s", progress=False, evaluator=toy)
    toml = tmp_path / "huge.toml"
    toml.write_text("[evolution]\npopulation = 300000000\n")
    out = tmp_path / "cli"
    assert cli.main(["evolve", "--config", str(toml), "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("cpgevo: error: evolution.population = 300,000,000 needs")
    assert not any(p.exists() for p in (tmp_path / "r", tmp_path / "s", out))


def test_memory_estimate_scales_with_population_and_runs(monkeypatch):
    monkeypatch.setattr(memory, "available_memory", lambda: 8 * 2**30)
    for name in config.PRESETS:  # N <= 5000: far below
        memory.check_memory(config.preset(name))
    here = os.path.dirname(__file__)
    toml = os.path.join(here, "..", "experiments", "sweep_weights.toml")
    memory.check_memory(config.load_sweep(toml).base, 5)
    cfg = tiny(evolution={"population": 1_000_000})
    memory.check_memory(cfg)  # about 2.9 GiB
    with pytest.raises(ConfigError, match=r"x 4 runs .* fits x 4 runs is about"):
        memory.check_memory(cfg, n_runs=4)
    monkeypatch.setattr(memory, "available_memory", lambda: None)
    memory.check_memory(cfg, n_runs=1000)  # unknown: no check


@pytest.mark.parametrize("content", ["{torn", "[1, 2]", '{"fitness": 1}'])
def test_corrupt_best_json_is_shown_around_and_rebuilt_by_resume(tmp_path, content):
    d = tmp_path / "r"
    run(tiny(), d)
    good = json.loads((d / "best.json").read_text())
    (d / "best.json").write_text(content)
    text = artifacts.describe(d)
    assert "generation 30 of 30" in text and "checkpoints [20, 30]" in text
    assert "best fitness so far" in text and "not finished" not in text
    assert f"best.json is {'unreadable' if content == '{torn' else 'malformed'}" in text
    assert f"`cpgevo resume {d}` rebuilds it from the latest checkpoint" in text
    res = again(d)
    assert res.status == "finished" and res.generation == 30
    assert json.loads((d / "best.json").read_text()) == good


def test_corrupt_member_best_json_points_to_the_sweep(tmp_path):
    kw = dict(progress=False, evaluator=toy, log=lambda s: None)
    s = tmp_path / "s"
    evolution.run_sweep(sweep_cfg(), s, **kw)
    member = s / "runs" / "speed"
    good = (member / "best.json").read_text()
    (member / "best.json").write_text("")
    (s / "summary.json").write_text("{")
    assert f"`cpgevo resume {s}` rebuilds it" in artifacts.describe(member)
    text = artifacts.describe(s)
    assert "summary.json is unreadable" in text and "speed: " in text
    assert evolution.resume(s, **kw).status == "finished"
    assert (member / "best.json").read_text() == good
    assert "speed: best" in artifacts.describe(s)


def test_progress_fn_sees_every_chunk_and_the_resume(tmp_path):
    """The driver's hook (brax's progress_fn): after the first population and
    after every chunk, with the best fitness that metrics.jsonl records."""
    seen = []
    run(tiny(), tmp_path / "r", until=20, progress_fn=lambda g, m: seen.append((g, m)))
    assert [g for g, _ in seen] == [0, 5, 10, 15, 20]
    rows = {
        r["generation"]: r
        for r in runfolder.read_metrics(tmp_path / "r" / "metrics.jsonl")
    }
    for g, m in seen:
        assert m["best_fitness"] == pytest.approx(rows[g]["best"])
    seen.clear()
    again(tmp_path / "r", progress_fn=lambda g, m: seen.append((g, m)))
    assert [g for g, _ in seen] == [20, 25, 30]


# --- the 3-D name, the run-folder reader, seeding from a damaged run ------------


def toy9(genes, fparams, fitness_config, osc):
    """``toy`` with the three 3-D terms after its six (zeros)."""
    fit, terms = toy(genes, fparams, fitness_config, osc)
    return fit, jnp.concatenate([terms, jnp.zeros((terms.shape[0], 3))], axis=1)


def tiny3d():
    return tiny(physics={"kind": "3d", "impl": "c", "seconds": 1.5, "starts": 2})


def test_old_3d_config_json_still_resumes(tmp_path):
    """A config.json written when the 3-D robot was spelled by its engine
    (``kind = "mjx"``, ``impl = "jax"``) resumes as the same run."""
    kw = dict(progress=False, evaluator=toy9, log=lambda s: None)
    a, b = tmp_path / "a", tmp_path / "b"
    evolution.evolve(tiny3d(), a, until=20, **kw)
    record = json.loads((a / "config.json").read_text())
    assert record["config"]["physics"]["kind"] == "3d"  # the new name is written
    evolution.evolve(tiny3d(), b, until=10, **kw)
    old = json.loads((b / "config.json").read_text())
    old["config"]["physics"].update(kind="mjx", impl="jax")
    (b / "config.json").write_text(json.dumps(old))
    res = evolution.resume(b, until=20, **kw)
    assert res.status == "stopped" and res.generation == 20
    ta, tb = final_state(a), final_state(b)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    stored = config.from_dict(old["config"])
    assert stored.physics.kind == "3d" and stored.physics.impl == "mjx"


def test_run_folder_reader(tmp_path):
    d = tmp_path / "r"
    run(tiny(), d)
    pop = runfolder.read_population(d)
    state = final_state(d)
    assert pop.generation == 30 and pop.names is None and pop.skipped == []
    np.testing.assert_array_equal(pop.genes, state["genes"])
    [(name, genes, fit)] = pop.members()
    assert name == "" and genes.shape == (12, 53) and fit.shape == (12,)
    assert runfolder.best_files(d) == [("", d / runfolder.BEST_FILE)]
    record, cfg = runfolder.read_config(d)
    assert record["kind"] == "run" and cfg == tiny()
    assert runfolder.read_population(tmp_path) is None
    assert not runfolder.has_results(tmp_path)
    s = tmp_path / "s"
    kw = dict(progress=False, evaluator=toy, log=lambda s: None)
    evolution.run_sweep(sweep_cfg(), s, **kw)
    sweep_pop = runfolder.read_population(s)
    assert sweep_pop.names == ["table3", "speed"] and sweep_pop.genes.shape[0] == 2
    assert [m for m, _ in runfolder.best_files(s)] == ["speed", "table3"]
    # A member's folder reads as its slice of the stacked checkpoint.
    member = runfolder.read_population(s / "runs" / "speed")
    assert member.names is None and member.generation == sweep_pop.generation
    np.testing.assert_array_equal(member.genes, sweep_pop.genes[1])
    np.testing.assert_array_equal(member.fitness, sweep_pop.fitness[1])
    moved = tmp_path / "alone"  # a member without its sweep has no population
    shutil.copytree(s / "runs" / "speed", moved)
    assert runfolder.sweep_member(moved) is None
    assert runfolder.read_population(moved) is None


def test_init_from_a_sweep_member_seeds_its_population(tmp_path):
    s = tmp_path / "s"
    kw = dict(progress=False, evaluator=toy, log=lambda s: None)
    evolution.run_sweep(sweep_cfg(), s, **kw)
    member = runfolder.read_population(s / "runs" / "speed")
    dst = tmp_path / "dst"
    cfg = tiny(evolution={"generations": 5})
    evolution.evolve(cfg, dst, init_from=s / "runs" / "speed", until=0, **kw)
    record = json.loads((dst / "config.json").read_text())
    assert record["init_from"]["path"] == str((s / "runs" / "speed").resolve())
    order = np.argsort(member.fitness, kind="stable")
    n = cfg.evolution.population
    seeded = final_state(dst)["genes"][:n]
    np.testing.assert_array_equal(seeded, member.genes[order][:n])
    with pytest.raises(ConfigError, match=r"is a 'sweep' folder; .*/runs/NAME\)$"):
        evolution.evolve(cfg, tmp_path / "x", init_from=s, **kw)
    moved = tmp_path / "alone"
    shutil.copytree(s / "runs" / "speed", moved)
    with pytest.raises(ConfigError, match=r"sweep's checkpoint, .*: not found\)$"):
        evolution.evolve(cfg, tmp_path / "y", init_from=moved, **kw)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_init_from_a_damaged_newest_checkpoint_says_so(tmp_path):
    src = tmp_path / "src"
    run(tiny(), src)
    (src / "checkpoints" / "30" / "meta.json").write_text("garbage")
    messages = []
    dst = tmp_path / "dst"
    evolution.evolve(
        tiny(evolution={"generations": 5}),
        dst,
        progress=False,
        evaluator=toy,
        log=messages.append,
        init_from=src,
    )
    said = [m for m in messages if "--init-from" in m]
    assert len(said) == 1 and "\n" not in said[0]
    assert "checkpoints are unusable: 30" in said[0]
    assert said[0].endswith("seeding from generation 20")
    record = json.loads((dst / "config.json").read_text())
    assert record["init_from"]["generation"] == 20
    messages.clear()  # a source whose newest checkpoint is good: no word
    evolution.evolve(
        tiny(evolution={"generations": 5}),
        tmp_path / "ok",
        progress=False,
        evaluator=toy,
        log=messages.append,
        init_from=dst,
    )
    assert messages and not [m for m in messages if "--init-from" in m]


def test_walks_too_big_name_the_physics_setting(tmp_path, monkeypatch):
    monkeypatch.setattr(memory, "available_memory", lambda: 8 * 2**30)
    memory.check_memory(tiny3d())
    big = tiny(physics={"kind": "3d", "starts": 100_000_000})
    with pytest.raises(ConfigError, match=r"^physics\.starts = 100,000,000 x") as e:
        evolution.evolve(big, tmp_path / "r", progress=False, evaluator=toy9)
    assert "evolution.population" not in str(e.value)
    assert not (tmp_path / "r").exists()


# --- a planar run that starts afresh while its best barely walks ---------------


def restarting(below=1.0, after=10, **overrides):
    """restart_below = 1: every best "barely walks" (mean |d_v - speed| >= 0
    d_v), so the run starts afresh at each multiple of ``after``."""
    ev = {"restart_below": below, "restart_after": after}
    return tiny(evolution={**ev, **overrides.pop("evolution", {})}, **overrides)


def test_stands_in_plane_reads_the_best_rows_speed_error():
    cfg = restarting(below=0.1)
    i = cfg.term_names.index("speed_error")
    fit = np.array([[0.3, 0.1, 0.2], [0.1, 0.3, 0.2]], np.float32)  # 2 runs
    terms = np.zeros((2, 3, len(cfg.term_names)), np.float32)
    terms[:, :, i] = [[0.0, 0.095, 0.0], [0.089, 0.2, 0.2]]
    got = evolution._stands_in_plane(fit, terms, np.float32([0.1, 0.1]), cfg)
    assert list(np.asarray(got)) == [True, False]  # 0.095 >= 0.09 > 0.089
    one = evolution._stands_in_plane(fit[1], terms[1], np.float32(0.1), cfg)
    assert not bool(one)


def test_a_planar_run_starts_afresh_at_each_check_while_its_best_stands(tmp_path):
    """Checks at generations 10 and 20 (restart_after), each restarting with a
    new random population and saying so in one line; up to the first check
    the run is the run without restarts, line for line."""
    lines = []
    evolution.evolve(restarting(), tmp_path / "on", progress=False, evaluator=toy,
                     log=lines.append)  # fmt: skip
    run(tiny(), tmp_path / "off")
    notes = [s for s in lines if "starts afresh" in s]
    assert [s.split("generation ")[1].split(":")[0] for s in notes] == ["10", "20"]
    assert all("\n" not in s and "barely walks in the plane" in s for s in notes)
    a = (tmp_path / "on" / "metrics.jsonl").read_text().splitlines()
    b = (tmp_path / "off" / "metrics.jsonl").read_text().splitlines()
    assert a[:3] == b[:3] and a[3] != b[3]  # lines at generations 0, 5, 10; 15
    on, off = final_state(tmp_path / "on"), final_state(tmp_path / "off")
    assert int(on["generation"]) == 30
    assert not np.array_equal(on["genes"], off["genes"])
    # The population after the check at 10 is a new draw, walked afresh.
    rows = runfolder.read_metrics(tmp_path / "on" / "metrics.jsonl")
    assert rows[3]["mean"] != pytest.approx(rows[2]["mean"], rel=0.01)


def test_a_planar_run_without_a_check_due_is_the_plain_run(tmp_path):
    """restart_after beyond the run: no check, the same states and metrics
    as without restart_below, bit for bit (the chunks are planned the same)."""
    run(restarting(after=1000), tmp_path / "a")
    run(tiny(), tmp_path / "b")
    assert_same_run(tmp_path / "a", tmp_path / "b")


@pytest.mark.parametrize("until", [10, 13])
def test_a_resumed_restarting_planar_run_equals_uninterrupted(tmp_path, until):
    """Stopped at a check (before its restart) or between two, and resumed."""
    run(restarting(), tmp_path / "a")
    assert run(restarting(), tmp_path / "b", until=until).status == "stopped"
    assert again(tmp_path / "b").status == "finished"
    assert_same_run(tmp_path / "a", tmp_path / "b")


def test_a_restarting_sweep_equals_its_single_runs(tmp_path):
    """A sweep of two restarting runs (the restart chosen per run inside one
    vmapped chunk) gives each run's single-run result, and a line per run."""
    base = restarting()
    sw = config.sweep_from_dict(
        base, {"runs": [{"name": "a"}, {"name": "b", "seed": 7}]}
    )
    lines = []
    evolution.run_sweep(sw, tmp_path / "s", progress=False, evaluator=toy,
                        log=lines.append)  # fmt: skip
    assert sum("starts afresh" in s for s in lines) == 4  # 2 runs x 2 checks
    for r in sw.runs:
        single = tmp_path / r.name
        run(restarting(evolution={"seed": r.seed}), single)
        a = json.loads((single / "best.json").read_text())
        b = json.loads((tmp_path / "s" / "runs" / r.name / "best.json").read_text())
        np.testing.assert_allclose(a["genes"], b["genes"], rtol=0, atol=1e-6)
        assert a["fitness"] == pytest.approx(b["fitness"], rel=1e-6)
