"""``cpgevo check`` (cpgevo.body.check, beyond the paper): a 3-D run's best
against disturbances it never saw, on a tiny run folder (the walking 3-D
fixture as a run's best.json), ``--quick`` and short walks."""

import json
from pathlib import Path

import numpy as np
import pytest

from cpgevo import cli
from cpgevo.body import check
from cpgevo.evolve import config, runfolder

FIXTURE = Path(__file__).parent / "fixtures" / "walking_genome_3d.json"


def _run_folder(path: Path, preset: str = "quick3d", best: bool = True) -> Path:
    cfg = config.from_dict({"preset": preset})
    path.mkdir(parents=True)
    runfolder.write_json(path / "config.json", runfolder.config_record("run", cfg))
    if best:
        genes = json.loads(FIXTURE.read_text())["genes"]
        runfolder.write_json(path / "best.json", {"genes": genes})
    return path


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    run = _run_folder(tmp_path_factory.mktemp("check") / "run")
    code = cli.main(["check", str(run), "--quick", "--seconds", "1.5", "--starts", "4"])
    return run, code


def test_check_writes_its_files(checked, capsys):
    run, code = checked
    assert code == 0
    for f in check.FILES:
        assert (run / f).is_file()
    c = json.loads((run / "check.json").read_text())
    assert {"starts", "pushes", "variations", "slopes", "straight", "wall_s",
            "gait_period_s", "seed"} <= set(c)  # fmt: skip
    assert [s["joint_noise_rad"] for s in c["starts"]] == list(check.NOISES)
    assert all(s["walks"] == 4 for s in c["starts"])
    for name in check.DIRECTIONS:
        rows = c["pushes"][name]
        assert [r["impulse_Ns"] for r in rows] == [1.0, 3.0]
        assert all(sum(r["stay_up_by_phase"]) == r["stay_up"] for r in rows)
    # A harder push never keeps more walks up (the same starts and phases).
    for name in check.DIRECTIONS:
        weak, strong = c["pushes"][name]
        assert strong["stay_up"] <= weak["stay_up"] or weak["stay_up"] == 4
    st = c["straight"]
    assert {"forward_speed", "lateral_drift_m", "lateral_drift_pct",
            "heading_change_deg"} <= set(st)  # fmt: skip
    assert st["forward_speed"] > 0  # the fixture walks forward
    assert 0.2 < c["gait_period_s"] < 2.0
    md = (run / "check.md").read_text()
    assert "push left 3 N*s" in md and "heading change" in md


def test_check_is_its_seeds(checked, tmp_path):
    """The same seed gives the same check; the run folder does not enter."""
    run, _ = checked
    c = json.loads((run / "check.json").read_text())
    genes = json.loads(FIXTURE.read_text())["genes"]
    again = check.run_check(genes, seconds=1.5, starts=4, quick=True)
    assert again["starts"] == c["starts"] and again["slopes"] == c["slopes"]
    assert check.group_seed(0, "disturbed") != check.group_seed(1, "disturbed")


def test_gait_period_of_the_fixture():
    genes = np.asarray(json.loads(FIXTURE.read_text())["genes"], np.float32)
    from cpgevo.body import fitness3d
    from cpgevo.measure import terms

    p = check.gait_period(genes, fitness3d.env_config(terms.default_config()), 10.0)
    assert 0.2 < p < 2.0  # the fixture steps fast: 0.34 s


@pytest.mark.parametrize(
    "setup, args, message",
    [
        (None, [], "run folder not found"),
        ("planar", [], "is a planar run"),
        ("no best", [], "has no best.json"),
        ("3d", ["--starts", "0"], "--starts must be"),
        ("3d", ["--seconds", "-1"], "--seconds must be"),
    ],
)
def test_check_bad_input_is_one_line(tmp_path, capsys, setup, args, message):
    run = tmp_path / "run"
    if setup == "planar":
        _run_folder(run, preset="quick")
    elif setup == "no best":
        _run_folder(run, best=False)
    elif setup == "3d":
        _run_folder(run)
    before = sorted(p.name for p in run.iterdir()) if run.exists() else None
    assert cli.main(["check", str(run), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cpgevo: error:") and message in err[0]
    after = sorted(p.name for p in run.iterdir()) if run.exists() else None
    assert before == after  # nothing written
