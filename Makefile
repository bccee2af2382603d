# fusionloc: every target sets itself up (virtual environment, system library, packages).
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo-out
REPRODUCE_OUT ?= reproduce-out

.PHONY: setup demo reproduce test bench lint fuzz clean

setup: $(STAMP)

# open3d-cpu needs the system library libusb-1.0.
$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  else \
	    echo "error: open3d needs the system library libusb-1.0; install it (Debian/Ubuntu: sudo apt-get install libusb-1.0-0) and rerun" >&2; exit 1; \
	  fi; \
	fi
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH)"
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $(STAMP)

# make demo WORLD_SEED=N tries the same recipe on another simulated campus
demo: $(STAMP)
	$(BIN)/python -m fusionloc.tools.demo --out $(DEMO_OUT) $(if $(WORLD_SEED),--world-seed $(WORLD_SEED))

# the demo's recipe at a larger scale and one learning-curve point (docs/benchmarks.md); not run in CI
reproduce: $(STAMP)
	$(BIN)/python -m fusionloc.tools.demo --preset reproduce --out $(REPRODUCE_OUT) $(if $(WORLD_SEED),--world-seed $(WORLD_SEED))

test: $(STAMP)
	$(BIN)/python -m pytest -q

# the fuzz suite with 10 000 inputs per reader (CI runs it smaller in make test); prints each reader's count
fuzz: $(STAMP)
	FUSIONLOC_FUZZ=long $(BIN)/python -m pytest -q -p no:cacheprovider tests/fuzz

bench: $(STAMP)
	$(BIN)/python -m fusionloc.bench.run --json bench-results.json

# mypy checks the package through a tree of links laid out as it installs (tests/typecheck_tree.py).
lint: $(STAMP)
	$(BIN)/ruff check fusionloc calib dataset reloc sim tools bench tests
	$(BIN)/python tests/typecheck_tree.py build/typecheck
	MYPYPATH=build/typecheck $(BIN)/mypy -p fusionloc

clean:
	rm -rf $(VENV) $(DEMO_OUT) $(REPRODUCE_OUT) bench-results.json .pytest_cache .mypy_cache .ruff_cache
