# HumanLike: `make run` brings the product up, `make test` runs the whole suite.
# Both honour the HUMANLIKE_* variables (see README.md), e.g. `HUMANLIKE_PORT=9000 make run`.

PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
CHROMIUM := /usr/bin/chromium
NGINX := /usr/sbin/nginx
NPM := /usr/bin/npm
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

# $(call debian,PATH,PACKAGE,WHAT NEEDS IT): Debian's PACKAGE installed when PATH is missing and
# this is root; else a line saying what fails without it.
define debian
	@if [ ! -x $(1) ]; then \
		if [ "$$(id -u)" = 0 ]; then \
			apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y $(2); \
		else \
			echo "$(1) is missing and this is not root: install Debian's $(2)" \
				"(apt-get install $(2)); $(3) fail without it." >&2; \
		fi; \
	fi
endef

chromium:
	$(call debian,$(CHROMIUM),chromium,the browser tests)

# nginx: the reverse proxy of `humanlike run --web-processes N` (tests/test_scaling.py runs it).
nginx:
	$(call debian,$(NGINX),nginx,the scaling tests)

# axe-core, the accessibility checks of the browser tests (tests/axe_support.py): the version
# pinned in tests/axe/package-lock.json, installed by npm (Debian's, installed when missing and
# root) into tests/axe/node_modules.
AXE := tests/axe/node_modules/axe-core/axe.min.js
axe: $(AXE)

$(AXE): tests/axe/package.json tests/axe/package-lock.json
	$(call debian,$(NPM),npm,the accessibility checks (axe-core))
	@if [ -x $(NPM) ]; then $(NPM) ci --prefix tests/axe --no-audit --no-fund && touch $@; fi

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
