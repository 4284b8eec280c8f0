"""Evolution with 3-D physics in the loop (cpgevo.body.fitness3d, [physics]).

Tiny on purpose: populations of 6, 2 starts, horizons of 0.3 s (30 control
cycles after a 0.1 s warm-up), MuJoCo C physics (no MJX compile) except where
MJX itself is the subject.
"""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from cpgevo import cli
from cpgevo.analysis import balance_run
from cpgevo.body import feedback, fitness3d, physics, walk3d
from cpgevo.cpg import genome
from cpgevo.errors import ConfigError, MissingPathError
from cpgevo.evolve import artifacts, checkpoint, config, evolution, runfolder
from cpgevo.planar import fitness


def tiny3d(**overrides):
    base = {
        "preset": "quick3d",
        "evolution": {"population": 6, "generations": 4, "children": 2, "seed": 2},
        "run": {"chunk": 2, "checkpoint_every": 2, "log_every": 1, "figures": False},
        "fitness": {"warmup_steps": 10},
        "physics": {"seconds": 0.3, "starts": 2, "impl": "c"},
    }
    for section, values in overrides.items():
        base.setdefault(section, {}).update(values)
    return config.from_dict(base)


def quiet(**kw):
    return dict(progress=False, log=lambda s: None, **kw)


def final_state(path):
    return checkpoint.restore(path / "checkpoints")[1]


@pytest.fixture(scope="module")
def fixture_genes():
    d = Path(__file__).parent / "fixtures"
    return np.stack(
        [
            np.asarray(json.loads((d / f).read_text())["genes"], np.float32)
            for f in ("walking_genome_3d.json", "walking_genome.json")
        ]
    )


# -- the evaluator against the references ----------------------------------------


def test_evaluator_scores_survival_and_progress(fixture_genes):
    """Over 1.5 s from 2 starts: the walking fixture stays up (fitness mostly
    its gait terms), the paper preset's best falls (survival term), in C."""
    ph = physics.PhysicsConfig(kind="mjx", impl="c", seconds=1.5, starts=2)
    m = fitness3d.walk_metrics(fixture_genes, ph)
    assert m["upright_fraction"].tolist() == [1.0, 0.0]
    assert m["survival_s"][0] == pytest.approx(1.5)
    assert m["survival_s"][1] < 1.0
    assert m["forward_speed"][0] > 0.05
    assert m["fitness"][0] < m["fitness"][1]
    # Rows are independent: the same genome alone scores the same.
    alone = fitness3d.walk_metrics(fixture_genes[1:], ph)
    assert alone["fitness"][0] == m["fitness"][1]


def test_mjx_impl_agrees_with_c(fixture_genes):
    """MJX (float32) and MuJoCo C (float64) score the same walks alike over
    1 s: the same fate, survival to the cycle, forward speed within 5 mm/s."""
    ph = physics.PhysicsConfig(kind="mjx", impl="c", seconds=1.0, starts=1)
    c = fitness3d.walk_metrics(fixture_genes, ph)
    j = fitness3d.walk_metrics(fixture_genes, physics.PhysicsConfig(
        kind="mjx", impl="jax", seconds=1.0, starts=1))  # fmt: skip
    np.testing.assert_array_equal(c["upright_fraction"], j["upright_fraction"])
    np.testing.assert_allclose(c["survival_s"], j["survival_s"], atol=0.03)
    np.testing.assert_allclose(c["forward_speed"], j["forward_speed"], atol=0.005)


def test_starts_are_the_runs_own():
    ph = physics.PhysicsConfig(kind="mjx", starts=3, joint_noise=0.02, push=0.1)
    robot = walk3d.env(fitness3d.env_config(fitness.default_config())).robot
    q1, v1 = fitness3d.starts(ph, 5, robot)
    q2, v2 = fitness3d.starts(ph, 5, robot)
    q3, _ = fitness3d.starts(ph, 6, robot)
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_array_equal(q1[0], robot.stand_qpos)  # start 0: standing
    assert np.all(v1[0] == 0) and np.any(v1[1:, :2] != 0)
    assert not np.array_equal(q1[1:], q3[1:])
    dev = (q1[1:] - robot.stand_qpos)[:, robot.leg_qpos_adr]
    assert 0.01 < dev.std() < 0.03


