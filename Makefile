# ankle-ocp: `make demo` and `make test` work from a fresh clone on Debian.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup test demo emulator benchmarks clean

setup: $(STAMP)

# Re-install only when the project metadata changes (idempotent and fast when done).
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

# Firmware (ATmega2560) and the simavr-based emulator; installs Debian packages when root.
emulator:
	$(MAKE) -C hil emulator

test: setup emulator
	$(BIN)/python -m pytest -q

demo: setup
	$(BIN)/ankle-ocp demo --out demo-output --force

benchmarks: setup
	$(BIN)/python benchmarks/identify.py
	$(BIN)/python benchmarks/plan.py
	$(BIN)/python benchmarks/hil.py

clean:
	rm -rf $(VENV) build demo-output
	$(MAKE) -C hil clean
