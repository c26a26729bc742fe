# The README's two commands: `make run` (main job on the shipped default) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: run test test-fast lint typecheck bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/atugv demo configs/scenarios/door.toml

lint: $(STAMP)
	$(VENV)/bin/ruff check .

typecheck: $(STAMP)
	$(VENV)/bin/mypy

test: lint typecheck
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) bench/plan_bench.py
	$(PY) bench/verify_bench.py
	$(PY) bench/runtime_bench.py
	$(PY) bench/codec_bench.py
	$(PY) bench/serial_line_bench.py
	$(PY) bench/scaling_bench.py
	$(PY) bench/map_bench.py

clean:
	rm -rf $(VENV) runs .pytest_cache