# -- the driver with 3-D physics ---------------------------------------------------


@pytest.fixture(scope="module")
def planar_run(tmp_path_factory):
    """A tiny planar run to seed from."""
    path = tmp_path_factory.mktemp("planar") / "run"
    cfg = config.from_dict(
        {
            "preset": "quick",
            "evolution": {"population": 10, "generations": 4, "seed": 1},
            "run": {"chunk": 2, "checkpoint_every": 2, "figures": False},
            "fitness": {"n_steps": 20, "warmup_steps": 5},
        }
    )
    evolution.evolve(cfg, path, **quiet())
    return path


@pytest.fixture(scope="module")
def run3d(tmp_path_factory, planar_run):
    path = tmp_path_factory.mktemp("r3d") / "run"
    evolution.evolve(tiny3d(), path, init_from=planar_run, **quiet())
    return path


def test_a_steering_run_seeded_from_a_gait_starts_at_the_prior(tmp_path, planar_run):
    """--init-from a run without command gains: the seeded genomes are the
    source's best with command.GENE_START appended; config.json records the
    physics options and where each comes from."""
    from cpgevo.cpg import command

    cfg = tiny3d(
        evolution={"generations": 2},
        physics={"seconds": 1.0, "commands": True, "command_segments": 1,
                 "command_settle": 0.2},
    )  # fmt: skip
    assert cfg.n_genes == 57
    path = tmp_path / "steer"
    evolution.evolve(cfg, path, init_from=planar_run, until=0, **quiet())
    src = checkpoint.restore(planar_run / "checkpoints")[1]
    best6 = src["genes"][np.argsort(src["fitness"], kind="stable")[:6]]
    gen0 = checkpoint.restore(path / "checkpoints", step=0)[1]["genes"]
    np.testing.assert_array_equal(gen0[:, :53], best6)
    np.testing.assert_array_equal(gen0[:, 53:], np.tile(command.GENE_START, (6, 1)))
    opts = json.loads((path / "config.json").read_text())["physics_options"]
    assert opts["timestep"] == {"value": 0.005, "from": "model"}
    assert opts["solver"]["from"] == "project"


def test_3d_run_is_seeded_and_records_it(run3d, planar_run):
    record = json.loads((run3d / "config.json").read_text())
    assert record["config"]["physics"]["kind"] == "3d"
    seed = record["init_from"]
    assert seed["path"] == str(planar_run.resolve())
    assert (seed["taken"], seed["sampled"]) == (6, 0)
    src = checkpoint.restore(planar_run / "checkpoints")[1]
    best6 = src["genes"][np.argsort(src["fitness"], kind="stable")[:6]]
    gen0 = checkpoint.restore(run3d / "checkpoints", step=0)[1]
    np.testing.assert_array_equal(gen0["genes"], best6)
    best = json.loads((run3d / "best.json").read_text())
    assert list(best["terms"]) == list(physics.TERM_NAMES)
    assert 0.0 < best["terms"]["survival_s"] <= 0.3 + 1e-6
    # The best is checked in MuJoCo C beyond the horizon, and `show` says so.
    check = json.loads((run3d / runfolder.CHECK_FILE).read_text())
    assert check["perturbed"]["starts"] == 32
    assert len(check["perturbed"]["first_fall_s"]) == 32
    text = artifacts.describe(run3d)
    assert "survival_s" in text and "MuJoCo C check: from standing" in text


