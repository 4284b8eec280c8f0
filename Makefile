# cpgevo: `make run` (set up + quick evolution) and `make test` (set up + tests).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.cpgevo-installed

.PHONY: setup run test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@# Headless rendering (videos) needs OSMesa; install it where we can.
	@if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    (apt-get update -qq && apt-get install -y -qq libosmesa6 >/dev/null) \
	      || echo "note: could not install libosmesa6; videos will be skipped"; \
	  else \
	    echo "note: install libosmesa6 (Debian/Ubuntu) for videos"; \
	  fi; \
	fi
	touch $(STAMP)

setup: $(STAMP)

# The planar search (the paper's method, quick preset, started afresh while
# its best barely walks in the plane), then a short 3-D stage seeded from its
# population (beyond the paper: docs/results.md).
run: $(STAMP)
	@d=runs/quick-$$(date +%Y%m%d-%H%M%S); \
	$(BIN)/cpgevo evolve --preset quick_restart --out $$d/planar && \
	$(BIN)/cpgevo evolve --preset cma3d --init-from $$d/planar --out $$d/3d

# Two pytest-xdist workers, a test file each at a time (its module-scoped
# compiled fixtures stay in one process); TEST_WORKERS=0 runs in one process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python -m benchmarks

clean:
	rm -rf runs .pytest_cache
