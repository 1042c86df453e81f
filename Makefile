# Quick start targets: `make demo` and `make test` create .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml tests/foreign/package-lock.json
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	# the foreign-reader test's node packages (tests/foreign); skipped without npm
	if command -v npm >/dev/null 2>&1; then \
		npm ci --prefix tests/foreign --no-audit --no-fund --loglevel=error; \
	else echo "npm not found: tests/test_logs.py's foreign-reader test will be skipped"; fi
	@echo "compiling the numba kernels once (about a minute; later runs load them from the cache)"
	$(BIN)/python -m tfvs_cli.pipeline.warmup
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/tfvs demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py

clean:
	rm -rf $(VENV) runs .pytest_cache
