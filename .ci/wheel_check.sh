#!/usr/bin/env bash
# CI: cpgevo as a user gets it. Build a wheel of the checkout, install it with
# its dependencies into a fresh virtualenv outside the checkout, and from a
# folder that holds no source run walk, a tiny evolve, its resume and balance
# (the robot model must come from the package data, not from the checkout).
# Every command must exit 0. Uses pip's cache and the CPGEVO_JAX_CACHE compile
# cache, so a second run costs mostly the install.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
PYTHON=${PYTHON:-python3}
export MUJOCO_GL=${MUJOCO_GL:-osmesa}
export CPGEVO_JAX_CACHE=${CPGEVO_JAX_CACHE:-$HOME/.cache/cpgevo/jax-ci}
TMP=$(mktemp -d "${TMPDIR:-/tmp}/cpgevo-wheel.XXXXXX")
trap 'rm -rf "$TMP"' EXIT
start=$SECONDS

"$PYTHON" -m venv "$TMP/venv"
VPY="$TMP/venv/bin/python"
"$VPY" -m pip install -q --upgrade pip
# Built from a copy of what the wheel is made of, so that setuptools' build/
# folder (whose stale files it would pack) stays out of the checkout.
mkdir "$TMP/source"
cp -R "$ROOT/pyproject.toml" "$ROOT/README.md" "$ROOT/cpgevo" "$TMP/source/"
"$VPY" -m pip wheel -q --no-deps -w "$TMP/dist" "$TMP/source"
"$VPY" -m pip install -q "$TMP"/dist/cpgevo-*.whl
echo "wheel check: built and installed $(basename "$TMP"/dist/cpgevo-*.whl)" \
  "in $((SECONDS - start)) s"

cd "$TMP"  # no checkout here: only the installed package
"$VPY" - "$ROOT" <<'EOF'
import sys
from pathlib import Path

import cpgevo
from cpgevo.model import robot

root = Path(sys.argv[1]).resolve()
for path in (Path(cpgevo.__file__), robot.DEFAULT_PATH):
    if path.resolve().is_relative_to(root):
        sys.exit(f"wheel check: {path} comes from the checkout, not the wheel")
print(f"wheel check: robot model {robot.DEFAULT_PATH}")
EOF

CPGEVO="$TMP/venv/bin/cpgevo"
cat >tiny.toml <<'EOF'
preset = "quick"
[evolution]
population = 10
generations = 10
[run]
chunk = 5
checkpoint_every = 10
log_every = 5
EOF
cat >tiny3d.toml <<'EOF'
preset = "quick3d"
[evolution]
population = 4
generations = 2
children = 2
[run]
chunk = 1
checkpoint_every = 1
[physics]
seconds = 1.5
starts = 2
EOF
set -x
"$CPGEVO" walk --paper --out "$TMP/walk"
"$CPGEVO" evolve --config tiny.toml --out "$TMP/evolve" --no-progress
"$CPGEVO" resume "$TMP/evolve" --generations 20 --no-progress
"$CPGEVO" show "$TMP/evolve"
"$CPGEVO" evolve --config tiny3d.toml --init-from "$TMP/evolve" \
  --out "$TMP/evolve3d" --no-progress
"$CPGEVO" balance --seconds 0.5 --robots 1 --no-video --no-baseline \
  --out "$TMP/balance"
set +x
test -s "$TMP/evolve/best.json" && test -s "$TMP/balance/summary.json"
test -s "$TMP/evolve3d/walk_check.json"
echo "wheel check: passed in $((SECONDS - start)) s"
