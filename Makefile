# palpate: `make demo` installs everything and runs the demo; `make test` runs the tests.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
WEB := touch_bridge/touch_bridge/web
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export PYTHONUNBUFFERED := 1

.PHONY: setup warm demo test test-fast bench soak browser colcon clean

# Source files holding numba kernels: a change to one makes numba compile its kernels again.
KERNEL_SOURCES := $(shell grep -l '@njit' dual_model_builder/dual_model_builder/*.py \
	dual_model_sim/dual_model_sim/*.py touch_bridge/touch_bridge/*.py msgs_py/msgs_py/*.py 2>/dev/null)

$(VENV)/.installed: requirements.txt pyproject.toml $(WEB)/package-lock.json
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11) and "palpate needs Python 3.11 (the ROS 2 Jazzy wheels)")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	cd $(WEB) && npm ci --no-audit --no-fund --loglevel=error
	touch $@

# Every numba kernel compiled into its cache (see palpate/palpate/warm.py), so that the first
# build or demo does not wait for the compiler; again whenever a kernel's source changed.
$(VENV)/.warm: $(VENV)/.installed $(KERNEL_SOURCES) palpate/palpate/warm.py
	$(VENV)/bin/palpate warm
	touch $@

setup: $(VENV)/.installed $(VENV)/.warm

warm: $(VENV)/.installed
	$(VENV)/bin/palpate warm
	touch $(VENV)/.warm

# Debian's chromium for the browser tests (installed when running as root; skipped otherwise).
browser:
	@command -v chromium >/dev/null || { if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "chromium not found: browser tests will be skipped (apt-get install chromium)"; fi; }

demo: setup
	$(VENV)/bin/palpate demo $(ARGS)

# The suite on TEST_WORKERS pytest-xdist workers (0: in this process alone), a module's tests
# on one worker (they share module fixtures); each worker has its own temporary folder inside
# the run's and takes its own ROS domain ids (palpate.testing's lock files).
TEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

test: setup browser
	$(PY) -m pytest $(XDIST) $(PYTEST_ARGS)

test-fast: setup
	$(PY) -m pytest $(XDIST) -m "not slow and not browser" $(PYTEST_ARGS)

bench: setup
	for b in build graph mesh sim threads wire bridge cut versions; do [ -f bench/$$b.py ] && $(PY) bench/$$b.py || true; done

# The 10-minute load and soak of the whole node set (issue 7); `make soak ARGS=--quick` for ~2.5 min.
soak: setup
	$(PY) bench/soak.py $(ARGS)

colcon: setup
	$(VENV)/bin/colcon build --base-paths . --build-base build --install-base install

clean:
	rm -rf build install log .pytest_cache bench/results
