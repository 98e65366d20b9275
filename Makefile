# One entry point for users and CI. `make setup` is idempotent: it reinstalls only when the
# pinned requirements or the package definition change.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: setup test demo bags report bench lint clean

setup: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# the suite includes test/test_architecture.py, which runs lint-imports on the layer contracts
test: setup
	$(PY) -m pytest

demo: setup
	$(VENV)/bin/dmc-mapping demo

bags: setup
	$(VENV)/bin/dmc-mapping synth --out bags --overwrite

report: setup
	$(VENV)/bin/dmc-mapping report out/report --bags bags

bench: setup
	$(VENV)/bin/dmc-mapping bench

lint: setup
	$(VENV)/bin/ruff check dmc_mapping test
	$(VENV)/bin/lint-imports --no-cache

clean:
	rm -rf build install log .pytest_cache
