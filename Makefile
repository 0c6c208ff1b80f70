# ilc_qp_ros: one command for the main job, one for the tests. Each sets itself up.
#   make demo [SCENARIO=feasible|feasible-unconstrained|infeasible|contraction|isometry|streaming|identified]
#             [DEMO_OUT=dir]
#             [PLANT_PARAMS=plant.yaml] [ILC_PARAMS=ilc.yaml]   (params files; default: the scenario's)
#   make test    (ruff check . and mypy (mypy.ini: the three packages) first, then pytest on 2 workers)
#   make paper   (Figs. 2-4 of the paper through the ROS nodes)
#   make bench   (solver benchmarks -> bench/results.json, and their tables into README.md)
#   make soak    (10,000 trials at full speed with a recorder: stalls, memory, time per trial)
# Every ROS process runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a domain id
# (see tools/rosenv.sh); set ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET yourself to span machines.

SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
PYTHON ?= python3
VENV ?= .venv
SCENARIO ?= feasible
PKGS := ilc_qp_ros_msgs_py sim_plant ilc_qp_ros
PKG_SOURCES := $(shell find $(PKGS) -type f \( -name '*.py' -o -name '*.xml' -o -name '*.yaml' -o -name '*.csv' -o -name '*.cfg' \) -not -path '*/__pycache__/*' 2>/dev/null) $(wildcard $(addsuffix /scripts/*,$(PKGS)) $(addsuffix /resource/*,$(PKGS)))
RUN := tools/rosenv.sh $(VENV)
# pip warns once per package about index locations of this machine's pip configuration
# that do not exist; the warning says nothing about the project, so it is filtered out.
PIP_QUIET := 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }

.PHONY: all demo test paper bench soak venv clean
all: demo

$(VENV)/.deps: requirements.txt requirements-test.txt requirements-lock.txt
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python >= 3.11 is needed, found " + sys.version.split()[0])'
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV) || { echo "python venv failed: on Debian/Ubuntu run 'apt-get install python3-venv'"; exit 1; }
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -r requirements.txt -r requirements-test.txt -c requirements-lock.txt $(PIP_QUIET)
	@touch $@

$(VENV)/.pkgs: $(VENV)/.deps $(PKG_SOURCES)
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check --no-deps --force-reinstall $(addprefix ./,$(PKGS)) $(PIP_QUIET)
	@rm -rf $(addsuffix /build,$(PKGS)) $(addsuffix /*.egg-info,$(PKGS))
	@touch $@

venv: $(VENV)/.pkgs

test: $(VENV)/.pkgs
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy --config-file mypy.ini
	$(RUN) $(VENV)/bin/python -m pytest -n 2 --dist loadfile tests

demo: $(VENV)/.pkgs
	$(RUN) $(VENV)/bin/python tools/demo.py --scenario $(SCENARIO) $(if $(DEMO_OUT),--out $(DEMO_OUT)) \
		$(if $(PLANT_PARAMS),--plant-params $(PLANT_PARAMS)) $(if $(ILC_PARAMS),--ilc-params $(ILC_PARAMS))

paper: $(VENV)/.pkgs
	$(RUN) $(VENV)/bin/python tools/paper.py --docs docs/figures

$(VENV)/.bench: $(VENV)/.deps requirements-bench.txt
	$(VENV)/bin/python -m pip install --quiet --disable-pip-version-check -r requirements-bench.txt -c requirements-lock.txt $(PIP_QUIET)
	@touch $@

bench: $(VENV)/.pkgs $(VENV)/.bench
	$(RUN) $(VENV)/bin/python bench/run.py
	$(VENV)/bin/python bench/summary.py --readme README.md

soak: $(VENV)/.pkgs
	$(RUN) $(VENV)/bin/python tools/soak.py

clean:
	rm -rf $(VENV) $(addsuffix /build,$(PKGS)) $(addsuffix /*.egg-info,$(PKGS))
