"""A 3-D run (MuJoCo C) on several processes: generations/s against one.

The same short quick3d run (16 children x 8 starts per generation, 4 s walks,
SSGA) is started as `cpgevo evolve` in each layout below, each in fresh
processes, and its steady rate is read from the run's status.json
(``generations_per_s``: the generations after the first chunk, so compiling
and the initial population are left out):

- one process (the baseline; one device, MuJoCo C on every core it may use);
- two processes under ``jax.distributed`` (gloo on localhost), one device
  each: each walks its half of the children in its own MuJoCo C;
- both again pinned with ``taskset`` to one core per process: two one-core
  "hosts" against one, the closest this machine comes to adding a host.

The two-process run's best fitness is reported beside the one-process run's
(docs/scaling.md: equal within float32 rounding on a short run).

    python -m benchmarks.processes3d             # about 3-5 minutes on 2 cores
    python -m benchmarks.processes3d --json      # the RESULT line only
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CONFIG = """\
preset = "quick3d"
[evolution]
generations = {generations}
seed = 0
[run]
chunk = 5
checkpoint_every = 5
log_every = 1
figures = false
[physics]
seconds = 4.0
starts = 8
impl = "c"
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    return env


def _cmd(toml: Path, out: Path, cores: str | None, dist=None) -> list[str]:
    cmd = [sys.executable, "-m", "cpgevo.cli", "evolve", "--config", str(toml),
           "--no-progress", "--out", str(out)]  # fmt: skip
    if dist is not None:
        port, i = dist
        cmd += ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                "--process-id", str(i)]  # fmt: skip
    if cores is not None:
        cmd = ["taskset", "-c", cores, *cmd]
    return cmd


def _result(out: Path, wall: float) -> dict:
    status = json.loads((out / "status.json").read_text())
    best = json.loads((out / "best.json").read_text())
    return {"rate": status["generations_per_s"], "wall_s": wall,
            "fitness": best["fitness"], "genes": best["genes"]}  # fmt: skip


def measure(layout: str, toml: Path, root: Path) -> dict:
    """One layout's run: ``{"rate", "wall_s", "fitness", "genes"}``."""
    out = root / layout
    t = time.perf_counter()
    pinned = layout.endswith("pinned")
    if layout.startswith("2 processes"):
        port = _free_port()
        procs = [
            subprocess.Popen(
                _cmd(toml, out if i == 0 else root / f"{layout}-p1",
                     str(i) if pinned else None, (port, i)),
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                env=_env(), cwd=ROOT,
            )  # fmt: skip
            for i in range(2)
        ]
        errs = [p.communicate(timeout=900)[1] for p in procs]
        for p, err in zip(procs, errs, strict=True):
            if p.returncode != 0:
                raise RuntimeError(f"{layout}: exit {p.returncode}: {err[-500:]}")
    else:
        proc = subprocess.run(
            _cmd(toml, out, "0" if pinned else None), capture_output=True,
            text=True, env=_env(), cwd=ROOT, timeout=900,
        )  # fmt: skip
        if proc.returncode != 0:
            tail = proc.stderr[-500:]
            raise RuntimeError(f"{layout}: exit {proc.returncode}: {tail}")
    return _result(out, time.perf_counter() - t)


LAYOUTS = ("1 process", "2 processes", "1 process, pinned", "2 processes, pinned")


def run(generations: int = 15) -> dict:
    root = Path(tempfile.mkdtemp(prefix="cpgevo-processes3d-"))
    try:
        toml = root / "run.toml"
        toml.write_text(CONFIG.format(generations=generations))
        rows = {name: measure(name, toml, root) for name in LAYOUTS}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    for r in rows.values():
        del r["genes"]
    return {"generations": generations, "rows": rows, "load": os.getloadavg()[0]}


def markdown(result: dict) -> str:
    rows = result["rows"]
    base = rows["1 process"]["rate"]
    base1 = rows["1 process, pinned"]["rate"]
    lines = [
        f"A quick3d run shortened to {result['generations']} generations (16 "
        "children x 8 starts of 4 s per generation, SSGA, MuJoCo C); "
        "generations/s after the first chunk (status.json), each layout in "
        "fresh processes. Pinned: `taskset`, one core per process.",
        "",
        "| layout | generations/s | vs baseline | baseline | best fitness | wall s |",
        "| --- | ---: | ---: | --- | ---: | ---: |",
    ]
    for name, r in rows.items():
        pinned = name.endswith("pinned")
        ref, ref_name = (base1, LAYOUTS[2]) if pinned else (base, LAYOUTS[0])
        lines.append(
            f"| {name} | {r['rate']:.3f} | {r['rate'] / ref:.2f}x | {ref_name} "
            f"| {r['fitness']:.6f} | {r['wall_s']:.0f} |"
        )
    lines += ["", f"Load average (1 min) after: {result['load']:.2f}."]
    return "\n".join(lines)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--generations", type=int, default=15)
    p.add_argument("--json", action="store_true", help="print the RESULT line only")
    args = p.parse_args(argv)
    r = run(args.generations)
    if not args.json:
        print(markdown(r))
    print("RESULT " + json.dumps({"result": r, "markdown": markdown(r)}))


if __name__ == "__main__":
    main()
