"""Issue #7 as a user meets it: real ``cpgevo`` commands killed, interrupted,
raced, starved of disk and fed bad input, with the real fitness (tiny).

tests/test_checkpoint.py and tests/test_evolution.py prove most of these
promises at the API level with a stand-in fitness; here they are proven through
the command line, each against one uninterrupted reference run
(``reference``), compared bit for bit: ``best.json``, ``metrics.jsonl`` and the
final checkpoint's arrays. docs/reliability.md maps each promise to its test.
"""

import ast
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cpgevo import cli
from cpgevo.errors import ConfigError, InputFileError, MissingPathError
from cpgevo.evolve import checkpoint, config, evolution, runfolder

ROOT = Path(__file__).resolve().parents[1]

# 120 generations of 6 genomes on 25-step walks: about 1 s of evolution after
# the compile (cached), 5 checkpoints of which 2 are kept.
TINY_TOML = """\
preset = "quick"
[evolution]
population = 6
generations = 120
seed = 1
[run]
chunk = 4
checkpoint_every = 24
log_every = 4
keep_checkpoints = 2
figures = false
[fitness]
n_steps = 20
warmup_steps = 5
"""
TOTAL = 120


def cli_env(**extra):
    return dict(os.environ, PYTHONUNBUFFERED="1", **extra)


def cpgevo(*args, env=None, timeout=180):
    """Run ``python -m cpgevo.cli`` to completion."""
    return subprocess.run(
        [sys.executable, "-m", "cpgevo.cli", *map(str, args)],
        capture_output=True,
        text=True,
        env=env or cli_env(),
        timeout=timeout,
    )


class Background:
    """A ``cpgevo`` process whose stderr is collected by a thread."""

    def __init__(self, *args, env=None):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cpgevo.cli", *map(str, args)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env or cli_env(),
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line)

    @property
    def stderr(self) -> str:
        return "".join(self.lines)

    def wait_until(self, done, what: str, timeout: float = 120):
        deadline = time.time() + timeout
        while time.time() < deadline:
            if done():
                return
            if self.proc.poll() is not None:
                self._reader.join(5)
                if done():
                    return
                break
            time.sleep(0.02)
        self.kill()
        pytest.fail(f"never saw {what}; stderr:\n{self.stderr}")

    def wait_for_line(self, text: str, timeout: float = 120):
        self.wait_until(lambda: text in self.stderr, repr(text), timeout)

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(30)
        self._reader.join(5)

    def finish(self, timeout: float = 120) -> int:
        rc = self.proc.wait(timeout)
        self._reader.join(5)
        return rc


@pytest.fixture(scope="module")
def toml(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    path.write_text(TINY_TOML)
    return path


@pytest.fixture(scope="module")
def reference(toml, tmp_path_factory) -> Path:
    """The run never interrupted."""
    out = tmp_path_factory.mktemp("ref") / "run"
    done = cpgevo("evolve", "--config", toml, "--out", out, "--no-progress")
    assert done.returncode == 0, done.stderr
    return out


def steps(run: Path) -> list[int]:
    return checkpoint.list_steps(run / "checkpoints")


def metrics_generations(run: Path) -> list[int]:
    return [r["generation"] for r in runfolder.read_metrics(run / "metrics.jsonl")]


def assert_same_result(ref: Path, run: Path):
    """Bit-identical: best genome and fitness, metrics, final state."""
    a = json.loads((ref / "best.json").read_text())
    b = json.loads((run / "best.json").read_text())
    assert a["genes"] == b["genes"] and a["fitness"] == b["fitness"]
    assert a == b
    assert (ref / "metrics.jsonl").read_bytes() == (run / "metrics.jsonl").read_bytes()
    ga, ta, _, _ = checkpoint.restore(ref / "checkpoints")
    gb, tb, _, _ = checkpoint.restore(run / "checkpoints")
    assert ga == gb == TOTAL
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)
    assert not list((run / "checkpoints").glob("*.partial-*"))


