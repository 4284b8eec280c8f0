"""Config presets, TOML loading and validation, diffs, and the CLI's user errors."""

import subprocess
import sys
import tomllib

import pytest

from cpgevo import cli
from cpgevo.errors import ConfigError, InputFileError, MissingPathError
from cpgevo.evolve import config
from cpgevo.model import robot
from cpgevo.planar import fitness


def test_presets():
    paper = config.preset("paper")
    assert paper.evolution.population == 5000
    assert paper.evolution.generations == 30000
    assert paper.evolution.children == 1
    assert paper.evolution.alpha == paper.evolution.beta == 0.01
    assert paper.bounds.weight_min == -3.5 and paper.bounds.gain_max == 3.0
    # Table III's five weights and 0 for the ZMP term.
    assert paper.fitness_params.weights == (0.2, 0.3, 0.2, 0.2, 0.1, 0.0)
    assert paper.fitness_params.weights == fitness.PAPER_WEIGHTS
    assert config.preset("fast").evolution.children > 1
    quick = config.preset("quick")
    for name in ("quick", "fast"):
        weights = config.preset(name).fitness_params.weights
        assert weights == fitness.STABLE_WEIGHTS and weights[5] > 0, name
    # Every preset walks with the default reading and the crossing rule.
    for name in config.PRESETS:
        fc = config.preset(name).fitness
        assert fc.reading == "section3a" and fc.foot_clearance == robot.MIN_SOLE_GAP
    assert quick.evolution.generations // quick.run.checkpoint_every >= 3
    hash(paper)  # static-argument ready


def test_toml_round_trip(tmp_path):
    cfg = config.with_overrides(config.preset("quick"), **{"evolution.seed": 9})
    path = tmp_path / "c.toml"
    path.write_text(config.to_toml(cfg))
    assert config.load(path) == cfg
    assert config.from_dict(tomllib.loads(config.to_toml(cfg))) == cfg


@pytest.mark.parametrize(
    "data, match",
    [
        (
            {"evolution": {"populaton": 10}},
            "evolution.populaton: unknown key \\(did you mean 'population'\\?\\)",
        ),
        ({"evolutoin": {}}, "evolutoin: unknown key \\(did you mean 'evolution'"),
        ({"preset": "quik"}, "did you mean 'quick'"),
        ({"evolution": {"population": "10"}}, "evolution.population: expected an int"),
        ({"evolution": {"population": 10.5}}, "evolution.population: expected an int"),
        ({"evolution": {"population": True}}, "evolution.population: expected an int"),
        ({"evolution": {"population": 1}}, "evolution.population must be >= 2"),
        ({"evolution": {"generations": 0}}, "evolution.generations must be >= 1"),
        ({"evolution": {"population": 4, "children": 4}}, "evolution.children"),
        ({"evolution": {"alpha": -1.0}}, "evolution.alpha must be >= 0"),
        ({"evolution": {"alpha": float("nan")}}, "evolution.alpha: expected a finite"),
        ({"bounds": {"weight_min": 4.0}}, "bounds.weight_min .* below"),
        ({"fitness_params": {"weights": [1.0, 2.0]}}, "weights must have 6"),
        (
            {"fitness_params": {"weights": [1, 1, 1, 1, 1]}},
            "^fitness_params.weights must have 6 numbers, got 5$",
        ),
        (
            {"fitness_params": {"weights": [1, 1, 1, 1, 1, 1, 1]}},
            "^fitness_params.weights must have 6 numbers, got 7$",
        ),
        ({"fitness_params": {"weights": [1, 1, 1, 1, 1, float("inf")]}}, "finite"),
        (
            {"fitness_params": {"weights": 1.0}},
            "fitness_params.weights: expected a list",
        ),
        ({"fitness": {"n_steps": 0}}, "fitness.n_steps"),
        ({"fitness": {"n_step": 10}}, "did you mean 'n_steps'"),
        ({"fitness": {"reading": "nope"}}, "^fitness\\.reading: unknown joint reading"),
        ({"fitness": {"reading": "section3"}}, "did you mean 'section3a'"),
        ({"fitness": {"reading": 3}}, "fitness.reading: expected a string"),
        ({"fitness": {"foot_clearance": -0.001}}, "fitness.foot_clearance"),
        ({"fitness": {"zmp_filter_hz": 0.0}}, "fitness.zmp_filter_hz"),
        ({"fitness": {"zmp_filter_hz": 40.0}}, "fitness.zmp_filter_hz"),
        ({"fitness": {"double_support_height": -1.0}}, "double_support_height"),
        ({"oscillator": {"method": "rk5"}}, "oscillator.method must be one of"),
        ({"oscillator": {"dt": 0.0}}, "oscillator.dt must be > 0"),
        ({"run": {"chunk": 7}}, "must be a positive multiple of run.chunk"),
        ({"run": {"keep_checkpoints": 0}}, "run.keep_checkpoints must be >= 1"),
        ({"run": {"figures": 1}}, "run.figures: expected true or false"),
        ({"evolution": 3}, "\\[evolution\\] must be a table"),
    ],
)
def test_validation_errors(data, match):
    with pytest.raises(ConfigError, match=match) as err:
        config.from_dict(data)
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("n", [5, 7])
def test_wrong_number_of_weights_in_a_toml_is_one_line(tmp_path, n):
    path = tmp_path / "w.toml"
    path.write_text(f"[fitness_params]\nweights = {[0.1] * n}\n")
    with pytest.raises(ConfigError) as err:
        config.load(path)
    message = str(err.value)
    assert "\n" not in message
    assert message == f"{path}: fitness_params.weights must have 6 numbers, got {n}"


