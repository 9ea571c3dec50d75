# HumanLike: `make run` brings the product up, `make test` runs the whole suite.
# Both honour the HUMANLIKE_* variables (see README.md), e.g. `HUMANLIKE_PORT=9000 make run`.

PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
CHROMIUM := /usr/bin/chromium
NGINX := /usr/sbin/nginx
# The suite runs on two processes (pytest-xdist; tests marked with one xdist_group share a
# process); `make test PYTEST_ARGS=` runs it on one.
PYTEST_ARGS ?= -n 2 --dist loadgroup

.PHONY: run test lint format chromium nginx axe mutate

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip

# Stamp files: reinstall only when pyproject.toml changes.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -e .
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -e '.[dev]'
	touch $@ $(VENV)/.installed

run: $(VENV)/.installed
	$(BIN)/humanlike run

chromium:
	@if [ ! -x $(CHROMIUM) ]; then \
		if [ "$$(id -u)" = 0 ]; then \
			apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y chromium; \
		else \
			echo "$(CHROMIUM) is missing and this is not root: install Debian's chromium" \
				"(apt-get install chromium); the browser tests fail without it." >&2; \
		fi; \
	fi

# nginx: the reverse proxy of `humanlike run --web-processes N` (tests/test_scaling.py runs it).
nginx:
	@if [ ! -x $(NGINX) ]; then \
		if [ "$$(id -u)" = 0 ]; then \
			apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y nginx; \
		else \
			echo "$(NGINX) is missing and this is not root: install Debian's nginx" \
				"(apt-get install nginx); the scaling tests fail without it." >&2; \
		fi; \
	fi

# axe-core, the accessibility checks of the browser tests (tests/axe_support.py): the version
# pinned in tests/axe/package-lock.json, installed by npm (Debian's, installed when missing and
# root) into tests/axe/node_modules.
AXE := tests/axe/node_modules/axe-core/axe.min.js
axe: $(AXE)

$(AXE): tests/axe/package.json tests/axe/package-lock.json
	@if ! command -v npm >/dev/null; then \
		if [ "$$(id -u)" = 0 ]; then \
			apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y npm; \
		else \
			echo "npm is missing and this is not root: install Debian's npm" \
				"(apt-get install npm); the accessibility checks fail without axe-core." >&2; \
		fi; \
	fi
	@if command -v npm >/dev/null; then \
		npm ci --prefix tests/axe --no-audit --no-fund && touch $@; \
	fi

test: $(VENV)/.installed-dev chromium nginx axe
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# ruff for lint and format, mypy for the annotations (its settings: pyproject.toml [tool.mypy]).
lint: $(VENV)/.installed-dev
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: $(VENV)/.installed-dev
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# Mutation testing of the modules where a silent bug costs data or trust (docs/mutation.md); not
# part of `make test` or .ci/run: it takes tens of minutes. `make mutate MUTATE_GROUPS=auth` runs
# some groups of pyproject.toml's [tool.humanlike.mutation]; the summary: build/mutation/summary.md.
mutate: $(VENV)/.installed-dev
	nice -n 10 $(BIN)/python tools/mutate.py $(MUTATE_ARGS) $(MUTATE_GROUPS)
