# Two entry points for a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
DEMO_OUT ?= demo-out

.PHONY: demo test lint typecheck pytest clean venv

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,ray]'
	$(PY) -m compileall -q dustdata  # the bytecode a wheel install writes: no command compiles it each run
	touch $@

venv: $(VENV)/.installed

demo: $(VENV)/.installed
	$(PY) -m dustdata.demo --out $(DEMO_OUT)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check dustdata tests benchmarks
	$(VENV)/bin/ruff format --check dustdata tests benchmarks
	$(VENV)/bin/lint-imports

typecheck: $(VENV)/.installed
	$(VENV)/bin/mypy

# pytest exits 5 when it collected nothing: that is a failure, not a pass.
pytest: $(VENV)/.installed
	$(VENV)/bin/pytest; status=$$?; \
	if [ $$status -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$status

test: lint typecheck pytest

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .mypy_cache .ruff_cache