def test_3d_resume_equals_uninterrupted(tmp_path, run3d, planar_run):
    part = tmp_path / "part"
    r = evolution.evolve(tiny3d(), part, init_from=planar_run, until=2, **quiet())
    assert r.status == "stopped"
    r = evolution.resume(part, **quiet())
    assert r.status == "finished"
    a, b = final_state(run3d), final_state(part)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert (run3d / "best.json").read_text() == (part / "best.json").read_text()


def test_a_3d_run_can_end_with_the_robustness_report(tmp_path, planar_run, monkeypatch):
    """``[run] check = "quick"``: the finished run's best goes through
    ``cpgevo check --quick`` into the run folder (walks shortened here);
    ``"walk"`` (the default) writes walk_check.json only; an unknown check is
    one line."""
    import functools

    from cpgevo.body import check

    short = functools.partial(check.run_check, seconds=0.5, starts=4)
    monkeypatch.setattr(check, "run_check", short)
    lines = []
    out = tmp_path / "run"
    cfg = tiny3d(run={"check": "quick"}, evolution={"generations": 2})
    evolution.evolve(cfg, out, init_from=planar_run, progress=False, log=lines.append)
    c = json.loads((out / "check.json").read_text())
    assert c["quick"] is True and c["seconds"] == 0.5 and len(c["variations"]) == 3
    assert (out / "check.md").is_file() and (out / "walk_check.json").is_file()
    assert any(x.startswith("cpgevo check:") for x in lines)
    assert config.from_dict({"preset": "quick3d"}).run.check == "walk"
    with pytest.raises(ConfigError, match="run.check: unknown check 'ful'.*'full'"):
        tiny3d(run={"check": "ful"})


def test_3d_chunk_compiles_once(tmp_path, run3d, planar_run):
    """The 3-D evaluator is one object per (physics, seed): a second run and a
    resume in the same process reuse the compiled chunk."""
    cfg = tiny3d()
    ev = evolution.default_evaluator(cfg)
    assert ev is evolution.default_evaluator(cfg)
    chunk = evolution._chunk_fn(cfg, ev, False)
    before = chunk._cache_size()
    assert before == 1  # the run3d fixture compiled it
    part = tmp_path / "again"
    evolution.evolve(cfg, part, init_from=planar_run, until=2, **quiet())
    evolution.resume(part, **quiet())
    assert evolution._chunk_fn(cfg, ev, False) is chunk
    assert chunk._cache_size() == before


def test_3d_sweep(tmp_path, planar_run):
    """A 3-D sweep seeded from a planar run (every run from the same
    genomes, recorded in config.json)."""
    sweep = config.sweep_from_dict(
        tiny3d(), {"runs": [{"name": "a"}, {"name": "fast", "desired_speed": 0.2}]}
    )
    evolution.run_sweep(sweep, tmp_path / "s", init_from=planar_run, **quiet())
    record = json.loads((tmp_path / "s" / "config.json").read_text())
    assert record["init_from"]["path"] == str(planar_run.resolve())
    src = checkpoint.restore(planar_run / "checkpoints")[1]
    best6 = src["genes"][np.argsort(src["fitness"], kind="stable")[:6]]
    gen0 = checkpoint.restore(tmp_path / "s" / "checkpoints", step=0)[1]["genes"]
    for member in gen0:
        np.testing.assert_array_equal(member, best6)
    for name in ("a", "fast"):
        best = json.loads((tmp_path / "s" / "runs" / name / "best.json").read_text())
        assert set(best["terms"]) == set(physics.TERM_NAMES)
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["term_names"] == list(physics.TERM_NAMES)


# -- evolved feedback gains (beyond the paper) -----------------------------------------

FB = "roll:hip_roll:evolve,contact:hip_pitch:evolve"


@pytest.fixture(scope="module")
def run_fb(tmp_path_factory, planar_run):
    path = tmp_path_factory.mktemp("rfb") / "run"
    cfg = tiny3d(physics={"feedback": FB})
    evolution.evolve(cfg, path, init_from=planar_run, **quiet())
    return path


