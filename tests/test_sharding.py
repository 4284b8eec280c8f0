"""Sharding: pad and mask, device counts, the free ``run.devices`` field, and
the same run on 1 and on 4 (forced CPU) devices, in subprocesses."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpgevo import cli
from cpgevo.errors import ConfigError
from cpgevo.evolve import config, runfolder, sharding
from cpgevo.planar import fitness


def test_pad_repeats_the_last_row_and_masks_it():
    x = jnp.arange(10.0).reshape(5, 2)
    keys = jax.random.split(jax.random.key(0), 5)
    (xp, kp), mask = sharding.pad((x, keys), 4)
    assert xp.shape == (8, 2) and kp.shape == (8,)
    np.testing.assert_array_equal(xp[:5], x)
    np.testing.assert_array_equal(xp[5:], np.repeat(x[4:], 3, axis=0))
    np.testing.assert_array_equal(mask, [True] * 5 + [False] * 3)
    np.testing.assert_array_equal(
        jax.random.key_data(kp[:5]), jax.random.key_data(keys)
    )
    assert jax.tree.map(jnp.shape, sharding.unpad((xp, kp), 5)) == ((5, 2), (5,))
    same, mask = sharding.pad(x, 5)
    assert same is x and bool(mask.all())
    assert [sharding.padded_size(n, 4) for n in (1, 4, 5, 8)] == [4, 4, 8, 8]


def test_pad_refuses_mismatched_batches():
    with pytest.raises(ConfigError, match="same leading"):
        sharding.pad((jnp.zeros(3), jnp.zeros(4)), 2)


def test_device_counts():
    n = jax.device_count()
    assert len(sharding.resolve_devices(0)) == n
    assert len(sharding.resolve_devices(None)) == n
    assert sharding.make_mesh(1).devices.size == 1
    for bad in (-1, n + 1):
        with pytest.raises(ConfigError, match="devices must be in"):
            sharding.resolve_devices(bad)


def test_one_cpu_device_per_core_unless_told(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv(sharding.CPU_DEVICES_ENV, raising=False)
    assert sharding.cpu_device_count() == sharding.available_cores() >= 1
    assert sharding.available_cores() <= (os.cpu_count() or 1)
    monkeypatch.setenv(sharding.CPU_DEVICES_ENV, "3")
    assert sharding.cpu_device_count() == 3
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    assert sharding.cpu_device_count() is None  # the user's flag wins
    monkeypatch.delenv("XLA_FLAGS")
    jax.devices()
    assert sharding.use_every_core() is None  # JAX has started: no change
    for bad in ("0", "two", "-1", "1.5", "100000"):
        monkeypatch.setenv(sharding.CPU_DEVICES_ENV, bad)
        with pytest.raises(ConfigError, match="CPGEVO_CPU_DEVICES must be an integer"):
            sharding.cpu_device_count()


def test_cli_bad_cpu_devices_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv(sharding.CPU_DEVICES_ENV, "many")
    out = tmp_path / "r"
    assert cli.main(["evolve", "--out", str(out)]) == 2 and not out.exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "CPGEVO_CPU_DEVICES" in err


def test_sharded_batch_on_one_device_is_the_function():
    fn = jax.vmap(lambda g: (jnp.sum(g**2), g * 2.0))
    g = jnp.arange(12.0).reshape(6, 2)
    out = jax.jit(sharding.sharded_batch(fn, sharding.make_mesh(1)))(g)
    for a, b in zip(out, fn(g), strict=True):
        np.testing.assert_array_equal(a, b)


def test_devices_is_validated_and_free_on_resume(tmp_path):
    with pytest.raises(ConfigError, match="run.devices"):
        config.from_dict({"run": {"devices": -1}})
    old = config.preset("quick")
    record = runfolder.config_record("run", old)
    new = config.with_overrides(old, **{"run.devices": 1})
    runfolder.check_resume_config(tmp_path, record, new, allow=())
    # a config.json written before run.devices existed resumes too
    del record["config"]["run"]["devices"]
    runfolder.check_resume_config(tmp_path, record, new, allow=())
    other = config.with_overrides(old, **{"run.log_every": 7})
    with pytest.raises(ConfigError, match="allow-change"):
        runfolder.check_resume_config(tmp_path, record, other, allow=())


def test_cli_devices_beyond_the_machine(tmp_path, capsys):
    out = tmp_path / "r"
    n = jax.device_count() + 1
    code = cli.main(["evolve", "--devices", str(n), "--out", str(out)])
    assert code == 2 and not out.exists()
    assert "devices must be in" in capsys.readouterr().err


# One process per device count: XLA_FLAGS must be set before JAX starts.
SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=" + sys.argv[1]
    import jax
    jax.config.update("jax_compilation_cache_dir", sys.argv[3])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from cpgevo.evolve import checkpoint, config, evolution
    out = {"devices": jax.device_count()}
    # k = 1 runs on one device; batched k on all of them
    out["meshes"] = [
        evolution._chunk_mesh(config.preset(p), False).devices.size
        for p in ("quick", "fast")
    ]
    base = {
        "preset": "quick",
        "evolution": {"population": 30, "generations": 6, "children": 6, "seed": 1},
        "run": {"chunk": 3, "checkpoint_every": 3, "log_every": 3,
                "figures": False, "devices": 0},
        "fitness": {"n_steps": 20, "warmup_steps": 5},
    }
    quiet = dict(progress=False, log=lambda s: None)
    cfg = config.from_dict(base)
    evolution.evolve(cfg, os.path.join(sys.argv[2], "run"), **quiet)
    best = json.load(open(os.path.join(sys.argv[2], "run", "best.json")))
    out["run"] = {"fitness": best["fitness"], "genes": best["genes"]}
    ckpts = os.path.join(sys.argv[2], "run", "checkpoints")
    tree = checkpoint.restore(ckpts, step=0)[1]
    out["initial"] = {k: tree[k].tolist() for k in ("genes", "fitness", "terms")}
    sweep = config.sweep_from_dict(cfg, {"runs": [
        {"name": "a"}, {"name": "b", "desired_speed": 0.2}, {"name": "c", "seed": 4}
    ]})
    evolution.run_sweep(sweep, os.path.join(sys.argv[2], "sweep"), **quiet)
    out["sweep"] = {}
    for r in ("a", "b", "c"):
        path = os.path.join(sys.argv[2], "sweep", "runs", r, "best.json")
        best = json.load(open(path))
        out["sweep"][r] = {"fitness": best["fitness"], "genes": best["genes"]}
    print("RESULT " + json.dumps(out))
    """
)


