"""Several processes, one per host, under ``jax.distributed``: who does the
file work, and how the processes agree.

A cpgevo run's state is small (a population of genomes, their fitness, a PRNG
key) and replicated: every process computes the same state with the same
program, and only the batches (children, the initial population, the runs of a
sweep) are split over the devices of all processes. So one process, process 0
(the *primary*), does all of the run folder's file work: the lock, config.json,
metrics, status, checkpoints, best.json, figures. The other processes neither
read nor write the run folder; they receive what process 0 read (the resumed
config and checkpoint) through JAX collectives.

What must still be agreed, and how (every call here is collective: every
process calls it, in the same order):

- :func:`on_primary` runs a file step on process 0 and tells every process
  whether it worked; a user error there (a locked folder, a full disk) is
  raised on every process, so no process waits in a collective for one that
  has already given up.
- :func:`agree_signal`: a SIGINT / SIGTERM that reached any process stops every
  process at the same chunk end (Slurm signals every task; a Ctrl-C reaches
  one terminal).
- :func:`check_same`: the processes were started with the same config.
- :func:`broadcast_json` / :func:`broadcast_arrays`: process 0's data to all,
  bit for bit (an all-gather, not a sum, so -0.0 and NaN payloads survive).

With one process (the usual case) every function here is the plain local
operation and no collective is run.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from cpgevo import errors
from cpgevo.errors import ConfigError, CpgevoError


def count() -> int:
    """How many processes take part (1 without ``jax.distributed``)."""
    return jax.process_count()


def is_primary() -> bool:
    """Whether this process does the run folder's file work (process 0)."""
    return jax.process_index() == 0


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    timeout_s: int = 300,
) -> None:
    """Join a multi-process run: ``jax.distributed.initialize``, before any
    other JAX computation.

    With no arguments JAX detects the cluster (Slurm, Open MPI, Cloud TPU, or
    ``JAX_COORDINATOR_ADDRESS`` with the process count and id from the
    environment). CPU devices talk through gloo (JAX's CPU collectives); GPUs
    use NCCL as usual.

    Raises:
        ConfigError: the arguments are incomplete or the coordinator could not
            be reached within ``timeout_s``.
    """
    given = [x is not None for x in (num_processes, process_id)]
    if any(given) and not all(given):
        raise ConfigError("--num-processes and --process-id go together")
    if num_processes is not None:
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise ConfigError(
                f"process id {process_id} is not in [0, {num_processes - 1}] "
                f"(--num-processes {num_processes})"
            )
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=num_processes,
            process_id=process_id,
            initialization_timeout=timeout_s,
        )
    except (RuntimeError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else repr(err)
        raise ConfigError(
            f"could not join the distributed run (coordinator {coordinator}): {first}"
        ) from err


def _gather(x: np.ndarray) -> np.ndarray:
    """Every process's ``x`` (same shape and dtype everywhere), stacked."""
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(np.asarray(x)))


def broadcast_bytes(data: bytes | None) -> bytes:
    """Process 0's ``data`` on every process (the others pass anything)."""
    if count() == 1:
        return data
    size = int(_gather(np.int64(len(data) if is_primary() else 0))[0])
    buf = np.zeros(max(size, 1), np.uint8)
    if is_primary():
        buf[:size] = np.frombuffer(data, np.uint8)
    return _gather(buf)[0][:size].tobytes()


def broadcast_json(obj: Any) -> Any:
    """Process 0's JSON-serialisable ``obj`` on every process."""
    if count() == 1:
        return obj
    text = json.dumps(obj).encode() if is_primary() else None
    return json.loads(broadcast_bytes(text).decode())


def broadcast_arrays(
    tree: Mapping[str, np.ndarray] | None, spec: Mapping[str, list]
) -> dict[str, np.ndarray]:
    """Process 0's flat array dict on every process, bit for bit.

    ``spec`` maps each name to ``[shape, dtype str]`` (the checkpoint spec),
    so the other processes know the shapes without reading anything.
    """
    if count() == 1:
        return dict(tree)
    out = {}
    for name in sorted(spec):
        shape, dtype = spec[name]
        if is_primary():
            a = np.ascontiguousarray(tree[name], dtype=np.dtype(dtype))
        else:
            a = np.zeros(tuple(shape), np.dtype(dtype))
        # As raw bytes: a gather of unsigned integers copies every bit.
        raw = _gather(a.reshape(-1).view(np.uint8))[0]
        out[name] = raw.view(np.dtype(dtype)).reshape(tuple(shape)).copy()
    return out


def _remote_error(payload: dict) -> BaseException:
    cls = getattr(errors, payload.get("error", ""), None)
    message = f"{payload.get('message')} (reported by process 0)"
    if isinstance(cls, type) and issubclass(cls, CpgevoError):
        return cls(message)
    return RuntimeError(f"process 0 failed: {payload.get('message')}")


def on_primary(fn: Callable[..., Any], *args, **kwargs) -> Any:
    """``fn(*args, **kwargs)`` on process 0 only; every process learns whether
    it worked.

    Returns ``fn``'s result on process 0 and None on the others. If ``fn``
    raises on process 0, process 0 re-raises it and every other process raises
    the same :class:`CpgevoError` class with the same message (any other
    exception: a RuntimeError naming it), so all processes stop together.
    """
    if count() == 1:
        return fn(*args, **kwargs)
    result, failure, payload = None, None, None
    if is_primary():
        try:
            result = fn(*args, **kwargs)
            payload = {"ok": True}
        except BaseException as err:  # noqa: BLE001 - re-raised below
            failure = err
            payload = {"error": type(err).__name__, "message": str(err)}
    payload = broadcast_json(payload)
    if failure is not None:
        raise failure
    if "error" in payload:
        raise _remote_error(payload)
    return result


def agree_signal(signum: int | None) -> int | None:
    """The first process's (by index) pending signal number, or None if no
    process got one: every process then stops at the same chunk end."""
    if count() == 1:
        return signum
    got = _gather(np.int32(signum or 0)).reshape(-1)
    hit = np.nonzero(got)[0]
    return int(got[hit[0]]) if hit.size else None


def check_same(label: str, value: Any) -> None:
    """ConfigError on every process unless ``value`` (JSON-serialisable) is the
    same on all of them, e.g. the config each was started with."""
    if count() == 1:
        return
    text = json.dumps(value, sort_keys=True).encode()
    digest = np.frombuffer(hashlib.sha256(text).digest(), np.uint8)
    got = _gather(digest)
    differ = [p for p in range(got.shape[0]) if not np.array_equal(got[p], got[0])]
    if differ:
        raise ConfigError(
            f"the processes were started with different {label}: processes "
            f"{differ} differ from process 0; start every process with the same "
            "command"
        )
