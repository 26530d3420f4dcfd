# excavator_control: set-up, demo and tests. Every target that starts DDS processes keeps
# discovery on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) unless the caller set it.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export MPLBACKEND ?= Agg

.PHONY: setup pyc warm demo test test-fast bench clean

$(STAMP): requirements.txt requirements-test.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip setuptools wheel
	$(BIN)/pip install --quiet -r requirements.txt -r requirements-test.txt
	$(BIN)/pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

setup: $(STAMP)

# byte-compile the package (only what changed): with PYTHONDONTWRITEBYTECODE set, as on some
# machines, every process would otherwise compile its modules again (~0.13 s each, measured)
pyc: $(STAMP)
	$(BIN)/python -m compileall -q excavator_control excavator_plant

# the demo's runs (paper_smc, paper_asmc, improved_asmc), report and animation (paper_smc vs
# improved_asmc side by side: docs/figures/dig.gif is this file) in DEMO_OUT
DEMO_OUT ?= runs/demo
demo: pyc
	$(BIN)/excavator demo --out $(DEMO_OUT)
	$(BIN)/excavator animate $(DEMO_OUT)/paper_smc/bag $(DEMO_OUT)/improved_asmc/bag \
		--out $(DEMO_OUT)/dig.gif

# everything: the tests that start no nodes on both cores (pytest-xdist), then the DDS tests
# one at a time (realtime loops get the host's cores to themselves, and a lockstep loop's
# wall-clock watchdog and repeats are not provoked by the suite's own load)
test: pyc
	$(BIN)/python -m pytest -q -n 2 -m "not dds" test
	$(BIN)/python -m pytest -q -m dds test

# the tests that start no nodes and take under ~5 s each (markers dds and slow, setup.cfg)
test-fast: pyc
	$(BIN)/python -m pytest -q -n 2 -m "not dds and not slow" test

# compile the kernel into its disk cache: the single run (excavator offline --warm) and the
# parallel batch (excavator sweep) then load it instead of compiling
warm: pyc
	$(BIN)/excavator offline --warm
	$(BIN)/python -c "from excavator_control.sim import batch; batch.warm_kernel()"

bench: warm
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) build install log runs
