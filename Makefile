# `make run` and `make test` bootstrap everything from nothing; `make setup` only installs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
# chromium: the /ui page's browser test (tests/service/test_ui.py) and `reloc ui-shot`
DEBS    := libusb-1.0-0 libgomp1 redis-server chromium
UI      := service/ui

.PHONY: setup run test test-fast lint openapi openapi-check config results clean

setup: $(STAMP)

$(STAMP): pyproject.toml $(UI)/package-lock.json
	@missing=""; for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	@[ -x $(BIN)/python ] || $(PY) -m venv $(VENV)
	@if $(BIN)/python .ci/deps_ok.py dev train tools >/dev/null 2>&1; then \
	  echo "python dependencies already installed"; \
	else \
	  $(BIN)/pip install -q --upgrade pip && $(BIN)/pip install -q -e '.[dev,train,tools]'; \
	fi
	@# the page's JavaScript (three.js), pinned by the lock file, from the npm registry
	cd $(UI) && npm ci --no-audit --no-fund --loglevel=error
	@touch $(STAMP)

run: setup
	$(BIN)/reloc serve

# the whole suite, after the checks that take seconds
test: setup lint
	$(BIN)/python -m pytest tests

# the tests not marked slow: a few minutes
test-fast: setup lint
	$(BIN)/python -m pytest tests -m "not slow"

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports

config: setup
	$(BIN)/reloc config

# runs every evaluation and benchmark of docs/results.md and rewrites it (an hour or more;
# resumable: finished steps are kept under data/results/)
results: setup
	$(BIN)/reloc results

openapi: setup
	$(BIN)/reloc openapi --out openapi/openapi.json

openapi-check: setup
	$(BIN)/reloc openapi --check

clean:
	rm -rf $(VENV) .pytest_cache
