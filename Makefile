# Two commands for a fresh machine (see README): `make run` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed

.PHONY: run test setup bench firmware reproduce clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# the pinned CPU wheel first: the range in pyproject then installs nothing more
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[test]'
	# the fit's C kernel, built here once (training never compiles); without a C compiler this
	# says so and training uses the torch path
	-$(PY) -m learner.core.fused
	touch $(STAMP)

setup: $(STAMP)

## The main job: the actor-learner system on this machine for a few minutes (learner, virtual
## cart, hardware actor, sim actors), with a Rerun recording; see the README.
run: $(STAMP)
	$(VENV)/bin/dcmotor up --minutes 3

## Set up and run the test suite.
test: $(STAMP)
	$(PY) -m pytest tests

## Benchmarks print figures (one JSON object as the last line each).
bench: $(STAMP)
	$(PY) tests/bench/paper_sim.py
	$(PY) tests/bench/plant_fidelity.py

reproduce: $(STAMP)
	$(VENV)/bin/dcmotor reproduce --out runs/reproduce

firmware:
	$(MAKE) -C deploy/arduino all check-size

clean:
	rm -rf $(VENV) runs deploy/arduino/build
