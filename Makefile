# Two commands set up and run everything on a fresh machine:
#   make demo   - the main job (creates .venv on first use)
#   make test   - the test suite
# and two that CI runs beside them:
#   make lint      - the import contracts of pyproject.toml (the layers, the standalone client, no cycles)
#                    and the Markdown links and anchors of the docs
#   make baseline  - the classical baseline's extra (Open3D; needs the system's libusb-1.0, apt libusb-1.0-0)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint baseline clean

setup: $(STAMP)

# torch==2.13.0 comes first and from the lock: an unpinned torch would pull a 5 GB CUDA build.
$(STAMP): pyproject.toml requirements.lock
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.lock
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m particlepose.demo

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache --no-logo
	$(PY) tools/check_links.py

# The lock as constraints: the extra's own dependencies may not move a locked package.
baseline: $(STAMP)
	$(PY) -m pip install --quiet -c requirements.lock -e '.[baseline]'

clean:
	rm -rf $(VENV) build *.egg-info
