# Two entry points (see README): `make run` starts the lab, `make test` runs every test.
# Both create .venv/ at the repo root on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: run test lint docs bench clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,docs,dev]'
	touch $@

run: $(VENV)/.installed
	bash scripts/install_gl.sh
	$(PY) -m app

# The suite on two workers, a test file each at a time (module fixtures are built once per file).
test: $(VENV)/.installed
	bash scripts/install_chromium.sh
	bash scripts/install_gl.sh
	$(VENV)/bin/ruff check projkin app
	$(VENV)/bin/ruff format --check projkin app
	$(VENV)/bin/mypy
	$(PY) -m pytest -q -n 2 --dist loadfile
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict -q

# Lint, format and type checks alone (make test runs them first).
lint: $(VENV)/.installed
	$(VENV)/bin/ruff check projkin app
	$(VENV)/bin/ruff format --check projkin app
	$(VENV)/bin/mypy

# The documentation site into build/site/ (a broken link or API reference fails it).
docs: $(VENV)/.installed
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict

bench: $(VENV)/.installed
	$(PY) benchmarks/bench_core.py
	$(PY) benchmarks/bench_app.py --quick
	$(PY) benchmarks/render.py --quick

clean:
	rm -rf $(VENV) build *.egg-info
