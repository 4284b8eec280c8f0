"""Checkpoints of a run's state: orbax step folders, verified, never half-written.

This is the only module that knows orbax. Layout under a run's ``checkpoints/``::

    checkpoints/
        <generation>/              a complete checkpoint
            state/                 the state's arrays (orbax StandardSave)
            meta.json              layout version, generation, shapes, SHA-256
        <generation>.partial-<pid>/  a checkpoint being written (never read)
        <generation>.corrupt-<n>/    a bad checkpoint moved aside (never deleted)

Promises (issue #7):

- A step folder appears only complete: it is written under a ``.partial-<pid>``
  name (orbax itself writes ``state/`` through its own temporary folder and
  ``commit_success.txt``), ``meta.json`` is fsynced last, and one
  ``os.rename`` publishes it. A SIGKILL at any point leaves either the previous
  checkpoints or the new one, plus at most a partial folder that is ignored.
- ``restore`` verifies every candidate (meta present, layout version, shapes and
  dtypes, checksum of the restored arrays) from the newest down, reports each
  one it skips, and uses the newest good one. Nothing is deleted on the way.
- Old checkpoints are pruned only after a newer one is published; a good
  checkpoint is never overwritten (saving a generation that already has a good
  checkpoint with other contents is refused; a bad one is moved aside).
- A full disk or an unwritable folder raises :class:`CheckpointError` naming the
  folder; the checkpoints already there stay usable.

The state is a flat ``dict[str, numpy array]`` (keys converted with
``jax.random.key_data`` by the caller). :class:`RunLock` keeps a second process
from writing the same run folder; it uses ``fcntl.flock``, which the kernel
releases when the holder dies, so a killed run leaves no stuck lock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from cpgevo.errors import CheckpointError, RunLockedError

# Bump when the saved state's set of arrays or their meaning changes.
LAYOUT_VERSION = 1
META_FILE = "meta.json"
STATE_DIR = "state"
PARTIAL = ".partial-"
CORRUPT = ".corrupt-"


def checksum(tree: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over names, dtypes, shapes and bytes of a flat array dict."""
    h = hashlib.sha256()
    for name in sorted(tree):
        a = np.ascontiguousarray(np.asarray(tree[name]))
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _spec(tree: Mapping[str, np.ndarray]) -> dict[str, list]:
    return {
        k: [list(np.shape(v)), np.asarray(v).dtype.str] for k, v in sorted(tree.items())
    }


def list_steps(directory: str | os.PathLike) -> list[int]:
    """Generations of the published step folders, oldest first (unverified)."""
    d = Path(directory)
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_json(path: Path, data: dict) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())


def _move_aside(step_dir: Path) -> Path:
    n = 0
    while (target := step_dir.with_name(f"{step_dir.name}{CORRUPT}{n}")).exists():
        n += 1
    os.rename(step_dir, target)
    return target


@contextlib.contextmanager
def _quiet_orbax():
    """orbax logs a failed write's traceback from its threads; the error we
    raise says it in one line (``--debug`` shows the chain)."""
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _drop_closed_loop_noise() -> None:
    """When a save fails, orbax's writes still in flight finish on threads
    whose event loop is gone, and each reports an unraisable "Event loop is
    closed" traceback (even after our one-line error). Drop those only."""
    previous = sys.unraisablehook
    if getattr(previous, "_cpgevo", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and "Event loop is closed" in str(exc):
            return
        previous(unraisable)

    hook._cpgevo = True
    sys.unraisablehook = hook


def _is_io_report(text: str) -> bool:
    return "os_error_code" in text


def _drop_late_io_reports() -> None:
    """After a failed save, orbax's other writes of the same checkpoint can
    fail later on their own threads or asyncio tasks and print their own
    traceback of the same I/O error (seen once in CI, after our one-line
    error). The error is already reported: drop those reports, only those."""
    if getattr(threading.excepthook, "_cpgevo", False):
        return

    class _Filter(logging.Filter):
        def filter(self, record):
            text = record.getMessage() + str(record.exc_info and record.exc_info[1])
            return not _is_io_report(text)

    logging.getLogger("asyncio").addFilter(_Filter())
    previous = threading.excepthook

    def hook(args):
        if not _is_io_report(str(args.exc_value)):
            previous(args)

    hook._cpgevo = True
    threading.excepthook = hook


def _checkpointer():
    """An orbax Checkpointer for host arrays, run by the calling process alone.

    Under ``jax.distributed`` only process 0 writes (``cpgevo.evolve.multihost``); by
    default orbax would wait in barriers for every process, so the calling
    process is made orbax's only active process and its primary host.
    """
    import jax
    import orbax.checkpoint as ocp

    me = jax.process_index()
    if jax.process_count() == 1:
        mp = ocp.options.MultiprocessingOptions()
    else:
        mp = ocp.options.MultiprocessingOptions(
            primary_host=me,
            active_processes={me},
            barrier_sync_key_prefix=f"cpgevo-p{me}",
        )
    return ocp.Checkpointer(
        ocp.StandardCheckpointHandler(multiprocessing_options=mp),
        multiprocessing_options=mp,
    )


def _orbax_save(path: Path, tree: Mapping[str, np.ndarray]) -> None:
    import orbax.checkpoint as ocp

    _drop_closed_loop_noise()
    ckptr = _checkpointer()
    try:
        with _quiet_orbax():
            ckptr.save(path, args=ocp.args.StandardSave(dict(tree)))
    except (ValueError, RuntimeError) as err:
        # tensorstore reports a full disk as ValueError("... [os_error_code='28']").
        code = re.search(r"os_error_code='?(\d+)", str(err))
        if code is None:
            raise
        _drop_late_io_reports()
        raise OSError(int(code[1]), os.strerror(int(code[1]))) from err
    finally:
        ckptr.close()


def _orbax_restore(path: Path, spec: Mapping[str, list]) -> dict[str, np.ndarray]:
    import jax
    import orbax.checkpoint as ocp

    like = {
        k: jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype))
        for k, (shape, dtype) in spec.items()
    }
    ckptr = _checkpointer()
    try:
        with _quiet_orbax():
            out = ckptr.restore(path, args=ocp.args.StandardRestore(like))
    finally:
        ckptr.close()
    return {k: np.asarray(v) for k, v in out.items()}


