# sonotrack: two quick-start targets (run, test) plus bench, lint, install.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TESTSTAMP := $(VENV)/.installed-test
BENCHSTAMP := $(VENV)/.installed-bench

.PHONY: run test bench lint venv clean install uninstall

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e .
	touch $@

$(TESTSTAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

$(BENCHSTAMP): $(TESTSTAMP)
	$(PY) -m pip install --quiet -e '.[test,bench]'
	touch $@

venv: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/sonotrackd run

# unit and integration tests (tests/conftest.py marks each); `pytest -m unit` runs the quick half
test: $(TESTSTAMP)
	$(PY) -m pytest -q

lint: $(TESTSTAMP)
	$(VENV)/bin/ruff check .

bench: $(BENCHSTAMP)
	OPENCV_NUM_THREADS=1 $(PY) -m bench

# as root: venv under /opt/sonotrack, config under /etc/sonotrack, unit + udev rule (README)
install:
	tools/install.sh

uninstall:
	tools/uninstall.sh

clean:
	rm -rf $(VENV) build *.egg-info
