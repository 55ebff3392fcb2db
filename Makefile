# startracker_align: the two commands a user needs are `make demo` and `make test`.
# Everything runs from a project-local virtual environment (.venv, CPython 3.11) built from
# PyPI with the pins of constraints.txt; it is (re)built only when its inputs change.

SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= python3.11
VENV := .venv
VENV_PY := $(VENV)/bin/python
VENV_STAMP := $(VENV)/.startracker_align.stamp
PIP := $(VENV_PY) -m pip --disable-pip-version-check
PYTEST_ARGS ?=

# ament_index_python (rclpy, our own share/ lookups) finds packages through AMENT_PREFIX_PATH:
# the venv is the prefix that the ROS wheels and our editable install put share/ into.
export AMENT_PREFIX_PATH := $(CURDIR)/$(VENV)$(if $(AMENT_PREFIX_PATH),:$(AMENT_PREFIX_PATH))

# The project is installed editable (PEP 660: console scripts in .venv/bin, code and package
# data read live from the work tree). setuptools' editable wheel leaves out data_files, so the
# share/ tree (ament index marker, package.xml, config/, launch/) is copied into the venv prefix
# by setup.py's own install_data: a change to any input below re-runs the install.
VENV_INPUTS := constraints.txt requirements.txt requirements-dev.txt setup.py setup.cfg \
	package.xml resource/startracker_align \
	$(wildcard startracker_align/core/csrc/*.c startracker_align/core/csrc/*.h) \
	$(wildcard msg_adapters/csrc/*.c msg_adapters/csrc/*.h) \
	$(wildcard config/*.yaml startracker_align/core/data/scenarios/*.yaml launch/*.launch.py)

.PHONY: help venv test demo clean-venv

help:
	@echo "make demo   run the end-to-end demonstration (builds .venv on first use)"
	@echo "make test   run the whole test suite (builds .venv on first use)"

venv: $(VENV_STAMP)

# Progress: one line per step with the elapsed time; while the dependencies install, one line
# per package pip collects (the first build downloads about 600 MB: see README, "Set-up").
$(VENV_STAMP): $(VENV_INPUTS)
	@set -euo pipefail; \
	start=$$(date +%s); \
	step() { printf '[%4d s] %s\n' $$(( $$(date +%s) - start )) "$$*"; }; \
	if [ ! -x "$(VENV_PY)" ]; then \
	  command -v "$(PYTHON)" >/dev/null || { echo "error: $(PYTHON) not found (CPython 3.11 is required: the ROS Jazzy wheels are built for it)" >&2; exit 1; }; \
	  step "creating $(VENV) with $$($(PYTHON) -c 'import sys; print(sys.executable, sys.version.split()[0])')"; \
	  "$(PYTHON)" -m venv "$(VENV)"; \
	fi; \
	"$(VENV_PY)" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "error: $(VENV) is Python %d.%d, need 3.11: remove $(VENV) and run make with PYTHON=<a CPython 3.11>" % sys.version_info[:2])'; \
	step "installing setuptools, wheel"; \
	$(PIP) install --quiet -c constraints.txt setuptools wheel; \
	step "installing the pinned dependencies (requirements-dev.txt; a first build downloads about 600 MB)"; \
	$(PIP) install --progress-bar off -c constraints.txt -r requirements-dev.txt \
	  | while IFS= read -r line; do \
	      case "$$line" in \
	        Collecting*) step "  pip: $${line%% (from *}";; \
	        Installing\ collected*) step "  pip: unpacking and installing the collected packages (the longest step, about 100 s)";; \
	      esac; \
	    done; \
	step "installing startracker_align (editable) and its share/ tree"; \
	$(PIP) install --quiet -c constraints.txt --no-deps --no-build-isolation --use-pep517 -e .; \
	rm -rf "$(VENV)/share/startracker_align"; \
	"$(VENV_PY)" -W ignore setup.py --quiet install_data --install-dir "$(VENV)"; \
	step "checking the installed set (pip check)"; \
	"$(VENV_PY)" -m pip check; \
	touch "$@"; \
	step "$(VENV) ready ($$(du -sh "$(VENV)" | cut -f1))"

test: venv
	@domain=$$(( RANDOM % 100 + 1 )); \
	echo "ROS_DOMAIN_ID=$$domain ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST"; \
	ROS_DOMAIN_ID=$$domain ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
	  "$(VENV_PY)" -m pytest $(PYTEST_ARGS)

demo: venv
	"$(VENV_PY)" -m startracker_align.demo

clean-venv:
	rm -rf "$(VENV)"
