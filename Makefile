# On a fresh machine `make demo` and `make test` do everything: create .venv, install, run.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test fuzz install bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/ctbench run --program multiline --distortion linear:x:1.0 --out demo-output --force

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -n 2 tests

# the property tests of the readers and the option parsers at 10,000 examples in all (tests/conftest.py)
fuzz: $(STAMP)
	$(BIN)/python -m pytest tests -m fuzz --hypothesis-profile=fuzz

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) demo-output
