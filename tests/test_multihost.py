"""Several processes under jax.distributed, on this machine: two `cpgevo`
processes (one CPU device each, gloo collectives, a coordinator on localhost)
against one process with two forced CPU devices.

What is promised (docs/scaling.md, "On several hosts"): the two-process run is
the one-process run on as many devices, to the last bit; process 0 alone
touches the run folder; a signal to any process stops all of them at the same
chunk end with a checkpoint, and the resumed run equals the one never
stopped; an error on process 0 ends every process with the same one-line
message instead of leaving them waiting in a collective.
"""

import os
import signal
import socket
import subprocess
import sys
import threading

import jax
import numpy as np
import pytest

from cpgevo.evolve import checkpoint, multihost

CONFIG = """\
preset = "quick"
[evolution]
population = 10
children = 4
generations = {generations}
seed = 3
[fitness]
n_steps = 40
warmup_steps = 10
[run]
chunk = 4
checkpoint_every = 4
log_every = 2
figures = false
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    # One CPU device per process (the command line would give one per core):
    # the pair is compared with one process on two forced devices.
    env["CPGEVO_CPU_DEVICES"] = "1"
    env["CPGEVO_JAX_CACHE"] = jax.config.jax_compilation_cache_dir or "off"
    env.update(extra)
    return env


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "cpgevo.cli", *args]


def _start_pair(args, outs, env0=None, env1=None):
    """Process 0 and 1 of one distributed `cpgevo` command; ``outs`` are their
    --out arguments (or None where ``args`` names the folder itself)."""
    port = _free_port()
    procs = []
    for i, (out, extra) in enumerate(zip(outs, (env0, env1), strict=True)):
        cmd = list(args) + (["--out", str(out)] if out is not None else [])
        cmd += ["--coordinator", f"127.0.0.1:{port}"]
        cmd += ["--num-processes", "2", "--process-id", str(i)]
        procs.append(
            subprocess.Popen(
                _cli(*cmd),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=_env(**(extra or {})),
            )
        )
    return procs


def _wait(procs, timeout=600):
    out = []
    for p in procs:
        try:
            stdout, stderr = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        out.append((p.returncode, stdout, stderr))
    return out


def _one_process(args, out, devices=2):
    flags = f"--xla_force_host_platform_device_count={devices}"
    proc = subprocess.run(
        _cli(*args, "--out", str(out)),
        capture_output=True,
        text=True,
        env=_env(XLA_FLAGS=flags),
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]


def _final_state(run_dir):
    steps = checkpoint.list_steps(run_dir / "checkpoints")
    return checkpoint.restore(run_dir / "checkpoints", step=steps[-1])[1]


def _same_files(a, b):
    assert (a / "best.json").read_text() == (b / "best.json").read_text()
    assert (a / "metrics.jsonl").read_text() == (b / "metrics.jsonl").read_text()


def _same_run(a, b):
    _same_files(a, b)
    sa, sb = _final_state(a), _final_state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def _cpgevo_lines(text):
    return [x for x in text.splitlines() if x.startswith("cpgevo")]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("multihost")
    for n in (12, 24):
        (root / f"g{n}.toml").write_text(CONFIG.format(generations=n))
    return root


@pytest.mark.slow
def test_two_processes_run_as_one_process_on_two_devices(setup):
    args = ["evolve", "--config", str(setup / "g12.toml"), "--no-progress"]
    run = setup / "pair"
    elsewhere = setup / "absent" / "not-used"  # process 1's --out: never touched
    (r0, out0, err0), (r1, out1, err1) = _wait(_start_pair(args, [run, elsewhere]))
    assert (r0, r1) == (0, 0), err0[-3000:] + err1[-3000:]
    assert not (setup / "absent").exists()
    assert _cpgevo_lines(err1) == [] and "best fitness" not in out1
    assert "best fitness" in out0  # `cpgevo show`'s summary, from process 0
    _one_process(args, setup / "single")
    _same_run(run, setup / "single")
    names = sorted(p.name for p in run.iterdir())
    assert names == sorted(p.name for p in (setup / "single").iterdir())


@pytest.mark.slow
def test_a_sweep_on_two_processes(setup):
    """Three runs (padded to four) split over the two processes' devices."""
    runs = """
[[sweep.runs]]
name = "a"
[[sweep.runs]]
name = "b"
desired_speed = 0.2
[[sweep.runs]]
name = "c"
seed = 4
"""
    toml = setup / "sweep.toml"
    k1 = CONFIG.format(generations=8).replace("children = 4", "children = 1")
    toml.write_text(k1 + runs)
    args = ["sweep", "--config", str(toml), "--no-progress"]
    out = setup / "sweep-pair"
    results = _wait(_start_pair(args, [out, out]))
    assert [r for r, _, _ in results] == [0, 0], results[0][2][-3000:]
    _one_process(args, setup / "sweep-single")
    single = setup / "sweep-single"
    for name in ("a", "b", "c"):
        _same_files(out / "runs" / name, single / "runs" / name)
    assert (out / "summary.md").read_text() == (single / "summary.md").read_text()
    sa, sb = _final_state(out), _final_state(single)
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


# A tiny 3-D run with every host call a run can make: closed loop (feedback, a
# MuJoCo C call per control cycle), fresh draws of starts and disturbances
# (host callbacks too), a hall of fame; 7 genomes and k = 3 padded to 8 and 4.
CONFIG_3D = """\
preset = "quick3d"
[evolution]
population = 7
children = 3
generations = 4
seed = 2
[run]
chunk = 2
checkpoint_every = 2
log_every = 1
figures = false
[fitness]
warmup_steps = 10
[physics]
seconds = 0.3
starts = 2
impl = "c"
feedback = "roll:hip_roll:evolve"
redraw_every = 2
hall_of_fame = 2
push_impulse = 1.5
push_window = [0.05, 0.15]
mass_range = 0.1
latency = 1
"""