def test_feedback_genes_grow_the_genome_and_the_run_records_them(run_fb, planar_run):
    record = json.loads((run_fb / "config.json").read_text())
    assert record["config"]["physics"]["feedback"] == FB
    assert record["init_from"]["source_genes"] == 53
    # Seeded from a planar run: its best gaits, every gain at 0.
    src = final_state(planar_run)
    best6 = src["genes"][np.argsort(src["fitness"], kind="stable")[:6]]
    gen0 = checkpoint.restore(run_fb / "checkpoints", step=0)[1]
    assert gen0["genes"].shape == (6, 55)
    np.testing.assert_array_equal(gen0["genes"][:, :53], best6)
    np.testing.assert_array_equal(gen0["genes"][:, 53:], 0.0)
    gains = final_state(run_fb)["genes"][:, 53:]
    assert np.all((gains >= 0) & (gains <= 2.0)) and np.any(gains > 0)
    best = json.loads((run_fb / "best.json").read_text())
    assert len(best["genes"]) == 55 and best["feedback_genes"] == 2
    want = feedback.parse(FB, evolve=True).with_gains(best["genes"][53:])
    got = feedback.parse(best["feedback"])
    for (s1, j1, g1), (s2, j2, g2) in zip(got.terms, want.terms, strict=True):
        assert (s1, j1) == (s2, j2) and np.float32(g1) == np.float32(g2)
    check = json.loads((run_fb / "walk_check.json").read_text())
    assert check["physics"].endswith("feedback " + best["feedback"])
    genes, spec = genome.load_gait(run_fb / "best.json")
    np.testing.assert_array_equal(genes, np.float32(best["genes"][:53]))
    assert spec == best["feedback"]
    assert "feedback " + best["feedback"] in artifacts.describe(run_fb)


def test_feedback_run_resume_equals_uninterrupted(tmp_path, run_fb, planar_run):
    part = tmp_path / "part"
    cfg = tiny3d(physics={"feedback": FB})
    evolution.evolve(cfg, part, init_from=planar_run, until=2, **quiet())
    assert evolution.resume(part, **quiet()).status == "finished"
    a, b = final_state(run_fb), final_state(part)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_balance_walks_a_gait_with_its_evolved_feedback(run_fb, monkeypatch, tmp_path):
    """cpgevo balance on a feedback run's best.json uses its evolved gains,
    unless feedback is given (then the given one, even none)."""
    seen = []

    def stop(genes, seconds, rates, seed, env_config, *a, **kw):
        seen.append((genes.shape, env_config.feedback.describe()))
        raise RuntimeError("stop")

    monkeypatch.setattr(balance_run, "simulate", stop)
    spec = json.loads((run_fb / "best.json").read_text())["feedback"]
    for kw in ({}, {"gait_feedback": False}):
        with pytest.raises(RuntimeError):
            balance_run.run_balance(tmp_path / "b", run_dir=run_fb, video=False, **kw)
    assert seen == [((53,), spec), ((53,), "none")]


def test_a_run_from_before_physics_resumes(tmp_path, planar_run):
    """A config.json without a [physics] section (written before it existed)
    is a planar run and resumes as one."""
    import shutil

    old = tmp_path / "old"
    shutil.copytree(planar_run, old)
    record = json.loads((old / "config.json").read_text())
    del record["config"]["physics"]
    (old / "config.json").write_text(json.dumps(record))
    r = evolution.resume(old, generations=6, **quiet())
    assert r.status == "finished" and r.generation == 6


def test_a_3d_run_from_before_disturbances_resumes_the_same(tmp_path, run3d):
    """A 3-D config.json without the disturbance keys (written before them)
    resumes, and to the same result as with them at their defaults."""
    import shutil

    old, new = tmp_path / "old", tmp_path / "new"
    shutil.copytree(run3d, old)
    shutil.copytree(run3d, new)
    record = json.loads((old / "config.json").read_text())
    for key in (*physics.DISTURBANCES, "push_window", "push_directions"):
        del record["config"]["physics"][key]
    (old / "config.json").write_text(json.dumps(record))
    a = evolution.resume(old, generations=6, **quiet())
    b = evolution.resume(new, generations=6, **quiet())
    assert a.status == b.status == "finished"
    best = [json.loads((d / "best.json").read_text()) for d in (old, new)]
    assert best[0]["genes"] == best[1]["genes"]
    assert best[0]["fitness"] == best[1]["fitness"]