def resume_ok(run: Path, *extra) -> subprocess.CompletedProcess:
    done = cpgevo("resume", run, "--no-progress", *extra)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    return done


def main(argv) -> int:
    """``cli.main`` in this process; a usage error exits from argparse."""
    try:
        return cli.main(argv)
    except SystemExit as exit:
        return exit.code


def one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1 and lines[0].startswith("cpgevo: error: "), lines
    return lines[0]


# --- SIGKILL ---------------------------------------------------------------


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_is_bit_identical(reference, toml, tmp_path):
    # Killed between checkpoints, with metrics already written past the last
    # one. The pause at the final checkpoint only guarantees the kill lands
    # before the run ends.
    out = tmp_path / "run"
    env = cli_env(CPGEVO_TEST_CHECKPOINT_PAUSE=f"60@{TOTAL}")
    proc = Background(
        "evolve", "--config", toml, "--out", out, "--no-progress", env=env
    )
    proc.wait_until(
        lambda: any(g > 52 for g in metrics_generations(out)), "generation 52"
    )
    proc.kill()
    assert proc.proc.returncode == -signal.SIGKILL
    last = steps(out)[-1]
    assert 48 <= last < TOTAL and max(metrics_generations(out)) >= last
    done = resume_ok(out)
    assert f"from generation {last}" in done.stderr
    assert_same_result(reference, out)


@pytest.mark.slow
def test_sigkill_while_writing_checkpoint(reference, toml, tmp_path):
    # Checkpoint 48 is written but not yet published when the writer dies.
    out = tmp_path / "run"
    env = cli_env(CPGEVO_TEST_CHECKPOINT_PAUSE="60@48")
    proc = Background(
        "evolve", "--config", toml, "--out", out, "--no-progress", env=env
    )
    proc.wait_for_line("checkpoint 48 paused")
    proc.kill()
    ck = out / "checkpoints"
    assert steps(out) == [0, 24]
    (partial,) = ck.glob("48.partial-*")
    assert (partial / "meta.json").is_file(), "the write was complete but unpublished"
    done = resume_ok(out)
    assert "from generation 24" in done.stderr
    assert_same_result(reference, out)


# --- SIGINT / SIGTERM --------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize(
    "signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["INT", "TERM"]
)
def test_second_signal_during_checkpoint_does_not_tear_it(
    reference, toml, tmp_path, signum, code
):
    out = tmp_path / "run"
    env = cli_env(CPGEVO_TEST_CHECKPOINT_PAUSE="2@48")
    proc = Background(
        "evolve", "--config", toml, "--out", out, "--no-progress", env=env
    )
    proc.wait_for_line("checkpoint 48 paused")
    proc.proc.send_signal(signum)
    time.sleep(0.2)
    proc.proc.send_signal(signum)  # the impatient second Ctrl-C
    proc.proc.send_signal(signal.SIGINT)
    assert proc.finish() == code, proc.stderr
    err = proc.stderr
    assert f"got {signal.Signals(signum).name}" in err
    assert "still checkpointing, please wait" in err
    assert (
        f"cpgevo: interrupted at generation 48 of {TOTAL} (checkpoint saved); "
        f"continue with: cpgevo resume {out}"
    ) in err
    assert "Traceback" not in err
    gen, _, _, skipped = checkpoint.restore(out / "checkpoints")
    assert gen == 48 and skipped == []
    assert not list((out / "checkpoints").glob("*.partial-*"))
    resume_ok(out)
    assert_same_result(reference, out)


# --- corrupt checkpoints -------------------------------------------------------


def _state_files(step_dir: Path) -> list[Path]:
    return sorted(
        p
        for p in (step_dir / "state").rglob("*")
        if p.is_file() and p.stat().st_size > 0 and not p.name.endswith(".json")
    )


