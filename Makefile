# Two entry points: `make demo` and `make test`. Each creates .venv if missing, installs
# the pinned dependencies, builds the package with colcon, and runs.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export FASTRTPS_DEFAULT_PROFILES_FILE ?= $(CURDIR)/config/fastdds_large_clouds.xml
export MPLBACKEND ?= Agg

.PHONY: demo test build venv bench-venv clean

$(STAMP): requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -U pip
	$(PY) -m pip install -q -r requirements.txt
	touch $(STAMP)

venv: $(STAMP)

build: $(STAMP)
	mkdir -p log && . $(VENV)/bin/activate && colcon --log-base log build --symlink-install \
	    --base-paths . --build-base build --install-base install > log/colcon.txt 2>&1 \
	    || { cat log/colcon.txt; exit 1; }

test: build
	set +u; . $(VENV)/bin/activate && . install/setup.bash && \
	    python -m pytest test -q -p no:cacheprovider $(PYTEST_ARGS)

demo: build
	set +u; . $(VENV)/bin/activate && . install/setup.bash && \
	    python -m rangereg_ros.ros.demo

# Peers for benchmarks only (never runtime dependencies).
bench-venv:
	test -x .venv-bench/bin/python || $(PYTHON) -m venv .venv-bench
	.venv-bench/bin/pip install -q -r requirements.txt small_gicp==1.0.1 open3d-cpu==0.20.0 pycpd==2.0.0
	.venv-bench/bin/pip install -q -e .

clean:
	rm -rf build install log
