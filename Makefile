# sonotrack: two quick-start targets (run, test) plus bench, lint, install.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
TESTSTAMP := $(VENV)/.installed-test
BENCHSTAMP := $(VENV)/.installed-bench

.PHONY: run test bench soak lint venv clean install uninstall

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
	$(PY) -m pytest -q -n 2 --dist loadfile

lint: $(TESTSTAMP)
	$(VENV)/bin/ruff check .

bench: $(BENCHSTAMP)
	OPENCV_NUM_THREADS=1 $(PY) -m bench

# the fault-injected soak (bench/soak.py): SOAK_S seconds, SOAK_SEED the schedule's seed,
# SOAK_KEEP=1 keeps the working folder; exit 1 when a correctness target is missed
SOAK_S ?= 1800
SOAK_SEED ?= 11
soak: $(TESTSTAMP)
	SOAK_S=$(SOAK_S) SOAK_SEED=$(SOAK_SEED) OPENCV_NUM_THREADS=1 $(PY) -m bench.soak

# as root: venv under /opt/sonotrack, config under /etc/sonotrack, unit + udev rule (README)
install:
	tools/install.sh

uninstall:
	tools/uninstall.sh

clean:
	rm -rf $(VENV) build *.egg-info