def _files(folder: Path) -> dict:
    return {
        p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncate", "flip", "meta"])
def test_corrupt_latest_checkpoint_is_reported_and_kept(reference, tmp_path, damage):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    latest = out / "checkpoints" / str(TOTAL)
    if damage == "meta":
        (latest / "meta.json").write_text('{"layout_version": 1, "gener')
    else:
        for p in _state_files(latest):
            data = bytearray(p.read_bytes())
            if damage == "truncate":
                data = data[: len(data) // 2]
            else:
                data[len(data) // 2] ^= 0xFF
            p.write_bytes(bytes(data))
    damaged = _files(latest)
    done = resume_ok(out)
    assert f"cpgevo: checkpoint {TOTAL} is unusable (" in done.stderr
    assert "kept, not used" in done.stderr
    assert f"from generation {TOTAL - 24}" in done.stderr
    # Nothing deleted: the bad folder was moved aside, byte for byte, and a
    # good checkpoint of the same generation written in its place.
    aside = out / "checkpoints" / f"{TOTAL}.corrupt-0"
    assert _files(aside) == damaged
    assert_same_result(reference, out)


@pytest.mark.slow
def test_no_good_checkpoint_is_one_line_and_deletes_nothing(reference, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    for s in steps(out):
        (out / "checkpoints" / str(s) / "meta.json").write_text("garbage")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    done = cpgevo("resume", out, "--no-progress")
    assert done.returncode == 2
    line = one_error_line(done.stderr)
    assert "no usable checkpoint" in line and f"{TOTAL}: meta.json" in line
    after = sorted(p.relative_to(out) for p in out.rglob("*"))
    assert after == before


# --- two writers ---------------------------------------------------------------


@pytest.mark.slow
def test_second_writer_refused_and_killed_lock_not_stuck(
    reference, toml, tmp_path, capfd
):
    out = tmp_path / "run"
    env = cli_env(CPGEVO_TEST_CHECKPOINT_PAUSE="60@0")
    first = Background(
        "evolve", "--config", toml, "--out", out, "--no-progress", env=env
    )
    first.wait_for_line("checkpoint 0 paused")
    # The second writer is this process (flock is per process, as for a CLI).
    assert cli.main(["resume", str(out), "--no-progress"]) == 2
    line = one_error_line(capfd.readouterr().err)
    assert f"{out} is being written by another process (pid {first.proc.pid})" in line
    argv = ["evolve", "--config", str(toml), "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 2
    assert "already holds a run" in one_error_line(capfd.readouterr().err)
    first.kill()  # SIGKILL with the lock held and no checkpoint published
    done = resume_ok(out)
    assert "no checkpoint yet; starting from generation 0" in done.stderr
    assert_same_result(reference, out)


@pytest.mark.slow
def test_two_evolves_racing_for_a_new_folder(toml, tmp_path):
    # Both start at once on a folder that does not exist yet: one runs, the
    # other refuses (locked, or already holding a run) and writes nothing.
    out = tmp_path / "run"
    env = cli_env(CPGEVO_TEST_CHECKPOINT_PAUSE="60@0")
    args = ("evolve", "--config", toml, "--out", out, "--no-progress")
    procs = [Background(*args, env=env), Background(*args, env=env)]
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (
            any(p.proc.poll() is not None for p in procs)
            and any("checkpoint 0 paused" in p.stderr for p in procs)
        ):
            time.sleep(0.05)
        winner = [p for p in procs if "checkpoint 0 paused" in p.stderr]
        loser = [p for p in procs if p.proc.poll() is not None]
        assert len(winner) == 1 and len(loser) == 1, [p.stderr for p in procs]
        loser[0].finish()
        assert loser[0].proc.returncode == 2
        line = one_error_line(loser[0].stderr)
        assert "being written by another process" in line or "already holds" in line
    finally:
        for p in procs:
            p.kill()
    assert json.loads((out / "config.json").read_text())["kind"] == "run"


# --- full disk, unwritable folders ----------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("what", ["checkpoint", "metrics"])
def test_full_disk_mid_run_leaves_folder_resumable(
    reference, toml, tmp_path, monkeypatch, capfd, what
):
    out = tmp_path / "run"
    enospc = OSError(errno.ENOSPC, "No space left on device")
    if what == "checkpoint":
        real_save = checkpoint._orbax_save

        def save(path, tree):
            if "48.partial" in str(path):
                raise enospc
            real_save(path, tree)

        monkeypatch.setattr(checkpoint, "_orbax_save", save)
    else:
        calls = []

        def fake_open(path, *args, **kw):
            if str(path).endswith("metrics.jsonl"):
                calls.append(path)
                if len(calls) == 15:  # the append after generation 52
                    raise enospc
            return open(path, *args, **kw)

        monkeypatch.setattr(runfolder, "open", fake_open, raising=False)
    argv = ["evolve", "--config", str(toml), "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    if what == "checkpoint":
        assert line == (
            f"cpgevo: error: could not write checkpoint {out}/checkpoints/48: "
            "the disk is full; earlier checkpoints are untouched"
        )
        assert steps(out) == [0, 24]
    else:
        assert line.startswith(f"cpgevo: error: cannot write {out}/metrics.jsonl")
        assert "No space left on device" in line and "stays resumable" in line
    assert not list((out / "checkpoints").glob("*.partial-*"))
    monkeypatch.undo()
    assert cli.main(["resume", str(out), "--no-progress"]) == 0
    assert_same_result(reference, out)


@pytest.mark.slow
def test_real_write_failure_is_one_line_and_resumable(tmp_path):
    # A real I/O error through orbax and tensorstore, not a monkeypatch: the
    # kernel refuses to grow any file past LIMIT bytes (RLIMIT_FSIZE, EFBIG), as a
    # full disk refuses with ENOSPC. tensorstore raises it as a ValueError
    # "[os_error_code='27']", which once escaped as a traceback, and orbax's
    # threads printed "Event loop is closed" tracebacks around the error.
    cfg = tmp_path / "quiet.toml"  # metrics stay small: only orbax hits the limit
    # 64 genomes, not 6: the genes alone are 13.6 kB, so every orbax layout
    # holds a data file over LIMIT. With 6 (1.3 kB of genes) orbax wrote one
    # data file of 2,332 bytes at one checkpoint and two of 1,296 and 1,568 at
    # the next of the same run (measured), and a CI run on a loaded machine got
    # every checkpoint through and failed on best.json instead.
    cfg.write_text(
        TINY_TOML.replace("log_every = 4", f"log_every = {TOTAL}").replace(
            "population = 6", "population = 64"
        )
    )
    reference = tmp_path / "ref"
    done = cpgevo("evolve", "--config", cfg, "--out", reference, "--no-progress")
    assert done.returncode == 0, done.stderr
    # The compile cache is read but never written under the limit (an entry
    # cut at LIMIT would poison it): nothing is big enough to be stored.
    # LIMIT lets config.json (1894 bytes with the [physics] section, its
    # feedback, disturbance, redraw and command keys, the robot's physics
    # options, evolution.speculative* and the strategy keys) through and stops
    # the first checkpoint, with room on both sides for more config keys.
    limit = 4096
    cache = Path(
        os.environ.get("CPGEVO_JAX_CACHE", Path.home() / ".cache" / "cpgevo" / "jax")
    )
    started = time.time()
    out = tmp_path / "run"

    # The limit is set in the child before it execs the CLI (a preexec_fn would
    # fork this multithreaded JAX process).
    limited = (
        "import os, resource, sys; "
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit})); "
        "os.execv(sys.executable, [sys.executable, '-m', 'cpgevo.cli', *sys.argv[1:]])"
    )
    done = subprocess.run(
        [sys.executable, "-c", limited, "evolve", "--config", str(cfg)]
        + ["--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=180,
        env=cli_env(JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=str(10**15)),
    )
    cut = [
        p
        for p in (cache.iterdir() if cache.is_dir() else [])
        if p.stat().st_mtime >= started - 1 and p.stat().st_size <= limit
    ]
    for p in cut:  # never leave a truncated entry in the shared cache
        p.unlink()
    assert cut == [], "the limited run wrote to the compile cache"
    assert done.returncode == 2, done.stderr
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith("cpgevo: error: could not write checkpoint "), line
    assert line.endswith("File too large; earlier checkpoints are untouched")
    assert "Traceback" not in done.stderr, done.stderr  # orbax's threads too
    assert done.stderr.count("cpgevo: error:") == 1
    assert not list((out / "checkpoints").glob("*.partial-*"))
    resume_ok(out)
    a = json.loads((reference / "best.json").read_text())
    assert json.loads((out / "best.json").read_text()) == a
    ta = checkpoint.restore(reference / "checkpoints")[1]
    tb = checkpoint.restore(out / "checkpoints")[1]
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)


@pytest.mark.slow
def test_relative_run_folder(reference, toml, tmp_path, monkeypatch):
    # orbax wants absolute paths; `--out runs/x` once crashed at checkpoint 0.
    monkeypatch.chdir(tmp_path)
    argv = ["evolve", "--config", str(toml), "--out", "runs/x", "--no-progress"]
    assert cli.main(argv) == 0
    assert cli.main(["resume", "runs/x", "--no-progress"]) == 0
    assert_same_result(reference, tmp_path / "runs" / "x")


def test_unwritable_output_folder(toml, tmp_path, capfd):
    # Tests run as root, so permissions do not stop writes: a path through a
    # regular file does.
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    for out in (blocker / "run", blocker):
        argv = ["evolve", "--config", str(toml), "--out", str(out), "--no-progress"]
        assert cli.main(argv) == 2
        line = one_error_line(capfd.readouterr().err)
        assert f"cannot write the run folder {out}" in line
    assert blocker.read_text() == "not a folder"


# --- every user error: exit 2, one line, no traceback ---------------------------

GENES_CASES = {
    # name: (file contents or None for a missing file, expected message part)
    "missing": (None, "genes file not found"),
    "not-json": ("[1, 2,", "not valid JSON"),
    "empty": ("", "not valid JSON"),
    "binary": (b"\xff\xfe\x00", "not valid JSON"),
    "short": (json.dumps([0.5] * 52), "expected 53 genes, got 52"),
    "long": (json.dumps([0.5] * 54), "expected 53 genes, got 54"),
    "strings": (json.dumps(["0.5"] * 53), "genes must be a JSON list of numbers"),
    "bools": (json.dumps([True] * 53), "genes must be a JSON list of numbers"),
    "nested": (json.dumps([[0.5] * 53]), "genes must be a JSON list of numbers"),
    "object": (json.dumps({"gens": [0.5] * 53}), "needs a 'genes' key"),
    "nan": ("[NaN" + ", 0.5" * 52 + "]", "genes must be finite"),
    "inf": ("[1e999" + ", 0.5" * 52 + "]", "genes must be finite"),
}


def _genes_file(tmp_path, name) -> Path:
    contents, _ = GENES_CASES[name]
    path = tmp_path / f"{name}.json"
    if isinstance(contents, bytes):
        path.write_bytes(contents)
    elif contents is not None:
        path.write_text(contents)
    return path


@pytest.mark.parametrize("command", ["walk", "simulate", "balance"])
@pytest.mark.parametrize("case", list(GENES_CASES))
def test_bad_genes_file_is_one_clear_line(command, case, tmp_path, capfd):
    path = _genes_file(tmp_path, case)
    out = tmp_path / "out"
    assert cli.main([command, "--genes", str(path), "--out", str(out)]) == 2
    line = one_error_line(capfd.readouterr().err)
    assert str(path) in line and GENES_CASES[case][1] in line, line
    assert not out.exists(), "nothing is written for a bad genes file"
    # The Python API raises the same message as a ValueError / FileNotFoundError.
    error = MissingPathError if case == "missing" else InputFileError
    with pytest.raises(error) as err:
        cli.load_genes_file(str(path))
    assert isinstance(err.value, FileNotFoundError if case == "missing" else ValueError)
    assert line == f"cpgevo: error: {err.value}"


@pytest.mark.slow
@pytest.mark.parametrize("command", ["walk", "simulate"])
def test_hostile_genes_file_runs_and_says_so(command, tmp_path, capfd):
    # Finite but absurd genes are a valid file: the walk is scored WORST_FITNESS
    # (never NaN) and nothing prints "nan".
    for name, genes in (("huge", [1e30] * 53), ("oob", [-50.0] * 50 + [50.0] * 3)):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(genes))
        argv = [command, "--genes", str(path), "--out", str(tmp_path / name)]
        if command == "simulate":
            argv += ["--seconds", "2"]
            argv[argv.index("--out") + 1] += ".png"
        assert cli.main(argv) == 0
        captured = capfd.readouterr()
        assert "nan" not in captured.out.lower(), captured.out
        assert "Traceback" not in captured.err
        if command == "walk" and name == "huge":
            assert "fitness: 1e+06 (invalid walk: non-finite)" in captured.out


# (argv after the command, TOML or None, expected part of the message)
CONFIG_CASES = {
    "unknown-key": (
        "[evolution]\npopulaton = 6\n",
        "evolution.populaton: unknown key (did you mean 'population'?)",
    ),
    "unknown-section": ("[evolutoin]\n", "did you mean 'evolution'?"),
    "preset-typo": ('preset = "quik"\n', "did you mean 'quick'?"),
    "invalid-toml": ("[evolution]\npopulation = = 6\n", "invalid TOML"),
    "wrong-type": (
        '[evolution]\npopulation = "ten"\n',
        "evolution.population: expected an integer",
    ),
    "float-for-int": (
        "[evolution]\ngenerations = 2.5\n",
        "evolution.generations: expected an integer",
    ),
    "bool-for-number": ("[evolution]\nalpha = true\n", "evolution.alpha: expected a"),
    "population": (
        "[evolution]\npopulation = 1\n",
        "evolution.population must be >= 2",
    ),
    "generations": (
        "[evolution]\ngenerations = 0\n",
        "evolution.generations must be >= 1",
    ),
    "k-above-population": (
        "[evolution]\npopulation = 6\nchildren = 6\n",
        "evolution.children must be in [1, population - 1 = 5]",
    ),
    "bounds-order": (
        "[bounds]\ngain_min = 3.5\n",
        "bounds.gain_min (3.5) must be below",
    ),
    "bounds-width": (
        "[bounds]\nweight_min = -3e38\nweight_max = 3e38\n",
        "bounds.weight_max - bounds.weight_min must fit a float32",
    ),
    "weights-inf": (
        "[fitness_params]\nweights = [0.2, 0.3, 0.2, 0.2, inf]\n",
        "fitness_params.weights[4]: expected a finite number",
    ),
    "weights-nan": (
        "[fitness_params]\nweights = [nan, 0.3, 0.2, 0.2, 0.1]\n",
        "fitness_params.weights[0]: expected a finite number",
    ),
    "weights-count": (
        "[fitness_params]\nweights = [0.2, 0.3]\n",
        "fitness_params.weights must have 6 numbers",
    ),
    "chunk-multiple": ("[run]\nchunk = 7\n", "a positive multiple of run.chunk"),
    "fitness-steps": ("[fitness]\nn_steps = 0\n", "fitness.n_steps"),
    "oscillator-dt": ("[oscillator]\ndt = -0.1\n", "oscillator.dt must be > 0"),
}


@pytest.mark.parametrize("case", list(CONFIG_CASES))
def test_bad_config_is_one_line_naming_the_field(case, tmp_path, capfd):
    text, expected = CONFIG_CASES[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "run"
    assert cli.main(["evolve", "--config", str(path), "--out", str(out)]) == 2
    line = one_error_line(capfd.readouterr().err)
    assert str(path) in line and expected in line, line
    if case == "invalid-toml":
        assert "line 2" in line
    assert not out.exists(), "validation comes before any file is written"
    with pytest.raises(ValueError) as err:  # the API: same message
        config.load(path)
    assert line == f"cpgevo: error: {err.value}"
    assert isinstance(err.value, ConfigError | InputFileError)


def test_other_user_errors_are_one_line(reference, toml, tmp_path, capfd):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    changed = tmp_path / "changed.toml"
    changed.write_text(
        TINY_TOML.replace("population = 6", "population = 8").replace(
            "log_every = 4", "log_every = 8"
        )
    )
    layout = tmp_path / "layout"
    shutil.copytree(reference, layout)
    record = json.loads((layout / "config.json").read_text())
    record["layout_version"] = 0
    (layout / "config.json").write_text(json.dumps(record))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text("{")
    foreign = []
    for i, text in enumerate(
        ["[]", "{}", '{"kind": "run", "config": 5}', '{"kind": "sweep", "config": {}}']
    ):
        foreign.append(tmp_path / f"foreign{i}")
        foreign[-1].mkdir()
        (foreign[-1] / "config.json").write_text(text)
    genes = tmp_path / "ok.json"
    genes.write_text(json.dumps([0.5] * 53))
    cases = [
        (["evolve", "--popuation", "6"], "(did you mean --population?)"),
        (["evolve", "--population", "x"], "invalid int value: 'x'"),
        (["evolve", "--population", "1"], "evolution.population must be >= 2"),
        (["evolve", "--config", tmp_path / "no.toml"], "config file not found"),
        (["evolve", "--config", toml, "--out", run], "already holds a run"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
        (["resume", tmp_path / "nowhere"], "run folder not found"),
        (["resume", tmp_path], "is not a run folder (no config.json)"),
        (["resume", broken], "config.json is unreadable"),
        (
            ["resume", run, "--config", changed],
            "evolution.population: 6 -> 8; run.log_every: 4 -> 8; "
            "these fields cannot change on resume: evolution.population",
        ),
        (["resume", run, "--generations", "10"], "must be at least that"),
        (["resume", layout], "state layout 0; this cpgevo"),
        (["show", tmp_path / "nowhere"], "run folder not found"),
        (["sweep", "--config", toml], "a sweep needs at least one [[sweep.runs]]"),
        (["simulate", "--seconds", "nan"], "--seconds must be positive"),
        (["balance", "--robots", "0"], "--robots must be >= 1"),
        (["balance", "--genes", genes, "--seconds", "-1"], "--seconds must be"),
        (["render", tmp_path / "none.npz"], "rollout file not found"),
    ]
    for folder in foreign:
        cases.append((["resume", folder], "config.json is malformed"))
        cases.append((["show", folder], "config.json is malformed"))
    before = (run / "config.json").read_bytes()
    for argv, expected in cases:
        assert main([str(a) for a in argv]) == 2, argv
        line = one_error_line(capfd.readouterr().err)
        assert expected in line, (argv, line)
    assert (run / "config.json").read_bytes() == before, "a refusal changes nothing"
    # An explicit override of a field that may change is accepted.
    allowed = tmp_path / "allowed.toml"
    allowed.write_text(TINY_TOML.replace("log_every = 4", "log_every = 8"))
    assert cli.main(["resume", str(run), "--config", str(allowed)]) == 2
    assert "--allow-change run.log_every" in one_error_line(capfd.readouterr().err)
    argv = ["resume", str(run), "--config", str(allowed), "--no-progress"]
    assert cli.main([*argv, "--allow-change", "run.log_every"]) == 0


def test_api_validates_hand_built_configs(tmp_path):
    # dataclasses.replace skips validation; evolve and run_sweep do not.
    import dataclasses

    base = config.preset("quick")
    bad = dataclasses.replace(
        base, evolution=dataclasses.replace(base.evolution, population=1)
    )
    with pytest.raises(ValueError, match="evolution.population must be >= 2"):
        evolution.evolve(bad, tmp_path / "a")
    sweep = config.sweep_from_dict(bad, {"runs": [{"name": "x"}]})
    with pytest.raises(ValueError, match="evolution.population must be >= 2"):
        evolution.run_sweep(sweep, tmp_path / "b")
    with pytest.raises(FileNotFoundError, match="run folder not found"):
        evolution.resume(tmp_path / "c")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_console_script_user_errors_print_one_line(tmp_path):
    # The installed entry point, not cli.main: no traceback and no other output.
    bad = tmp_path / "bad.toml"
    bad.write_text("[evolution]\npopulation = = 6\n")
    nan = tmp_path / "nan.json"
    nan.write_text("[NaN" + ", 0.5" * 52 + "]")
    # The venv's bin folder need not be on PATH (make calls .venv/bin/python).
    beside = Path(sys.executable).with_name("cpgevo")
    exe = str(beside) if beside.is_file() else shutil.which("cpgevo")
    assert exe, "the cpgevo console script is not installed"
    for argv in (["evolve", "--config", bad], ["walk", "--genes", nan]):
        done = subprocess.run(
            [exe, *map(str, argv)], capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 2 and done.stdout == ""
        one_error_line(done.stderr)
    debug = subprocess.run(
        [exe, "--debug", "evolve", "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert debug.returncode == 1 and "Traceback" in debug.stderr


# --- no pickle, eval or exec of user files -----------------------------------

UNSAFE_MODULES = {"pickle", "cPickle", "dill", "cloudpickle", "marshal", "shelve"}
UNSAFE_CALLS = {"eval", "exec", "compile"}


def unsafe_uses(source: str, name: str) -> list[str]:
    """Imports of pickle-like modules, eval / exec / compile calls, pickle-
    enabled loads (``allow_pickle=...``) and ``yaml.unsafe_load``."""
    found = []
    for node in ast.walk(ast.parse(source, name)):
        where = f"{name}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in UNSAFE_MODULES:
                    found.append(f"{where} import {alias.name}")
        elif isinstance(node, ast.ImportFrom):
            if (node.module or "").split(".")[0] in UNSAFE_MODULES:
                found.append(f"{where} from {node.module} import")
        elif isinstance(node, ast.Call):
            func = node.func
            if isinstance(func, ast.Name) and func.id in UNSAFE_CALLS:
                found.append(f"{where} {func.id}()")
            if isinstance(func, ast.Attribute) and func.attr == "unsafe_load":
                found.append(f"{where} .unsafe_load()")
            for kw in node.keywords:
                off = isinstance(kw.value, ast.Constant) and kw.value.value is False
                if kw.arg == "allow_pickle" and not off:
                    found.append(f"{where} allow_pickle=")
    return found


def test_scan_finds_unsafe_uses():
    src = (
        "import pickle\nfrom marshal import loads\nx = eval(s)\n"
        "np.load(p, allow_pickle=True)"
    )
    assert len(unsafe_uses(src, "probe.py")) == 4
    assert unsafe_uses("jax.eval_shape(f, x); np.load(p); re.compile(r)", "ok.py") == []


def test_no_pickle_or_eval_of_user_files():
    # Configs are TOML (tomllib), results JSON, checkpoints orbax (arrays and
    # JSON metadata), rollouts .npz without pickle.
    files = sorted((ROOT / "cpgevo").rglob("*.py"))
    files += sorted((ROOT / "experiments").glob("*.py"))
    assert len(files) > 10
    found = [
        use
        for path in files
        for use in unsafe_uses(path.read_text(), str(path.relative_to(ROOT)))
    ]
    assert found == []
