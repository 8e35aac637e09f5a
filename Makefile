# Two entry points: `make demo` (the main job) and `make test` (the suite).
# Each creates .venv and installs the project into it on a fresh machine.
# TORCH_SPEC is pinned because an unpinned torch pulls a multi-GB CUDA build;
# override it, e.g. `make test TORCH_SPEC="torch==2.5.1" CONSTRAINTS_FILE=` (another torch
# needs its own dependencies, so leave the other pins out with an empty CONSTRAINTS_FILE).
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
# pip, and the build back end of the editable install, are pinned too, so that a fresh
# machine builds the same environment later; an empty BUILD_CONSTRAINTS_FILE drops the latter.
PIP_SPEC ?= pip==26.3.1
BUILD_CONSTRAINTS_FILE ?= build-constraints.txt
PY := $(VENV)/bin/python
STAMP := $(VENV)/.sst-installed
# The suite also installs the ray extra, so that the runner's Ray backend is tested.
RAY_STAMP := $(VENV)/.sst-ray-installed
# The torch requirement the venv was built with; rewritten only when TORCH_SPEC changes,
# so that a new TORCH_SPEC reinstalls and an unchanged one does nothing.
SPEC_FILE := $(VENV)/.torch-spec
# Every other package at the version the suite and the results were run with; the torch
# spec is passed as a constraint too, so that no later install replaces the CPU build.
CONSTRAINTS_FILE ?= constraints.txt
CONSTRAINTS := -c $(SPEC_FILE) $(if $(CONSTRAINTS_FILE),-c $(CONSTRAINTS_FILE)) \
	$(if $(BUILD_CONSTRAINTS_FILE),--build-constraint $(BUILD_CONSTRAINTS_FILE))

.PHONY: install test demo clean FORCE

$(SPEC_FILE): FORCE
	@mkdir -p $(VENV)
	@echo '$(TORCH_SPEC)' | cmp -s - $@ || echo '$(TORCH_SPEC)' > $@

$(STAMP): pyproject.toml Makefile constraints.txt build-constraints.txt $(SPEC_FILE)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "$(PIP_SPEC)"
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet $(CONSTRAINTS) -e ".[test]"
	touch $(STAMP)

$(RAY_STAMP): $(STAMP)
	$(PY) -m pip install --quiet $(CONSTRAINTS) -e ".[test,ray]"
	touch $(RAY_STAMP)

install: $(STAMP)

test: $(STAMP) $(RAY_STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(PY) scripts/demo.py

clean:
	rm -rf $(VENV) .pytest_cache
