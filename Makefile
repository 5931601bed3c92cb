PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test test-slow demo bench lint clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest
	$(BIN)/python -m pytest --nbmake -q notebooks

test-slow: $(STAMP)
	$(BIN)/python -m pytest -m slow

demo: $(STAMP)
	$(BIN)/dbsynth run --out demo_out --force

bench: $(STAMP)
	$(BIN)/python benchmarks/certify_scaling.py
	$(BIN)/python benchmarks/vehicle.py

lint: $(STAMP)
	$(BIN)/ruff check designer abstraction tests benchmarks

clean:
	rm -rf $(VENV) demo_out .pytest_cache
