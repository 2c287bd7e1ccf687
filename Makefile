# wimu_ros: `make demo`, `make test`, `make bench`, `make soak`.
# Everything runs from a virtual environment built from the package index.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# DDS stays on this machine; each run gets its own domain unless one is given.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 90 + 10 )))
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp

.PHONY: demo test bench soak venv clean

$(STAMP): requirements.txt requirements-dev.txt setup.py
	@echo "== building $(VENV) (first run only)"
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements-dev.txt
	$(PY) -m pip install -q --no-deps -e .
	@touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/wimu demo $(if $(DURATION),--duration $(DURATION))

test: $(STAMP)
	$(PY) -m pytest -q -ra test $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) benchmarks/run_all.py --json benchmarks/results.json

soak: $(STAMP)
	$(VENV)/bin/wimu soak $(if $(MINUTES),--minutes $(MINUTES))

clean:
	rm -rf $(VENV) build install log *.egg-info
