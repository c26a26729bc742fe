# The README's two commands: `make run` (main job on the shipped default) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: run test bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/atugv demo configs/scenarios/door.toml

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/plan_bench.py
	$(PY) bench/verify_bench.py
	$(PY) bench/runtime_bench.py
	$(PY) bench/codec_bench.py

clean:
	rm -rf $(VENV) runs .pytest_cache