@pytest.mark.slow
def test_a_3d_mujoco_c_run_on_two_processes(setup):
    """Each process walks its own rows in its own MuJoCo C on one device
    (``sharding.local_batch`` on ``process_mesh``): the two-process run is the
    one-process run within float32 rounding, and one process uses one device
    whatever it has (two forced devices give the 1-device run to the bit).

    The two-process program rounds a few ulps apart: the SSGA's mutation is a
    fused multiply-add in the 1-device program and not in a partitioned one
    (docs/scaling.md); the tiny horizon keeps a walk's chaos from growing an
    ulp into another walk, so this is a test of the plumbing."""
    toml = setup / "c3d.toml"
    toml.write_text(CONFIG_3D)
    args = ["evolve", "--config", str(toml), "--no-progress"]
    run, elsewhere = setup / "c3d-pair", setup / "absent3d" / "not-used"
    (r0, _, err0), (r1, _, err1) = _wait(_start_pair(args, [run, elsewhere]))
    assert (r0, r1) == (0, 0), err0[-3000:] + err1[-3000:]
    assert not (setup / "absent3d").exists()
    one, forced = setup / "c3d-one", setup / "c3d-forced"
    _one_process(args, one, devices=1)
    _one_process(args, forced, devices=2)
    _same_run(one, forced)
    a, b = _final_state(one), _final_state(run)
    assert a.keys() == b.keys()
    init_a = checkpoint.restore(one / "checkpoints", step=0)[1]["fitness"]
    init_b = checkpoint.restore(run / "checkpoints", step=0)[1]["fitness"]
    np.testing.assert_allclose(init_a, init_b, rtol=1e-6)
    np.testing.assert_allclose(a["genes"], b["genes"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a["hof_fitness"], b["hof_fitness"], rtol=1e-5)
    np.testing.assert_array_equal(a["hof_n"], b["hof_n"])


@pytest.mark.slow
def test_a_signal_to_one_process_stops_both_and_resume_is_exact(setup):
    args = ["evolve", "--config", str(setup / "g24.toml"), "--no-progress"]
    run = setup / "signalled"
    pause = {"CPGEVO_TEST_CHECKPOINT_PAUSE": "3@8"}  # process 0, checkpoint 8
    procs = _start_pair(args, [run, run], env0=pause)
    watchdog = threading.Timer(600, lambda: [p.kill() for p in procs])
    watchdog.start()
    try:
        for line in procs[0].stderr:  # process 1 waits for process 0 in here
            if "checkpoint 8 paused" in line:
                break
        else:
            pytest.fail("process 0 ended before checkpoint 8")
    finally:
        watchdog.cancel()
    procs[1].send_signal(signal.SIGTERM)  # the other process, not the writer
    rest = procs[0].stderr.read()
    (r0, _, _), (r1, _, err1) = _wait(procs)
    assert (r0, r1) == (143, 143), rest[-2000:] + err1[-2000:]
    assert "another process got SIGTERM" in rest
    assert "got SIGTERM" in err1
    # both stopped once checkpoint 8, in flight when the signal came, was
    # written (as one process does): nothing newer, nothing left half done
    assert checkpoint.list_steps(run / "checkpoints")[-1] == 8
    assert "interrupted at generation 8 of 24" in rest

    resumed = _wait(_start_pair(["resume", str(run), "--no-progress"], [None, None]))
    assert [r for r, _, _ in resumed] == [0, 0], resumed[0][2][-3000:]
    _one_process(args, setup / "uninterrupted")
    _same_run(run, setup / "uninterrupted")


@pytest.mark.parametrize(
    "args, message",
    [
        # the folder already holds a run: process 0's check, reported by both
        (["evolve", "--out", "{taken}"], "already holds a run"),
        (["resume", "{missing}"], "run folder not found"),
        # each process must own part of the mesh
        (["evolve", "--devices", "1", "--out", "{fresh}"], "multiple of 2"),
    ],
)
def test_an_error_ends_every_process_with_one_line(tmp_path, args, message):
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "config.json").write_text("{}")
    paths = {"taken": taken, "missing": tmp_path / "missing", "fresh": tmp_path / "f"}
    args = [a.format(**{k: str(v) for k, v in paths.items()}) for a in args]
    results = _wait(_start_pair(args, [None, None]), timeout=300)
    for i, (code, _, err) in enumerate(results):
        lines = _cpgevo_lines(err)
        assert code == 2 and len(lines) == 1 and message in lines[0], (i, err)
        assert "Traceback" not in err
    assert not (tmp_path / "f").exists()


def test_one_process_is_the_plain_local_case():
    """Without jax.distributed every agreement is the local value, with no
    collective (the functions return their input)."""
    assert multihost.count() == 1 and multihost.is_primary()
    assert multihost.agree_signal(None) is None
    assert multihost.agree_signal(15) == 15
    assert multihost.broadcast_json({"a": [1, 2]}) == {"a": [1, 2]}
    tree = {"x": np.array([-0.0, np.nan], np.float32)}
    assert multihost.broadcast_arrays(tree, {"x": [[2], "<f4"]})["x"] is tree["x"]
    multihost.check_same("anything", [1, 2])
    assert multihost.on_primary(lambda a, b=0: a + b, 1, b=2) == 3


def test_initialize_refuses_half_given_arguments():
    from cpgevo.errors import ConfigError

    with pytest.raises(ConfigError, match="go together"):
        multihost.initialize("127.0.0.1:1", num_processes=2)
    with pytest.raises(ConfigError, match="not in"):
        multihost.initialize("127.0.0.1:1", num_processes=2, process_id=2)
