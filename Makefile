# ankle-ocp: `make demo` and `make test` work from a fresh clone on Debian, as the first command.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The tested versions of every Python package (pip constraints, from a venv that passed `make test`).
LOCK := constraints.txt
LOCK_VENV := build/lock-venv

.PHONY: setup check-python test test-fast test-latest docs lock demo emulator postgres browser benchmarks benchmarks-check clean

setup: $(STAMP)

# One line and no venv when the interpreter is too old (make's own `*** ... Stop.` line).
PY_VERSION = $(shell $(PY) -c 'import platform; print(platform.python_version())' 2>/dev/null)
PY_OK = $(shell $(PY) -c 'import sys; print(int(sys.version_info >= (3, 11)))' 2>/dev/null)
check-python:
	$(if $(filter 1,$(PY_OK)),@true,$(error ankle-ocp needs Python >= 3.11, but '$(PY)' is $(or $(PY_VERSION),not found); install python3.11 or newer and run e.g. make PY=python3.11 test))

# Re-install only when the project metadata or the lock changes (idempotent and fast when done).
$(STAMP): pyproject.toml $(LOCK)
	@$(MAKE) --no-print-directory check-python
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -c $(LOCK) --upgrade pip
	$(BIN)/pip install -q -c $(LOCK) -e '.[test]'
	touch $(STAMP)

# Firmware (ATmega2560) and the simavr-based emulator; installs Debian packages when root.
emulator:
	$(MAKE) -C hil emulator

# Debian's chromium for the console's browser tests (Playwright drives it; no browser download) and openssl
# for its HTTPS test's certificate: installed when root, else one line names the package (those tests are
# then skipped, never passed).
browser:
	@if [ -x /usr/bin/chromium ]; then true; \
	elif [ "$$(id -u)" = 0 ]; then echo "installing: chromium"; \
	  apt-get update -qq || true; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	else echo "missing Debian package: chromium (sudo apt-get install chromium); the browser tests will be skipped" >&2; fi
	@if command -v openssl >/dev/null; then true; \
	elif [ "$$(id -u)" = 0 ]; then echo "installing: openssl"; \
	  apt-get update -qq || true; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq openssl; \
	else echo "missing Debian package: openssl (sudo apt-get install openssl); the console's HTTPS test will be skipped" >&2; fi


# Debian's PostgreSQL server programs for the record's tests (they initdb and start a throw-away
# server of their own; no cluster is created or started here). Installed when root; otherwise those
# tests are skipped, saying why.
PG_PACKAGES := postgresql
postgres:
	@if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then echo "installing: $(PG_PACKAGES) (no cluster: the tests start their own server)"; \
	    mkdir -p /etc/postgresql-common/createcluster.d; \
	    echo "create_main_cluster = false" > /etc/postgresql-common/createcluster.d/ankle-ocp-tests.conf; \
	    apt-get update -qq || true; \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(PG_PACKAGES) \
	      || echo "could not install $(PG_PACKAGES): the record's PostgreSQL tests will be skipped" >&2; \
	  else echo "PostgreSQL server programs not installed: the record's PostgreSQL tests will be skipped (as root, or: sudo apt-get install $(PG_PACKAGES))" >&2; fi; \
	fi


# Every test: first all but the real-time emulator tests on every core (pytest-xdist), then the emulator
# tests one at a time (the firmware runs in simavr in real time and needs a core of its own). Both
# parts always run; the target fails when either does.
test: setup emulator postgres browser
	@status=0; \
	$(BIN)/python -m pytest -q --durations=15 -n auto --dist loadfile -m "not emulator" || status=$$?; \
	$(BIN)/python -m pytest -q --durations=10 -m emulator || status=$$?; \
	exit $$status

# The everyday loop: everything but the real-time emulator tests, the few long fits and the browser tests,
# on every core (pytest-xdist; a test file stays on one worker, so its module fixtures are made once).
test-fast: setup
	$(BIN)/python -m pytest -q -n auto --dist loadfile -m "not emulator and not slow and not browser"

# The command reference, generated from the parsers (a test checks it is current).
docs: setup
	$(BIN)/python -m ankle_ocp.app.reference > docs/commands.md

demo: setup
	$(BIN)/ankle-ocp demo --out demo-output --force

# The newest versions the resolver picks today, in a scratch venv, against the whole test suite.
test-latest: check-python emulator
	rm -rf $(LOCK_VENV)
	$(PY) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/pip install -q --upgrade pip
	$(LOCK_VENV)/bin/pip install -q -e '.[test]'
	$(LOCK_VENV)/bin/python -m pytest -q -p no:cacheprovider $(TESTS)

ifneq ($(and $(filter lock,$(MAKECMDGOALS)),$(TESTS)),)
$(error make lock writes the lock only after the whole suite passed; run it without TESTS)
endif
# Refresh the lock: only a venv of the newest versions that passed every test becomes the new lock.
lock: test-latest
	{ echo "# Tested versions (pip constraints), written by 'make lock' from a venv that passed 'make test'."; \
	  echo "# Python $$($(LOCK_VENV)/bin/python -c 'import platform; print(platform.python_version())'), $$(date -u +%Y-%m-%d)"; \
	  { $(LOCK_VENV)/bin/pip freeze --exclude-editable; $(LOCK_VENV)/bin/pip freeze --all | grep -i '^pip=='; } | sort -f; } > $(LOCK).new
	mv $(LOCK).new $(LOCK)
	@echo "wrote $(LOCK); review 'git diff $(LOCK)' and commit it"

benchmarks: setup
	$(BIN)/python benchmarks/identify.py
	$(BIN)/python benchmarks/plan.py
	$(BIN)/python benchmarks/hil.py
	$(BIN)/python benchmarks/envelope.py

# The checks of the benchmarks' research-only analysis (benchmarks/research.py); not part of `make test`.
benchmarks-check: setup
	$(BIN)/python -m pytest -q -p no:cacheprovider benchmarks/checks

clean:
	rm -rf $(VENV) build demo-output
	$(MAKE) -C hil clean
