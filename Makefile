# One-command set-up: `make demo` and `make test` each create the virtualenv and
# install everything they need (Python packages from PyPI, Chromium, protoc and Mono from Debian,
# and the native client library built with cargo from crates.io).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

# The native client (clients/native, Rust). Its build is kept outside the clone, in one folder per
# machine, so a new clone (CI's) rebuilds only the crate, not zenoh; set CARGO_TARGET_DIR to move it.
CARGO  ?= $(shell command -v cargo 2>/dev/null || echo $(HOME)/.cargo/bin/cargo)
CARGO_TARGET_DIR ?= $(HOME)/.cache/cocarry/native-target
export CARGO_TARGET_DIR
NATIVE := clients/native

.PHONY: setup system-deps native native-header demo test bench experiments clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	@echo "compiling the physics kernels (numba, cached on disk)"
	$(BIN)/python -c "from cocarry.server import physics; physics.warm_up(); from cocarry.recordings import wire_match; wire_match.warm_up()"
	touch $(STAMP)

# Debian's Chromium drives the dashboard tests (Playwright never downloads a browser here).
# Debian's protobuf-compiler (protoc) builds the native client's messages from protocol/cocarry.proto;
# Debian's Mono (mcs, mono) compiles and runs the Unity package's plain C# in the tests.
system-deps:
	@if [ ! -x /usr/bin/chromium ]; then \
		echo "installing Debian's chromium (needs root)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium fonts-dejavu-core >/dev/null; \
	fi
	@if [ ! -x /usr/bin/protoc ] || [ ! -x /usr/bin/mcs ] || [ ! -x /usr/bin/mono ]; then \
		echo "installing Debian's protobuf-compiler and mono (needs root)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
			protobuf-compiler mono-mcs mono-runtime libmono-system-core4.0-cil >/dev/null; \
	fi

# The native client library and its examples (a cold build of zenoh takes several minutes on 2 cores;
# later builds reuse $(CARGO_TARGET_DIR)).
native: system-deps
	@if [ ! -x "$(CARGO)" ]; then \
		echo "cargo is not installed: install Rust with rustup, then run make setup again" >&2; exit 1; \
	fi
	cd $(NATIVE) && nice -n 5 $(CARGO) build --release --locked --lib --examples

# Regenerate clients/native/include/cocarry.h from src/ffi.rs (cbindgen); commit the result.
native-header: system-deps
	cd $(NATIVE) && COCARRY_UPDATE_HEADER=1 $(CARGO) build --release --locked --lib

setup: $(STAMP) system-deps native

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
