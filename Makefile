# uavguide: every target bootstraps .venv first (scripts/bootstrap.sh is idempotent).
PY := .venv/bin/python
UAV := .venv/bin/uavguide
WORLD ?= world1

.PHONY: bootstrap demo test bench lint clean

bootstrap:
	@bash scripts/bootstrap.sh

demo: bootstrap
	$(UAV) mission --world $(WORLD) --out runs/demo

test: bootstrap
	$(PY) -m pytest -n 2 tests

bench: bootstrap
	$(PY) -m benchmarks.run --out docs/BENCHMARKS.md

lint: bootstrap
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

clean:
	rm -rf runs .pytest_cache .ruff_cache