def test_presets_and_experiment_configs_load():
    q3 = config.preset("quick3d")
    assert q3.physics.three_d and q3.term_names == physics.TERM_NAMES
    c3 = config.preset("cma3d")  # make run's 3-D stage
    assert c3.physics.three_d and c3.physics.redraw_every == 5
    assert (c3.evolution.children, c3.evolution.generations) == (32, 25)
    assert c3.evolution.strategy == "cma_es" and q3.evolution.strategy == "ssga"
    root = Path(__file__).resolve().parents[1] / "experiments"
    assert config.load(root / "robust_3d.toml").physics.disturbed
    fast = config.load(root / "robust_fast.toml")
    assert fast.physics.disturbed and fast.physics.progress_weight == 1.0
    for name in ("paper", "quick", "fast"):
        assert not config.preset(name).physics.three_d
    root = Path(__file__).resolve().parents[1] / "experiments"
    for path in sorted(root.glob("*.toml")):
        if "[[sweep.runs]]" in path.read_text():
            config.load_sweep(path)
        else:
            config.load(path)
    assert config.load(root / "evolve_3d.toml").physics.three_d


# -- bad input ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "section, message",
    [
        ({"kind": "bullet"}, "physics.kind must be one of planar, 3d"),
        ({"starts": 0}, "physics.starts must be at least 1"),
        ({"seconds": 0.015}, "positive multiple of the 0.01 s control period"),
        ({"seconds": -1.0}, "positive multiple"),
        ({"seconds": 0.05}, "longer than the warm-up"),
        ({"impl": "warp"}, "physics.impl must be one of"),
        ({"joint_noise": -0.1}, "physics.joint_noise must be finite and >= 0"),
        ({"feedback": "yaw:hip_roll:evolve"}, "unknown signal 'yaw'"),
        ({"feedback": "roll:hip_roll:-1"}, "must be a finite number >= 0"),
        ({"feedback": 3}, "physics.feedback: expected a string"),
        ({"feedback_gain_max": 0.0}, "feedback_gain_max must be finite and > 0"),
        ({"push_impulse": -1.0}, r"physics.push_impulse must be in \[0, 20\]"),
        ({"mass_range": 1.5}, r"physics.mass_range must be in \[0, 0.9\]"),
        ({"friction_range": -0.1}, "physics.friction_range must be in"),
        ({"stiffness_range": 2.0}, "physics.stiffness_range must be in"),
        ({"slope": 0.5}, "physics.slope must be in"),
        ({"imu_noise": -1.0}, "physics.imu_noise must be in"),
        ({"latency": 9}, "physics.latency must be 0..5 cycles"),
        ({"latency": 1.5}, "physics.latency: expected an integer"),
        ({"push_impulse": 1.0, "push_window": [0.1, 0.5]}, "physics.push_window"),
        ({"push_window": [0.2, 0.1]}, "physics.push_window"),
        ({"push_directions": "left"}, "physics.push_directions must be one of any, "),
    ],
)
def test_bad_physics_config(section, message):
    with pytest.raises(ConfigError, match=message):
        tiny3d(physics=section)


def test_a_push_may_end_with_the_walk():
    """latest = seconds - 0.1 exactly (0.2 + 0.1 is 0.30000000000000004)."""
    ph = tiny3d(physics={"push_impulse": 1.0, "push_window": [0.0, 0.2]}).physics
    assert ph.seconds == 0.3 and tuple(ph.push_window) == (0.0, 0.2)


