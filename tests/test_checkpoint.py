"""Checkpoint save / verify / restore / prune and the run lock."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpgevo.errors import CheckpointError, RunLockedError
from cpgevo.evolve import checkpoint


def tree(value=1.0):
    return {
        "genes": np.full((4, 53), value, np.float32),
        "generation": np.array(int(value), np.int32),
        "key": np.arange(2, dtype=np.uint32),
    }


def test_round_trip_and_meta(tmp_path):
    d = tmp_path / "checkpoints"
    path = checkpoint.save(d, 10, tree(), meta={"note": "x"})
    assert path == d / "10" and (path / "meta.json").is_file()
    gen, out, meta, skipped = checkpoint.restore(d)
    assert gen == 10 and skipped == [] and meta["note"] == "x"
    for k, v in tree().items():
        np.testing.assert_array_equal(out[k], v)
        assert out[k].dtype == v.dtype


def test_prune_keeps_newest(tmp_path):
    d = tmp_path / "c"
    for g in (1, 2, 3, 4, 5):
        checkpoint.save(d, g, tree(g), keep=2)
    assert checkpoint.list_steps(d) == [4, 5]


def _corrupt_arrays(step_dir):
    # Flip bytes in every data file of the orbax state.
    for root, _, files in os.walk(step_dir / "state"):
        for name in files:
            p = os.path.join(root, name)
            if name.endswith(".json") or name.startswith("_") or "commit" in name:
                continue
            data = bytearray(open(p, "rb").read())
            if data:
                data[len(data) // 2] ^= 0xFF
                open(p, "wb").write(bytes(data))


@pytest.mark.parametrize("damage", ["meta", "truncate", "flip", "nostate"])
def test_corrupt_latest_falls_back_and_keeps_it(tmp_path, damage):
    d = tmp_path / "c"
    checkpoint.save(d, 1, tree(1))
    latest = checkpoint.save(d, 2, tree(2))
    if damage == "meta":
        (latest / "meta.json").write_text("{not json")
    elif damage == "truncate":
        for root, _, files in os.walk(latest / "state"):
            for name in files:
                open(os.path.join(root, name), "wb").close()
    elif damage == "flip":
        _corrupt_arrays(latest)
    else:
        import shutil

        shutil.rmtree(latest / "state")
    gen, out, _, skipped = checkpoint.restore(d)
    assert gen == 1 and [s for s, _ in skipped] == [2]
    np.testing.assert_array_equal(out["genes"], tree(1)["genes"])
    assert latest.exists(), "a corrupt checkpoint must not be deleted"


def test_bad_checkpoint_moved_aside_on_resave(tmp_path):
    d = tmp_path / "c"
    latest = checkpoint.save(d, 2, tree(2))
    (latest / "meta.json").unlink()
    checkpoint.save(d, 2, tree(2))
    assert checkpoint.restore(d)[0] == 2
    assert (d / "2.corrupt-0").is_dir()


def test_refuses_to_overwrite_good_checkpoint(tmp_path):
    d = tmp_path / "c"
    checkpoint.save(d, 2, tree(2))
    checkpoint.save(d, 2, tree(2))  # same contents: a no-op
    with pytest.raises(CheckpointError, match="refusing to overwrite"):
        checkpoint.save(d, 2, tree(3))


def test_partial_folders_are_ignored_and_cleaned(tmp_path):
    d = tmp_path / "c"
    checkpoint.save(d, 1, tree(1))
    (d / "2.partial-999").mkdir()
    assert checkpoint.list_steps(d) == [1]
    assert checkpoint.restore(d)[0] == 1
    assert checkpoint.clean_partials(d) == ["2.partial-999"]


def test_spec_mismatch_and_no_checkpoint(tmp_path):
    d = tmp_path / "c"
    with pytest.raises(CheckpointError, match="none found"):
        checkpoint.restore(d)
    checkpoint.save(d, 1, tree(1))
    spec = {"genes": [[8, 53], "<f4"], "generation": [[], "<i4"], "key": [[2], "<u4"]}
    with pytest.raises(CheckpointError, match="do not match"):
        checkpoint.restore(d, spec)


def test_layout_version_mismatch(tmp_path):
    d = tmp_path / "c"
    step = checkpoint.save(d, 1, tree(1))
    meta = json.loads((step / "meta.json").read_text())
    meta["layout_version"] = 999
    (step / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="layout version 999"):
        checkpoint.restore(d)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permissions")
def test_unwritable_folder(tmp_path):
    d = tmp_path / "c"
    checkpoint.save(d, 1, tree(1))
    d.chmod(0o500)
    try:
        with pytest.raises(CheckpointError, match="could not write checkpoint"):
            checkpoint.save(d, 2, tree(2))
    finally:
        d.chmod(0o700)
    assert checkpoint.restore(d)[0] == 1


def test_lock_excludes_second_writer(tmp_path):
    with checkpoint.RunLock(tmp_path):
        with pytest.raises(RunLockedError, match=f"pid {os.getpid()}"):
            checkpoint.RunLock(tmp_path).acquire()
    with checkpoint.RunLock(tmp_path):
        pass


def test_lock_of_killed_process_is_not_stuck(tmp_path):
    code = (
        "import sys, os, signal; from cpgevo.evolve.checkpoint import RunLock;"
        f"RunLock({str(tmp_path)!r}).acquire(); print('locked', flush=True);"
        "os.kill(os.getpid(), signal.SIGKILL)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert "locked" in proc.stdout and proc.returncode == -9
    with checkpoint.RunLock(tmp_path):
        pass


def test_full_disk_leaves_previous(tmp_path, monkeypatch):
    import errno

    d = tmp_path / "c"
    checkpoint.save(d, 1, tree(1))

    def full(path, tree):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint, "_orbax_save", full)
    with pytest.raises(CheckpointError, match="the disk is full"):
        checkpoint.save(d, 2, tree(2))
    assert checkpoint.list_steps(d) == [1] and not list(d.glob("*.partial-*"))
    assert checkpoint.restore(d)[0] == 1


def test_failed_write_removes_partial_despite_late_writers(tmp_path, monkeypatch):
    # After a failed write, tensorstore's threads may still put files in the
    # half-written folder, so the first removal can leave it behind (a CI run
    # once kept a "0.partial-<pid>"): removal is retried until it is gone.
    import errno

    d = tmp_path / "c"
    checkpoint.save(d, 1, tree(1))

    def full(path, tree):
        raise OSError(errno.ENOSPC, "No space left on device")

    real = checkpoint.shutil.rmtree
    calls = []

    def late_writer(path, ignore_errors=False):
        calls.append(path)
        real(path, ignore_errors=ignore_errors)
        if len(calls) < 3:  # a writer thread re-creates a file just after
            Path(path).mkdir(exist_ok=True)
            (Path(path) / "late").write_bytes(b"x")

    monkeypatch.setattr(checkpoint, "_orbax_save", full)
    monkeypatch.setattr(checkpoint.shutil, "rmtree", late_writer)
    with pytest.raises(CheckpointError, match="the disk is full"):
        checkpoint.save(d, 2, tree(2))
    assert len(calls) == 3
    assert not list(d.glob("*.partial-*"))
    assert checkpoint.restore(d)[0] == 1
