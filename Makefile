# One-command set-up: `make demo` and `make test` each create the virtualenv and
# install everything they need (Python packages from PyPI, Chromium from Debian).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup system-deps demo test bench experiments clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	@echo "compiling the physics kernels (numba, cached on disk)"
	$(BIN)/python -c "from cocarry.server import physics; physics.warm_up(); from cocarry.recordings import wire_match; wire_match.warm_up()"
	touch $(STAMP)

# Debian's Chromium drives the dashboard tests (Playwright never downloads a browser here).
system-deps:
	@if [ ! -x /usr/bin/chromium ]; then \
		echo "installing Debian's chromium (needs root)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-dejavu-core >/dev/null; \
	fi

setup: $(STAMP) system-deps

demo: setup
	$(BIN)/cocarry demo

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/cocarry bench physics

experiments: setup
	$(BIN)/cocarry experiment all --out out/experiments

clean:
	rm -rf $(VENV) out artifacts