def _run_on(n_devices: int, tmp_path) -> dict:
    cache = jax.config.jax_compilation_cache_dir or ""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(n_devices), str(tmp_path), cache],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def _assert_close(a, b):
    assert a["fitness"] == pytest.approx(b["fitness"], rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(a["genes"], b["genes"], rtol=0, atol=1e-6)


@pytest.mark.slow
def test_one_and_four_devices_give_the_same_run(tmp_path):
    """Population 30 and k = 6 children pad to 32 and 8 on 4 devices; a sweep
    of 3 runs pads to 4.

    The sharded evaluation is bit-for-bit (the evaluated initial population:
    genes, fitness and Eq. 13's five terms), except the ZMP term, which may
    differ by one float32 ulp in a genome (measured: 1 of 30, 7.5e-9 of
    0.065; the fitness stays bit-equal, docs/scaling.md).
    The generations agree to the last bit or two: XLA:CPU compiles the SSGA's
    replicated ``child + scale * noise`` as a fused multiply-add in the
    1-device program and rounds it apart in the 4-partition one, so a few
    genes differ by one ulp (docs/scaling.md); the best fitness stays equal.
    """
    one = _run_on(1, tmp_path / "one")
    four = _run_on(4, tmp_path / "four")
    assert (one["devices"], four["devices"]) == (1, 4)
    assert (one["meshes"], four["meshes"]) == ([1, 1], [1, 4])
    a, b = one["initial"], four["initial"]
    assert a["genes"] == b["genes"] and a["fitness"] == b["fitness"]
    ta, tb = np.asarray(a["terms"], np.float32), np.asarray(b["terms"], np.float32)
    zmp = fitness.TERM_NAMES.index("zmp_outside")
    np.testing.assert_array_equal(np.delete(ta, zmp, 1), np.delete(tb, zmp, 1))
    np.testing.assert_array_max_ulp(ta[:, zmp], tb[:, zmp], maxulp=1)
    assert one["run"]["fitness"] == four["run"]["fitness"]
    _assert_close(one["run"], four["run"])
    for name in ("a", "b", "c"):
        _assert_close(one["sweep"][name], four["sweep"][name])


TINY_TOML = """
[evolution]
population = 30
generations = 6
children = 6
seed = 2
[run]
chunk = 3
checkpoint_every = 3
log_every = 3
figures = false
[fitness]
n_steps = 20
warmup_steps = 5
"""


def _cli_run(tmp_path, name: str, **env_vars) -> tuple[dict, str]:
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_TOML)
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS",)}
    env.pop(sharding.CPU_DEVICES_ENV, None)
    env.update(JAX_PLATFORMS="cpu", **env_vars)
    out = tmp_path / name
    cmd = [sys.executable, "-m", "cpgevo.cli", "evolve", "--config", str(toml)]
    proc = subprocess.run(
        [*cmd, "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "best.json").read_text()), proc.stdout + proc.stderr


@pytest.mark.slow
def test_the_command_line_uses_every_core_with_the_one_device_result(tmp_path):
    """`cpgevo evolve` with no flag asks XLA for one CPU device per core
    ($CPGEVO_CPU_DEVICES = 2 stands in for a 2-core machine here, so the test
    means the same on any machine) and splits the k = 6 children over them;
    the run is the 1-device run within docs/scaling.md's allowance."""
    two, log2 = _cli_run(tmp_path, "two", CPGEVO_CPU_DEVICES="2")
    one, log1 = _cli_run(tmp_path, "one", CPGEVO_CPU_DEVICES="1")
    assert "on 2 cpu devices" in log2 and "cpu devices" not in log1
    assert one["fitness"] == two["fitness"]
    _assert_close(one, two)


BALANCE = textwrap.dedent(
    """
    import json, os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=" + sys.argv[1]
    import jax
    jax.config.update("jax_compilation_cache_dir", sys.argv[3])
    from cpgevo.analysis import balance_run as m
    genes, _ = m.load_genes()
    tr = m.simulate(genes, 0.2, [0.01, 0.01, 0.0], seed=0, n_networks=2, devices=0)
    out = {k: tr[k].tolist() for k in ("qpos", "fell", "falls", "learning_rate")}
    print("RESULT " + json.dumps(out))
    """
)


@pytest.mark.slow
def test_balance_robots_on_one_and_four_devices():
    """3 robots (padded to 4) split over 4 devices walk as on 1: MJX's float32
    CG solver rounds a little differently in the partitioned program."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cache = jax.config.jax_compilation_cache_dir or ""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    res = {}
    for n in (1, 4):
        proc = subprocess.run(
            [sys.executable, "-c", BALANCE, str(n), root, cache],
            capture_output=True, text=True, env=env, timeout=600,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
        res[n] = json.loads(line[len("RESULT ") :])
    one, four = res[1], res[4]
    assert np.asarray(one["qpos"]).shape[0] == 3
    assert one["fell"] == four["fell"] and one["falls"] == four["falls"]
    assert one["learning_rate"] == four["learning_rate"]
    np.testing.assert_allclose(one["qpos"], four["qpos"], atol=1e-4)
