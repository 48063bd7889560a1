# The README's two commands are `make serve` and `make test`; both create .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The control tick's modules, compiled with mypyc, and the servo's C kernel (robot/native.py
# lists them): the dependencies are installed first without compiling, then this compiles
# (once), and again after an edit to one of them, before serve, test, bench and simulate.
COMPILED_STAMP := $(VENV)/.compiled
COMPILED_SOURCES := $(shell $(PYTHON) -c "import runpy; n = runpy.run_path('robot/native.py'); print(' '.join(str(n['source_path'](m)) for m in n['COMPILED'] + n['C_KERNELS']))")

.PHONY: build chromium serve test lint typecheck bench simulate clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	WAND_TELEOP_PURE_PYTHON=1 $(BIN)/python -m pip install --quiet -e '.[dev,bench]'
	touch $(STAMP)

$(COMPILED_STAMP): $(COMPILED_SOURCES) robot/native.py setup.py | $(STAMP)
	@echo "compiling the control tick's modules (mypyc, about a minute)"
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(COMPILED_STAMP)

build: $(COMPILED_STAMP)

serve: $(COMPILED_STAMP)
	$(BIN)/wand-teleop serve

# The browser tests need Debian's Chromium; install it once when it is missing (as root).
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium for the browser tests"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver; }

test: $(COMPILED_STAMP) chromium
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

bench: $(COMPILED_STAMP)
	$(BIN)/python benchmarks/servo.py
	$(BIN)/python benchmarks/study.py
	$(BIN)/python benchmarks/ingest.py
	$(BIN)/python benchmarks/ingest.py --viewer
	$(BIN)/python benchmarks/report.py

simulate: $(COMPILED_STAMP)
	$(BIN)/wand-teleop simulate --participants 20 --seed 1 --db data/study.sqlite

clean:
	rm -rf $(VENV) build *.egg-info *.so app/*.so robot/*.so