def save(
    directory: str | os.PathLike,
    generation: int,
    tree: Mapping[str, np.ndarray],
    meta: Mapping | None = None,
    keep: int = 3,
) -> Path:
    """Publish a checkpoint of ``tree`` at ``checkpoints/<generation>/``.

    Args:
        directory: the ``checkpoints`` folder (created if missing).
        generation: step number, the folder's name.
        tree: flat dict of host arrays.
        meta: extra JSON-serialisable fields stored in ``meta.json``.
        keep: how many of the newest good checkpoints to keep (>= 1); older
            ones are removed only after this one is published.

    Returns:
        The published step folder.

    Raises:
        CheckpointError: the folder is unwritable or the disk is full (the
            existing checkpoints are left as they were), or a good checkpoint of
            this generation with other contents exists.
    """
    # orbax refuses relative paths ("cpgevo evolve --out runs/x" is one).
    d = Path(directory).absolute()
    tree = {k: np.asarray(v) for k, v in tree.items()}
    digest = checksum(tree)
    final = d / str(int(generation))
    partial = d / f"{int(generation)}{PARTIAL}{os.getpid()}"
    try:
        d.mkdir(parents=True, exist_ok=True)
        if final.exists():
            # A full check: a folder whose meta.json is fine but whose arrays
            # are damaged must be moved aside and rewritten, not kept.
            ok = _restorable(d, int(generation))
            if ok and _read_meta(final).get("checksum") == digest:
                return final  # the same state was already published
            if ok:
                raise CheckpointError(
                    f"{final} already holds a different good checkpoint; "
                    "refusing to overwrite it"
                )
            _move_aside(final)
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir()
        _orbax_save(partial / STATE_DIR, tree)
        body = dict(meta or {})
        body.update(
            layout_version=LAYOUT_VERSION,
            generation=int(generation),
            checksum=digest,
            arrays=_spec(tree),
        )
        _write_json(partial / META_FILE, body)
        _fsync_dir(partial)
        _test_pause(generation)
        os.rename(partial, final)
        _fsync_dir(d)
    except OSError as err:
        _remove_partial(partial)
        reason = "the disk is full" if err.errno == errno.ENOSPC else str(err)
        raise CheckpointError(
            f"could not write checkpoint {final}: {reason}; "
            "earlier checkpoints are untouched"
        ) from err
    except BaseException:
        _remove_partial(partial)  # never leave a half write
        raise
    prune(d, keep)
    return final


def _remove_partial(partial: Path, tries: int = 50) -> None:
    """Removes a half-written checkpoint folder, best effort.

    After a failed write, tensorstore's threads can still create or close files
    in the folder for a moment, so one ``rmtree`` can leave it behind (a CI run
    once did). Retries for up to about a second, then gives up quietly: the
    caller is raising the write's own error, and ``restore`` skips partials.
    """
    for _ in range(tries):
        shutil.rmtree(partial, ignore_errors=True)
        if not partial.exists():
            return
        time.sleep(0.02)


def _restorable(directory: Path, generation: int) -> bool:
    try:
        restore(directory, step=generation)
    except CheckpointError:
        return False
    return True


