# The README's two commands: `make demo` and `make test`. Both set up .venv first.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# Network rule: every rclpy process started from here discovers on localhost only.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 57
SOURCES := $(shell find orientrack_ros launch config -type f 2>/dev/null) setup.py setup.cfg package.xml

.PHONY: all install demo test bench lint clean

all: demo

$(VENV)/.deps: requirements.txt constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt -c constraints.txt
	touch $@

$(VENV)/.installed: $(VENV)/.deps $(SOURCES)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation --force-reinstall .
	touch $@

install: $(VENV)/.installed

# make demo DEMO_BAG=path/to/bag replays an imported recording instead of the synthetic one
demo: install
	$(VENV)/bin/orientrack demo --out out/demo $(if $(DEMO_BAG),--bag $(DEMO_BAG))

test: install
	$(PY) -m pytest test -q -p no:cacheprovider

bench: install
	$(PY) benchmarks/accuracy.py
	$(PY) benchmarks/speed.py
	$(PY) benchmarks/mosaic_speed.py

clean:
	rm -rf $(VENV) build install log out *.egg-info
