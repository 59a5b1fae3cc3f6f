# Two commands matter: `make demo` and `make test`. Both set themselves up.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install demo test test-arm64 lint typecheck check syslibs testlibs clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' || \
		{ echo "Python 3.11 or newer is needed; $(PYTHON) is $$($(PYTHON) --version 2>&1)"; exit 1; }
	@sh deploy/syslibs.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || { \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			apt-get update -qq && apt-get install -y -qq python3-venv && $(PYTHON) -m venv $(VENV); \
		else echo "venv is missing: run  sudo apt-get install python3-venv"; exit 1; fi; }
	$(PY) -m pip install -q --upgrade "pip>=23.1"
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# The MQTT broker the fleet tests and the demo start (installed when root, else says what to run).
testlibs:
	@sh deploy/testlibs.sh

demo: $(STAMP) testlibs
	$(VENV)/bin/edge run --sim --bags 5 --time-scale 0 --state-dir state/demo --fleet

test: $(STAMP) testlibs
	$(PY) -m pytest

# Issue 16: install and run the station on arm64, in a Debian 12 arm64 root under qemu-user emulation
# (root needed; slow: docs/deployment.md). X86_VENV measures the same captures here, to compare;
# ARM64_FLAGS=--rebuild starts again from an empty root.
X86_VENV ?= $(VENV)
ARM64_FLAGS ?=
test-arm64:
	bash deploy/test-arm64.sh --x86-venv "$(X86_VENV)" $(ARM64_FLAGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check edge tests
	$(VENV)/bin/ruff format --check edge tests

typecheck: $(STAMP)
	$(VENV)/bin/mypy

check: lint typecheck test

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