def _test_pause(generation: int) -> None:
    """Fault-injection hook: with ``CPGEVO_TEST_CHECKPOINT_PAUSE=<seconds>`` (or
    ``<seconds>@<generation>`` for one checkpoint only) in the environment,
    announce on stderr and sleep with the checkpoint written but not yet
    published, so a test can SIGKILL the writer right there."""
    pause = os.environ.get("CPGEVO_TEST_CHECKPOINT_PAUSE")
    if not pause:
        return
    seconds, _, at = pause.partition("@")
    if at and int(at) != int(generation):
        return
    import sys
    import time

    print(f"cpgevo-test: checkpoint {generation} paused", file=sys.stderr, flush=True)
    time.sleep(float(seconds))


def prune(directory: str | os.PathLike, keep: int) -> list[int]:
    """Remove all but the ``keep`` newest good checkpoints; returns the removed.

    Unverifiable step folders are never removed here, and a good one is removed
    only when ``keep`` newer good ones exist.
    """
    d = Path(directory)
    good = [s for s in list_steps(d) if verify(d / str(s))[0]]
    removed = good[: max(len(good) - max(keep, 1), 0)]
    for step in removed:
        shutil.rmtree(d / str(step), ignore_errors=True)
    return removed


def clean_partials(directory: str | os.PathLike) -> list[str]:
    """Remove folders of interrupted writes (call while holding the run lock)."""
    d = Path(directory)
    if not d.is_dir():
        return []
    gone = [p.name for p in d.iterdir() if PARTIAL in p.name]
    for name in gone:
        shutil.rmtree(d / name, ignore_errors=True)
    return gone


def _read_meta(step_dir: Path) -> dict:
    return json.loads((step_dir / META_FILE).read_text())


def verify(
    step_dir: str | os.PathLike, spec: Mapping | None = None
) -> tuple[bool, str]:
    """Cheap check of a step folder: meta.json readable, layout version and
    (optionally) array shapes as expected, orbax's commit marker present.

    Returns ``(ok, reason)``.
    """
    p = Path(step_dir)
    try:
        meta = _read_meta(p)
    except FileNotFoundError:
        return False, "meta.json is missing"
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        return False, f"meta.json is unreadable ({err})"
    if not isinstance(meta, dict) or meta.get("layout_version") != LAYOUT_VERSION:
        version = meta.get("layout_version") if isinstance(meta, dict) else None
        return False, (
            f"state layout version {version}, this cpgevo reads {LAYOUT_VERSION}"
        )
    if not (p / STATE_DIR).is_dir():
        return False, "state/ is missing"
    if spec is not None and meta.get("arrays") != {k: list(v) for k, v in spec.items()}:
        return False, (
            f"array shapes {meta.get('arrays')} do not match the run's {dict(spec)}"
        )
    return True, ""


def restore(
    directory: str | os.PathLike,
    spec: Mapping[str, list] | None = None,
    step: int | None = None,
) -> tuple[int, dict[str, np.ndarray], dict, list[tuple[int, str]]]:
    """The newest checkpoint that verifies, with every one skipped on the way.

    Args:
        directory: the ``checkpoints`` folder.
        spec: expected ``{name: [shape, dtype.str]}``; None accepts the saved one.
        step: restore exactly this generation (no fallback).

    Returns:
        ``(generation, tree, meta, skipped)``, ``skipped`` a list of
        ``(generation, reason)`` for newer checkpoints that failed verification.

    Raises:
        CheckpointError: no checkpoint verifies.
    """
    d = Path(directory).absolute()
    steps = list_steps(d)
    if step is not None:
        steps = [s for s in steps if s == step]
    skipped: list[tuple[int, str]] = []
    for s in reversed(steps):
        step_dir = d / str(s)
        ok, reason = verify(step_dir, spec)
        if ok:
            meta = _read_meta(step_dir)
            try:
                tree = _orbax_restore(step_dir / STATE_DIR, meta["arrays"])
            except Exception as err:  # orbax raises many kinds on bad files
                ok, reason = False, f"arrays unreadable ({type(err).__name__}: {err})"
            else:
                if checksum(tree) != meta.get("checksum"):
                    ok, reason = False, "checksum mismatch"
                elif int(meta.get("generation", -1)) != s:
                    ok, reason = False, "generation in meta.json differs from folder"
        if ok:
            return s, tree, meta, skipped
        skipped.append((s, reason))
    detail = "; ".join(f"{s}: {r}" for s, r in skipped) or "none found"
    raise CheckpointError(f"no usable checkpoint in {d} ({detail})")


class RunLock:
    """An exclusive lock on a run folder (``<run>/.lock`` with ``fcntl.flock``).

    Use as a context manager. The lock file holds the owner's PID for the
    message; the kernel drops the lock when the owner exits or is killed.
    """

    def __init__(self, run_dir: str | os.PathLike):
        self.path = Path(run_dir) / ".lock"
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise CheckpointError(
                f"cannot create lock file {self.path}: {err}"
            ) from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                owner = os.read(fd, 64).decode().strip() or "unknown"
            finally:
                os.close(fd)
            raise RunLockedError(
                f"{self.path.parent} is being written by another process "
                f"(pid {owner}); wait for it to finish or stop it first"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
