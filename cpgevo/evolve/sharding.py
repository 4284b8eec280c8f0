"""Scale-out on JAX's own sharding: a 1-D device mesh and batch helpers.

Everything that cpgevo evaluates in batches is independent along one leading
axis: genomes (the initial population, the ``k`` children of a generation),
runs of a sweep, robots of a balance experiment. This module puts that axis on
a 1-D :class:`jax.sharding.Mesh` named ``"batch"`` and leaves the rest to XLA's
SPMD partitioner: inside a ``jit``, :func:`sharded_batch` pads the axis to a
multiple of the device count, constrains it to ``NamedSharding(mesh,
P("batch"))``, runs the per-row function and returns the unpadded result,
replicated again (one all-gather per batch).

Pad and mask: a batch of ``B`` rows on ``D`` devices is padded to
``ceil(B / D) * D`` rows by repeating row ``B - 1`` (a real row, so the padding
computes nothing non-finite), and the padded rows are dropped (masked) before
anything else sees them. Rows are computed independently, so the real rows'
results are those of the unpadded batch; on 1 device nothing is padded or
constrained and the computation is the one without this module.

A single row (``k = 1``, the paper's SSGA) cannot be split: :func:`sharded_batch`
leaves a batch of one unsharded, and the driver runs a ``k = 1`` run on one
device (see docs/scaling.md).

Devices: ``resolve_devices(n)`` takes the first ``n`` of ``jax.devices()``
(0 or None: all). Under ``jax.distributed.initialize`` (several processes, one
per host) ``jax.devices()`` lists every process's devices, so the mesh spans
the hosts and each process feeds the same replicated inputs; ``n`` must then be
a multiple of the process count and takes ``n / P`` devices of each process
(every process runs every program, so each must own part of the mesh). Work
that cannot be split runs on :func:`local_mesh`, one copy per process. Work
walked by host callbacks (a 3-D run in MuJoCo C) runs on :func:`process_mesh`,
one device per process, split by :func:`local_batch` so that each process's
callbacks walk its own rows.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from cpgevo.errors import ConfigError

AXIS = "batch"

CPU_DEVICES_ENV = "CPGEVO_CPU_DEVICES"
FORCE_FLAG = "xla_force_host_platform_device_count"
MAX_CPU_DEVICES = 1024  # each device has its own XLA runtime state


def available_cores() -> int:
    """The cores this process may use: its CPU affinity (``taskset``, a
    cpuset), capped by a cgroup v2 CPU quota (a container's ``--cpus``)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        cores = os.cpu_count() or 1
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            cores = min(cores, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return max(1, cores)


def cpu_device_count() -> int | None:
    """How many CPU devices :func:`use_every_core` asks XLA for: None where
    the user chose (``XLA_FLAGS`` with ``--xla_force_host_platform_device_count``),
    else ``$CPGEVO_CPU_DEVICES`` if set, else :func:`available_cores`.
    ConfigError for a ``$CPGEVO_CPU_DEVICES`` that is not an integer >= 1."""
    if FORCE_FLAG in os.environ.get("XLA_FLAGS", ""):
        return None
    value = os.environ.get(CPU_DEVICES_ENV, "").strip()
    if not value:
        return available_cores()
    try:
        n = int(value)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_CPU_DEVICES:
        raise ConfigError(
            f"${CPU_DEVICES_ENV} must be an integer in [1, {MAX_CPU_DEVICES}], "
            f"got {value!r}"
        )
    return n


def use_every_core() -> int | None:
    """One XLA CPU device per core (``jax_num_cpu_devices``), so that a run's
    batches (``run.devices = 0``, every device) are split over every core with
    no flag. Call before JAX's first computation, as the command line does for
    ``evolve``, ``resume`` and ``sweep``; once JAX's backends exist it changes
    nothing. Returns the count asked for, or None when nothing was set."""
    n = cpu_device_count()
    if n is None:
        return None
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # JAX's backends exist: it keeps its devices
        return None
    return n


def resolve_devices(n: int | None = None) -> list:
    """The first ``n`` devices (0 or None: all); ConfigError outside 1..all."""
    devices = jax.devices()
    if n is None or n == 0:
        return list(devices)
    if isinstance(n, bool) or not isinstance(n, int | np.integer):
        raise ConfigError(f"devices must be an integer, got {n!r}")
    if not 1 <= n <= len(devices):
        raise ConfigError(
            f"devices must be in [1, {len(devices)}] (the devices JAX sees: "
            f"{devices[0].platform} x {len(devices)}) or 0 for all, got {n}"
        )
    procs = jax.process_count()
    if procs == 1:
        return list(devices[:n])
    # Every process runs every program, so each must own part of the mesh:
    # the first n / P devices of each process.
    if n % procs:
        raise ConfigError(
            f"with {procs} processes, devices must be 0 (all) or a multiple of "
            f"{procs} (the same number on each process), got {n}"
        )
    return [
        d
        for p in range(procs)
        for d in [x for x in devices if x.process_index == p][: n // procs]
    ]


def make_mesh(n: int | None = None) -> Mesh:
    """A 1-D mesh named ``"batch"`` over the first ``n`` devices (0/None: all).

    The axis is ``AxisType.Auto``: shardings are hints that the SPMD
    partitioner propagates, so pure per-row code needs no change.
    """
    return _mesh(resolve_devices(n))


def _mesh(devices: list) -> Mesh:
    return jax.make_mesh(
        (len(devices),),
        (AXIS,),
        axis_types=(jax.sharding.AxisType.Auto,),
        devices=devices,
    )


def local_mesh() -> Mesh:
    """A 1-device mesh on this process's first device: for work that cannot be
    split (a k = 1 run). With several processes each runs its own copy."""
    return _mesh(jax.local_devices()[:1])


def process_mesh() -> Mesh:
    """A mesh of each process's first device (one device per process): for
    work walked by host callbacks (:func:`local_batch`), where a process's
    own threads, not its devices, use its cores."""
    procs = range(jax.process_count())
    return _mesh([[d for d in jax.devices() if d.process_index == p][0] for p in procs])


def batch_sharding(mesh: Mesh, ndim: int = 1) -> NamedSharding:
    """Leading axis split over the mesh, the other ``ndim - 1`` replicated."""
    return NamedSharding(mesh, PartitionSpec(AXIS, *([None] * (ndim - 1))))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(mesh, PartitionSpec())


def padded_size(n: int, n_devices: int) -> int:
    """``n`` rounded up to a multiple of ``n_devices``."""
    return -(-n // n_devices) * n_devices


def pad(tree: Any, n_devices: int) -> tuple[Any, jax.Array]:
    """Pad every leaf's leading axis (the same length B) to a multiple of
    ``n_devices`` by repeating row B - 1.

    Works on typed PRNG key arrays too (a gather, not a concatenate).

    Returns:
        ``(padded, mask)``: the padded pytree and ``mask`` bool[B_padded],
        true on the B real rows.
    """
    leaves = jax.tree.leaves(tree)
    if not leaves:
        raise ConfigError("pad: an empty pytree has no batch axis")
    n = leaves[0].shape[0]
    if any(x.shape[:1] != (n,) for x in leaves):
        raise ConfigError("pad: every leaf needs the same leading (batch) axis")
    if n == 0:
        raise ConfigError("pad: the batch is empty")
    size = padded_size(n, n_devices)
    mask = jnp.arange(size) < n
    if size == n:
        return tree, mask
    index = jnp.minimum(jnp.arange(size), n - 1)
    return jax.tree.map(lambda x: x[index], tree), mask


def unpad(tree: Any, n: int) -> Any:
    """The first ``n`` rows of every leaf (drops the padding of :func:`pad`)."""
    return jax.tree.map(lambda x: x[:n], tree)


def _constrain(tree: Any, sharding_of: Callable[[Any], NamedSharding]) -> Any:
    return jax.tree.map(
        lambda x: jax.lax.with_sharding_constraint(x, sharding_of(x)), tree
    )


def sharded_batch(
    fn: Callable[..., Any], mesh: Mesh, batch_args: Sequence[int] = (0,)
) -> Callable[..., Any]:
    """``fn`` with the leading axis of its ``batch_args`` split over ``mesh``.

    For use inside ``jit`` (or as the jitted function's body). ``fn`` must
    compute each row independently (a vmapped per-row function) and return a
    pytree whose leaves all lead with the batch axis. The wrapper pads the
    batch arguments (:func:`pad`), constrains them to ``P("batch")``, calls
    ``fn``, drops the padded rows and constrains the result to replicated.
    The other arguments are passed through (replicated). On a 1-device mesh,
    or for a batch of one row, ``fn`` is returned unchanged in effect.

    Args:
        fn: ``fn(*args) -> pytree`` with batch leaves ``[B, ...]``.
        mesh: a 1-D mesh from :func:`make_mesh`.
        batch_args: positions of the arguments that carry the batch axis.
    """
    n_dev = mesh.devices.size

    def wrapped(*args):
        n = _rows(args, batch_args)
        if n_dev == 1 or n == 1:
            return fn(*args)
        # Replicated first, so the split does not propagate back into what
        # produced the batch (the SSGA's ask stays whole, with no collectives).
        batch = _constrain(
            tuple(args[i] for i in batch_args), lambda x: replicated(mesh)
        )
        batch, _ = pad(batch, n_dev)
        batch = _constrain(batch, lambda x: batch_sharding(mesh, x.ndim))
        out = unpad(fn(*_with_batch(args, batch_args, batch)), n)
        return _constrain(out, lambda x: replicated(mesh))

    return wrapped


def _rows(args, batch_args) -> int:
    """The batch length: the leading axis of the first batch argument's leaf."""
    return jax.tree.leaves([args[i] for i in batch_args])[0].shape[0]


def _with_batch(args, batch_args, batch) -> list:
    """``args`` with the ``batch_args`` positions replaced by ``batch``."""
    args = list(args)
    for i, b in zip(batch_args, batch, strict=True):
        args[i] = b
    return args


def local_batch(
    fn: Callable[..., Any], mesh: Mesh, batch_args: Sequence[int] = (0,)
) -> Callable[..., Any]:
    """:func:`sharded_batch` for a ``fn`` with host callbacks (MuJoCo C) on
    several processes: each device runs ``fn`` on its own block of rows
    (``jax.shard_map``), so its host callbacks run in its own process on its
    rows alone. Under ``sharded_batch`` XLA places a callback on one device
    with every row gathered there, which several processes cannot do.

    Use it on a mesh of one device per process (:func:`process_mesh`): two
    devices of one process calling back at once can hang XLA:CPU (seen here
    on 2 cores: each callback runs on one of the runtime's worker threads and
    waits for a copy of its inputs that needs a free one; so a 3-D run in
    MuJoCo C uses one device per process).

    The same contract as :func:`sharded_batch`: rows independent, every
    output leaf leads with the batch axis, the batch padded to a multiple of
    the devices (row B - 1 repeated) and unpadded, the other arguments and
    the result replicated. On a 1-device mesh or for one row ``fn`` itself.
    """
    n_dev = mesh.devices.size

    def wrapped(*args):
        n = _rows(args, batch_args)
        if n_dev == 1 or n == 1:
            return fn(*args)
        batch, _ = pad(tuple(args[i] for i in batch_args), n_dev)
        args = _with_batch(args, batch_args, batch)
        specs = tuple(
            PartitionSpec(AXIS) if i in batch_args else PartitionSpec()
            for i in range(len(args))
        )
        blocks = jax.shard_map(
            fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(AXIS),
            check_vma=False,
        )(*args)  # fmt: skip
        return _constrain(unpad(blocks, n), lambda x: replicated(mesh))

    return wrapped


def put_replicated(tree: Any, mesh: Mesh) -> Any:
    """``tree`` committed to every device of ``mesh`` (host arrays welcome).

    With several processes the leaves go through host memory: JAX places a
    host array on devices of other processes (checking it is the same on every
    process), not an array already committed to a local device.
    """
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if jnp.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
            data = np.asarray(jax.random.key_data(x))
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(jax.device_put(data, sharding), impl=impl)
        return jax.device_put(np.asarray(x), sharding)

    return jax.tree.map(put, tree)


def put_on(tree: Any, mesh: Mesh) -> Any:
    """``tree`` committed where a jitted function over ``mesh`` expects it:
    replicated over the mesh (one device or several).

    Also on a 1-device mesh as a ``NamedSharding`` of that mesh, not the bare
    device: a function jitted with ``out_shardings`` over the mesh returns
    arrays whose type names the mesh, and a state put on the bare device has
    another type, so the first call with the returned state compiled the
    whole chunk again (``test_chunk_compiles_once``)."""
    if mesh.devices.size == 1:
        return jax.device_put(tree, replicated(mesh))
    return put_replicated(tree, mesh)


def to_host(x: jax.Array) -> np.ndarray:
    """A numpy copy of a replicated or fully addressable array (multi-host
    replicated arrays are read from this process's first shard)."""
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    if x.sharding.is_fully_replicated:
        return np.asarray(x.addressable_data(0))
    raise ConfigError("to_host: a sharded multi-host array; gather it first")


def evaluate_sharded(
    evaluate: Callable[[jax.Array], Any], genes: jax.Array, n_devices: int | None = None
) -> Any:
    """Evaluate ``genes[B, ...]`` with the batch axis split over ``n_devices``
    (0/None: all) and return the unpadded result on the host's view.

    ``evaluate(genes) -> pytree of [B, ...]`` is any per-row batch function
    (e.g. ``lambda g: fitness.evaluate(g, params, config, osc)``). The jitted
    wrapper is cached per ``(evaluate, mesh)``: pass the same function object
    to reuse the compiled program. Used by the benchmarks.
    """
    mesh = make_mesh(n_devices)
    return _jit_sharded(evaluate, mesh)(put_on(genes, mesh))


_JITTED: dict = {}


def _jit_sharded(evaluate, mesh):
    key = (evaluate, mesh)
    if key not in _JITTED:
        _JITTED[key] = jax.jit(sharded_batch(evaluate, mesh))
    return _JITTED[key]