def test_bad_disturbance_on_the_command_line_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('preset = "quick3d"\n[physics]\nmass_range = 2.0\n')
    code = cli.main(["evolve", "--config", str(bad), "--out", str(tmp_path / "x")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "physics.mass_range must be in" in err[0]
    assert not (tmp_path / "x").exists()


# -- disturbances in evolution ([physics] push_impulse, ...) -------------------------


def test_no_disturbance_settings_are_todays_evaluator(fixture_genes):
    """An old config.json (no disturbance keys) reads as none: the same
    evaluator, the same fitness as explicit zeros."""
    old = {"kind": "3d", "impl": "c", "seconds": 0.3, "starts": 2}
    ph = tiny3d(physics=old).physics
    assert not ph.disturbed and fitness3d.disturbances(ph, 0) is None
    zeros = physics.PhysicsConfig(**old, push_impulse=0.0, latency=0, slope=0.0)
    assert zeros == ph
    a = fitness3d.walk_metrics(fixture_genes, ph)
    b = fitness3d.walk_metrics(fixture_genes, physics.PhysicsConfig(**old))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_disturbances_are_drawn_per_start_and_walked(fixture_genes):
    """Each start past the first draws its disturbance from the run's seed
    (the same every time, within the ranges); the evaluator walks them."""
    kw = dict(kind="3d", impl="c", seconds=1.0, starts=3)
    ph = physics.PhysicsConfig(**kw, push_impulse=2.0, push_window=(0.2, 0.6),
                               mass_range=0.1, latency=1, slope=0.05)  # fmt: skip
    d = fitness3d.disturbances(ph, 4)
    assert d == fitness3d.disturbances(ph, 4) != fitness3d.disturbances(ph, 5)
    assert len(d) == 3 and d[0] == walk3d.Disturbance()
    for x in d[1:]:
        assert 0 <= x.push <= 2.0 and 0.2 <= x.push_start <= 0.6
        assert 0.9 <= x.mass_scale <= 1.1 and x.latency in (0, 1)
        assert abs(x.slope) <= 0.05 and x.friction is None
    plain = fitness3d.walk_metrics(fixture_genes[:1], physics.PhysicsConfig(**kw))
    hit = fitness3d.walk_metrics(fixture_genes[:1], ph)
    assert hit["fitness"][0] != plain["fitness"][0]


def test_side_pushes_come_from_the_lateral_half_of_the_circle():
    """``push_directions = "sides"`` changes only the pushes' directions:
    within 45 degrees of the left or the right, both sides drawn; every
    other number of the draw is the default's."""
    kw = dict(kind="3d", impl="c", seconds=1.0, starts=64, push_impulse=2.0,
              push_window=(0.2, 0.6), mass_range=0.1, latency=1)  # fmt: skip
    any_ = fitness3d.disturbances(physics.PhysicsConfig(**kw), 3, 2)
    assert any_ == fitness3d.disturbances(
        physics.PhysicsConfig(**kw, push_directions="any"), 3, 2
    )
    sides = fitness3d.disturbances(
        physics.PhysicsConfig(**kw, push_directions="sides"), 3, 2
    )
    lateral = []
    for a, b in zip(any_[1:], sides[1:], strict=True):
        assert dataclasses.replace(b, push_angle=a.push_angle) == a
        y = np.sin(b.push_angle)  # +1 left, -1 right
        assert abs(y) >= np.sin(np.pi / 4) - 1e-12
        # The side follows the draw: u < 0.5 (angle/2pi of "any") is the left.
        assert (y > 0) == (a.push_angle < np.pi)
        lateral.append(y > 0)
    assert 0 < sum(lateral) < len(lateral)
    assert sum(abs(np.cos(a.push_angle)) > np.cos(np.pi / 4) for a in any_[1:]) > 0


def test_init_from_bad_sources(tmp_path, planar_run):
    cfg = tiny3d()
    out = tmp_path / "out"
    with pytest.raises(MissingPathError, match="run folder not found"):
        evolution.evolve(cfg, out, init_from=tmp_path / "nowhere", **quiet())
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="not a run folder"):
        evolution.evolve(cfg, out, init_from=tmp_path / "empty", **quiet())
    # Genes of another length (a hand-edited or foreign checkpoint).
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((planar_run / "config.json").read_text())
    tree = final_state(planar_run)
    tree["genes"] = tree["genes"][:, :50]
    checkpoint.save(bad / "checkpoints", 4, tree, {})
    with pytest.raises(ConfigError, match="this run's have 53 genes"):
        evolution.evolve(cfg, out, init_from=bad, **quiet())
    assert not out.exists()  # nothing written


def test_seeding_from_a_planar_gait_that_stands_is_noted(tmp_path, planar_run, run3d):
    """A planar source whose best barely walks (mean |d_v - speed| >= 0.9 d_v)
    gets one note line; one that walks, a 3-D source and an unreadable
    best.json get none."""
    import shutil

    src = tmp_path / "planar"
    shutil.copytree(planar_run, src)
    best = json.loads((src / "best.json").read_text())

    def notes(err):
        best["terms"]["speed_error"] = err
        (src / "best.json").write_text(json.dumps(best))
        lines = []
        evolution._notes_on_source(src, tiny3d(), lines.append)
        return lines

    (line,) = notes(0.099)
    assert "barely walks in the plane" in line and "0.099 of d_v 0.1 m/s" in line
    assert notes(0.06) == []
    lines = []
    evolution._notes_on_source(run3d, tiny3d(), lines.append)
    assert lines == []
    (src / "best.json").write_text("{")
    evolution._notes_on_source(src, tiny3d(), lines.append)
    assert lines == []


def test_init_from_fills_a_small_source(planar_run):
    bounds = config.preset("quick").gene_bounds()
    genes, rec = runfolder.seed_population(planar_run, 14, bounds, 0)
    assert genes.shape == (14, 53) and (rec["taken"], rec["sampled"]) == (10, 4)
    # With two evolved gains: 10 gaits at gain 0, 4 drawn whole in the bounds.
    low, high = tiny3d(physics={"feedback": FB}).gene_bounds()
    genes, rec = runfolder.seed_population(planar_run, 14, (low, high), 0)
    assert genes.shape == (14, 55) and rec["source_genes"] == 53
    assert np.all(genes[:10, 53:] == 0) and np.all(genes[10:, 53:] > 0)
    assert np.all((genes >= low) & (genes <= high))


def fake_source(tmp_path, planar_run, physics, extra, hall=None):
    """A run folder whose genomes are the planar run's with ``extra`` genes
    after the 53, under a config.json with ``physics`` (and a hall of fame)."""
    src = tmp_path / f"src{len(list(tmp_path.iterdir()))}"
    src.mkdir()
    record = json.loads((planar_run / "config.json").read_text())
    record["config"]["physics"] = physics
    (src / "config.json").write_text(json.dumps(record))
    tree = final_state(planar_run)
    n = tree["genes"].shape[0]
    tree["genes"] = np.concatenate(
        [tree["genes"], np.tile(np.float32(extra), (n, 1))], axis=1
    )
    if hall is not None:
        tree.update(hall)
    checkpoint.save(src / "checkpoints", 4, tree, {})
    return src, tree


def test_init_from_copies_genes_by_layout(tmp_path, planar_run):
    """Gains are copied only into the same role: a steering source's command
    gains into a steering run, never into a feedback run of the same width;
    feedback gains only under the same spec."""
    steer = {"kind": "3d", "commands": True}
    src, tree = fake_source(tmp_path, planar_run, steer, [0.5, 1.5, 0.25, 2.0])
    best = tree["genes"][np.argmin(tree["fitness"])]
    fb4 = FB + ",pitch:hip_pitch:evolve,roll_rate:hip_roll:evolve"
    cmd = {"commands": True, "seconds": 1.0, "command_segments": 1,
           "command_settle": 0.5}  # fmt: skip
    for ph, want, kept in (
        (cmd, [0.5, 1.5, 0.25, 2.0], ["gait", "commands"]),
        ({"feedback": fb4}, [0.0] * 4, ["gait"]),  # same width, other role
        ({**cmd, "feedback": FB}, [0, 0, 0.5, 1.5, 0.25, 2.0],
         ["gait", "commands"]),
    ):  # fmt: skip
        cfg = tiny3d(physics=ph)
        genes, rec = runfolder.seed_population(
            src, 4, cfg.gene_bounds(), 0, start=cfg.gene_start(), physics=cfg.physics
        )
        np.testing.assert_array_equal(genes[0, :53], best[:53])
        np.testing.assert_array_equal(genes[:, 53:], np.tile(np.float32(want), (4, 1)))
        assert rec.get("genes_kept", ["gait", "commands"]) == kept
    # Feedback gains under the same spec are kept, under another dropped.
    fb = {"kind": "3d", "feedback": FB}
    src, _ = fake_source(tmp_path, planar_run, fb, [0.3, 0.7])
    for spec, want in ((FB, [0.3, 0.7]), ("roll:hip_roll:evolve,pitch:hip_pitch:evolve",
                                           [0.0, 0.0])):  # fmt: skip
        cfg = tiny3d(physics={"feedback": spec})
        genes, _ = runfolder.seed_population(
            src, 4, cfg.gene_bounds(), 0, start=cfg.gene_start(), physics=cfg.physics
        )
        np.testing.assert_array_equal(genes[:, 53:], np.tile(np.float32(want), (4, 1)))


def test_init_from_a_hall_of_fame_leads_with_its_best_mean(tmp_path, planar_run):
    g = final_state(planar_run)["genes"]
    hall = {
        "hof_genes": np.stack([g[3], g[5], g[0]]).astype(np.float32),
        "hof_fitness": np.float32([3.0, 1.0, 0.0]),  # means 1.0, 0.5, empty
        "hof_terms": np.zeros((3, 6), np.float32),
        "hof_n": np.int32([3, 2, 0]),
    }
    src, tree = fake_source(tmp_path, planar_run, {"kind": "3d"}, [], hall)
    bounds = config.preset("quick").gene_bounds()
    genes, rec = runfolder.seed_population(src, 4, bounds, 0)
    np.testing.assert_array_equal(genes[:2], np.stack([g[5], g[3]]))
    np.testing.assert_array_equal(genes[2], g[np.argmin(tree["fitness"])])
    assert rec["from_hall_of_fame"] == 2 and rec["source_best_fitness"] == 0.5


def test_feedback_needs_3d_physics():
    with pytest.raises(ConfigError, match="planar walker has no dynamics"):
        config.from_dict({"preset": "quick", "physics": {"feedback": FB}})


def test_cli_bad_physics_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["evolve", "--physics", "bullet", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--physics" in err[0]
    assert not (tmp_path / "x").exists()
    code = cli.main(["evolve", "--preset", "quick3d", "--init-from",
                     str(tmp_path / "none"), "--out", str(tmp_path / "y")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--init-from" in err[0]
    assert not (tmp_path / "y").exists()
    code = cli.main(["evolve", "--preset", "quick3d", "--feedback",
                     "roll:hip_roll:lots", "--out", str(tmp_path / "z")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'lots' is not a number or 'evolve'" in err[0]
    assert not (tmp_path / "z").exists()
    code = cli.main(["balance", "--feedback", "roll:hip_roll:evolve",
                     "--out", str(tmp_path / "w")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "evolved gains are genes" in err[0]
    assert not (tmp_path / "w").exists()


def test_show_reports_a_corrupt_walk_check(tmp_path, run3d):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(run3d, run)
    (run / runfolder.CHECK_FILE).write_text("{not json")
    text = artifacts.describe(run)
    assert "walk_check.json is unreadable" in text and "cpgevo resume" in text
    assert "best genome:" in text
