# Two entry points: `make demo` (the main job) and `make test` (the suite).
# Each creates .venv and installs the project into it on a fresh machine.
# TORCH_SPEC is pinned because an unpinned torch pulls a multi-GB CUDA build;
# override it, e.g. `make test TORCH_SPEC="torch==2.5.1" CONSTRAINTS_FILE=` (another torch
# needs its own dependencies, so leave the other pins out with an empty CONSTRAINTS_FILE).
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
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
CONSTRAINTS := -c $(SPEC_FILE) $(if $(CONSTRAINTS_FILE),-c $(CONSTRAINTS_FILE))

.PHONY: install test demo clean FORCE

$(SPEC_FILE): FORCE
	@mkdir -p $(VENV)
	@echo '$(TORCH_SPEC)' | cmp -s - $@ || echo '$(TORCH_SPEC)' > $@

$(STAMP): pyproject.toml Makefile constraints.txt $(SPEC_FILE)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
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
