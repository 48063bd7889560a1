# The README's two commands are `make serve` and `make test`; both create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: chromium xr-emulator serve test lint typecheck bench simulate clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,bench]'
	touch $(STAMP)

serve: $(STAMP)
	$(BIN)/wand-teleop serve

# The browser tests need Debian's Chromium; install it once when it is missing (as root).
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium for the browser tests"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver; }

# The pointer page's WebXR test loads an emulated XR runtime (npm's iwer, pinned by its lock).
XR_EMULATOR := tests/browser/xr/node_modules/iwer/build/iwer.min.js
$(XR_EMULATOR): tests/browser/xr/package-lock.json
	@command -v npm >/dev/null 2>&1 || { \
	  echo "installing Debian's npm for the WebXR test's emulator"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq npm; }
	npm ci --prefix tests/browser/xr --no-audit --no-fund
xr-emulator: $(XR_EMULATOR)

test: $(STAMP) chromium $(XR_EMULATOR)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/python benchmarks/servo.py
	$(BIN)/python benchmarks/study.py
	$(BIN)/python benchmarks/ingest.py
	$(BIN)/python benchmarks/ingest.py --viewer
	$(BIN)/python benchmarks/load.py
	$(BIN)/python benchmarks/natnet_input.py
	$(BIN)/python benchmarks/bad_input.py
	$(BIN)/python benchmarks/report.py

simulate: $(STAMP)
	$(BIN)/wand-teleop simulate --participants 20 --seed 1 --db data/study.sqlite

clean:
	rm -rf $(VENV) build *.egg-info
