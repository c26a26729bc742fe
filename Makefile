# The README's two commands: `make run` (main job on the shipped default) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# ESP32-C3 MicroPython stubs for the firmware's type check, in a folder of their own (installed
# into site-packages they would shadow the standard library)
C3_STUBS := $(VENV)/c3-stubs
C3_STUBS_PIN := micropython-esp32-esp32_generic_c3-stubs==1.29.0.post1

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

$(C3_STUBS)/.stamp: Makefile | $(STAMP)
	rm -rf $(C3_STUBS)
	$(PY) -m pip install -q --target $(C3_STUBS) $(C3_STUBS_PIN)
	touch $@

typecheck: $(STAMP) $(C3_STUBS)/.stamp
	$(VENV)/bin/mypy
	cd firmware/esp32c3 && MYPYPATH=$(abspath $(C3_STUBS)) $(abspath $(VENV))/bin/mypy --config-file ../mypy-c3.ini --cache-dir $(abspath $(VENV))/.mypy-c3-cache *.py

# the suite in two runs: what does not depend on real-time scheduling on both cores (pytest-xdist),
# then the `realtime` tier alone, one test at a time, as it has always run
test: lint typecheck
	$(PY) -m pytest -q -n 2 -m "not realtime" --durations=15
	$(PY) -m pytest -q -m realtime --durations=15

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) bench/plan_bench.py
	$(PY) bench/verify_bench.py
	$(PY) bench/scale_bench.py
	$(PY) bench/runtime_bench.py
	$(PY) bench/codec_bench.py
	$(PY) bench/serial_line_bench.py
	$(PY) bench/scaling_bench.py
	$(PY) bench/map_bench.py
	$(PY) bench/drake_bench.py
	$(PY) bench/firmware_bench.py
	$(PY) bench/firmware_accuracy_bench.py
	$(PY) bench/abort_bench.py

clean:
	rm -rf $(VENV) runs .pytest_cache
