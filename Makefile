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

IFACE_DONE := install/tf2_msgs/share/colcon-core/packages/tf2_msgs

.PHONY: demo test build interfaces venv bench-venv clean

$(STAMP): requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -U pip
	$(PY) -m pip install -q -r requirements.txt
	touch $(STAMP)

venv: $(STAMP)

# tf2_msgs for /tf and /tf_static: a real ROS install has it; a PyPI-only one does not, so it
# is generated from interfaces/tf2_msgs with the ament_cmake and rosidl generator wheels into
# install/ (install/setup.bash then puts it on PYTHONPATH). About 40 s the first time.
interfaces: $(STAMP)
	@if [ -f $(IFACE_DONE) ] || $(PY) -c 'import tf2_msgs.msg' >/dev/null 2>&1; then exit 0; fi; \
	missing=""; \
	command -v cmake >/dev/null 2>&1 || missing="$$missing cmake"; \
	command -v g++ >/dev/null 2>&1 || missing="$$missing g++"; \
	$(PY) -c 'import os, sys, sysconfig; \
	    sys.exit(not os.path.isfile(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
	    || missing="$$missing python3-dev"; \
	if [ -n "$$missing" ]; then \
	    echo "make: generating tf2_msgs needs:$$missing (apt-get install$$missing)" >&2; exit 1; fi; \
	mkdir -p log && $(PY) -m pip install -q -r requirements-interfaces.txt && \
	. $(VENV)/bin/activate && export AMENT_PREFIX_PATH=$$VIRTUAL_ENV CMAKE_PREFIX_PATH=$$VIRTUAL_ENV \
	&& colcon --log-base log build --base-paths interfaces/tf2_msgs --build-base build \
	    --install-base install --cmake-args -DBUILD_TESTING=OFF \
	    -DPython3_EXECUTABLE=$$VIRTUAL_ENV/bin/python > log/interfaces.txt 2>&1 \
	    || { cat log/interfaces.txt; exit 1; }

# The numba kernels are compiled here once into their on-disk cache, so that the node's first
# scan does not wait for the compiler (about 10 s cold; cached loads take well under 1 s).
build: $(STAMP) interfaces
	mkdir -p log && . $(VENV)/bin/activate && colcon --log-base log build --symlink-install \
	    --base-paths . --build-base build --install-base install > log/colcon.txt 2>&1 \
	    || { cat log/colcon.txt; exit 1; }
	set +u; . $(VENV)/bin/activate && . install/setup.bash && python -m rangereg_ros.core.kernels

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
