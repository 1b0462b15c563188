# Everything a fresh machine needs, from the project's own files: `make demo`, `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.i2p_rec_installed

# Tests and demos talk DDS only on loopback, on a domain of their own.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 77
export FASTRTPS_DEFAULT_PROFILES_FILE := $(CURDIR)/config/fastdds_large_messages.xml
export PYTHONDONTWRITEBYTECODE := 1
# Two pytest workers, one per core of the 2-core machine the suite is sized for; each takes whole files.
TEST_WORKERS ?= 2

.PHONY: setup demo test lint bench clean

setup: $(STAMP)

# torch first, pinned, so nothing later resolves a multi-GB CUDA build; rclpy and the ROS messages from PyPI
# (the ros-pip extra), since this venv has no ROS install.
$(STAMP): setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --disable-pip-version-check torch==2.13.0
	$(PIP) install -q --disable-pip-version-check -e '.[test,ros-pip]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m i2p_rec_core.jobs.demo --out demo_out

lint: $(STAMP)
	$(PY) -m ruff check .
	$(VENV)/bin/lint-imports --no-logo

test: lint
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder test

bench: $(STAMP)
	for b in bench/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf demo_out build install log .pytest_cache .ruff_cache .import_linter_cache