def test_unknown_reading_in_a_toml(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[fitness]\nreading = "nope"\n')
    with pytest.raises(ConfigError, match="unknown joint reading 'nope'") as err:
        config.load(path)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: fitness.reading: ")  # names the field
    assert "section3a" in message  # the choices are listed
    path.write_text('[fitness]\nreading = "abstract"\n')
    assert config.load(path).fitness.reading == "abstract"


def test_invalid_toml_names_file_and_line(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[evolution]\npopulation = 10\ngenerations = = 3\n")
    with pytest.raises(InputFileError, match="bad.toml: invalid TOML.*line 3"):
        config.load(path)


def test_missing_file():
    with pytest.raises(MissingPathError, match="config file not found") as err:
        config.load("/nonexistent/x.toml")
    assert isinstance(err.value, FileNotFoundError)


def test_error_names_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[evolution]\npopulation = 1\n")
    with pytest.raises(ConfigError, match="c.toml: evolution.population"):
        config.load(path)


def test_diff():
    a = config.to_dict(config.preset("quick"))
    b = config.to_dict(config.preset("paper"))
    changes = dict((k, (o, n)) for k, o, n in config.diff(a, b))
    assert changes["evolution.population"] == (1000, 5000)
    assert "evolution.population: 1000 -> 5000" in config.format_diff(config.diff(a, b))
    assert config.diff(a, a) == []


def test_sweep_config(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        'preset = "quick"\n[evolution]\ngenerations = 10\n'
        '[[sweep.runs]]\nname = "a"\n'
        '[[sweep.runs]]\nname = "b"\nweights = [1.0, 0.0, 0.0, 0.0, 0.0, 0.5]\n'
        "seed = 4\n"
        "[[sweep.runs]]\ndesired_speed = 0.3\n"
    )
    sw = config.load_sweep(path)
    assert [r.name for r in sw.runs] == ["a", "b", "run02"]
    assert sw.runs[1].fitness_params.weights == (1.0, 0.0, 0.0, 0.0, 0.0, 0.5)
    assert sw.runs[0].fitness_params.weights == fitness.STABLE_WEIGHTS  # quick
    assert sw.runs[1].seed == 4 and sw.runs[0].seed == sw.base.evolution.seed
    assert sw.runs[2].fitness_params.desired_speed == 0.3
    assert sw.base.evolution.generations == 10


@pytest.mark.parametrize(
    "sweep, match",
    [
        (None, "at least one"),
        ({"runs": []}, "non-empty"),
        ({"runs": [{"name": "a"}, {"name": "a"}]}, "used twice"),
        ({"runs": [{"wieghts": [1, 1, 1, 1, 1, 1]}]}, "did you mean 'weights'"),
        ({"runs": [{"name": "a/b"}]}, "name must be"),
        ({"runs": [{"seed": -1}]}, "seed must be"),
        ({"runs": [{"weights": [1, 1, 1]}]}, "sweep.runs\\[0\\].weights must have 6"),
        (
            {"runs": [{"weights": [1, 1, 1, 1, 1]}]},
            "sweep.runs\\[0\\].weights must have 6 numbers, got 5",
        ),
        ({"runs": [{}], "extra": 1}, "sweep.extra: unknown key"),
    ],
)
def test_sweep_errors(sweep, match):
    with pytest.raises(ConfigError, match=match):
        config.sweep_from_dict(config.preset("quick"), sweep)


# --- the command line: one line, exit code 2, nothing compiled ----------------


def one_line_error(capsys, argv, match):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cpgevo: error: "), err
    assert match in err[0], err[0]


def test_cli_user_errors(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[evolution]\npopulaton = 3\n")
    one_line_error(
        capsys, ["evolve", "--config", str(bad)], "did you mean 'population'"
    )
    one_line_error(capsys, ["evolve", "--population", "1"], "evolution.population")
    one_line_error(capsys, ["evolve", "--config", "nope.toml"], "config file not found")
    one_line_error(capsys, ["resume", str(tmp_path / "none")], "run folder not found")
    one_line_error(capsys, ["show", str(tmp_path)], "not a run folder")
    one_line_error(capsys, ["sweep", "--config", str(bad)], "did you mean 'population'")


def test_cli_print_config(capsys):
    assert (
        cli.main(["evolve", "--preset", "paper", "--seed", "5", "--print-config"]) == 0
    )
    out = capsys.readouterr().out
    data = tomllib.loads(out)
    assert data["evolution"]["seed"] == 5 and data["evolution"]["population"] == 5000


@pytest.mark.parametrize("name", config.PRESETS)
def test_cli_takes_every_preset(capsys, name):
    assert cli.main(["evolve", "--preset", name, "--print-config"]) == 0
    assert tomllib.loads(capsys.readouterr().out)["preset"] == name


@pytest.mark.parametrize("flag", ["3d", "mjx"])
def test_cli_physics_names_the_robot_and_keeps_the_old_name(capsys, flag):
    """``--physics 3d`` asks for the 3-D robot; ``mjx``, the old spelling,
    means the same; the config written says ``3d``."""
    argv = ["evolve", "--preset", "quick", "--physics", flag, "--print-config"]
    assert cli.main(argv) == 0
    data = tomllib.loads(capsys.readouterr().out)
    assert data["physics"]["kind"] == "3d" and data["physics"]["impl"] == "auto"
    cfg = config.from_dict({"preset": "quick3d", "physics": {"impl": "jax"}})
    assert cfg.physics.three_d and cfg.physics.impl == "mjx"
    assert config.preset("quick3d").physics.kind == "3d"
    with pytest.raises(SystemExit):
        cli.main(["evolve", "--help"])
    assert "mjx, the old name, means 3d" in " ".join(capsys.readouterr().out.split())


def test_cli_help_names_every_key(capsys):
    with pytest.raises(SystemExit):
        cli.main(["evolve", "--help"])
    out = capsys.readouterr().out
    for values in config.to_dict(config.preset("quick")).values():
        if isinstance(values, dict):
            for key in values:
                assert f"{key} = " in out, key


def test_clearance_beyond_the_standing_gap_is_refused_before_the_run():
    """A crossing-rule clearance no gait could stand with is a config error
    (not a failure inside the first evaluation)."""
    with pytest.raises(ConfigError, match=r"fitness\.foot_clearance .*standing gap"):
        config.from_dict({"preset": "quick", "fitness": {"foot_clearance": 0.03}})
    ok = config.from_dict({"preset": "quick", "fitness": {"foot_clearance": 0.02}})
    assert ok.fitness.foot_clearance == 0.02


def test_quick_restart_is_quick_with_planar_restarts():
    """`make run`'s planar stage: the quick preset, plus a fresh population at
    each 500th generation while the best barely walks (< 0.1 d_v)."""
    a, b = config.to_dict(config.preset("quick")), config.to_dict(
        config.preset("quick_restart")
    )
    ev_a, ev_b = a.pop("evolution"), b.pop("evolution")
    assert {k: v for k, v in a.items() if k != "preset"} == {
        k: v for k, v in b.items() if k != "preset"
    }
    assert {k for k in ev_a if ev_a[k] != ev_b[k]} == {"restart_below", "restart_after"}
    assert (ev_b["restart_below"], ev_b["restart_after"]) == (0.1, 500)
    assert ev_a["restart_below"] == 0  # quick itself never restarts


def test_print_config_of_a_3d_preset_is_toml_in_a_fresh_process():
    """A 3-D preset's config imports MJX, which prints a line on stdout where
    its optional warp backend is absent: that line is dropped, so the printed
    config is TOML as it stands (``cpgevo evolve ... --print-config >
    F.toml``) and stderr stays empty."""
    proc = subprocess.run(
        [sys.executable, "-m", "cpgevo.cli", "evolve", "--preset", "cma3d",
         "--print-config"],  # fmt: skip
        capture_output=True, text=True, check=True, timeout=300,
    )
    assert tomllib.loads(proc.stdout)["preset"] == "cma3d"
    assert "warp" not in proc.stderr
