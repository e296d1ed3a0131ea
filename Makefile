# `make run` and `make test` bootstrap everything from nothing; `make setup` only installs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEBS    := libusb-1.0-0 libgomp1 redis-server

.PHONY: setup run test test-fast openapi openapi-check train-tiny clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@missing=""; for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	@[ -x $(BIN)/python ] || $(PY) -m venv $(VENV)
	@if $(BIN)/python .ci/deps_ok.py dev train >/dev/null 2>&1; then \
	  echo "python dependencies already installed"; \
	else \
	  $(BIN)/pip install -q --upgrade pip && $(BIN)/pip install -q -e '.[dev,train]'; \
	fi
	@touch $(STAMP)

run: setup
	$(BIN)/reloc serve

test: setup
	$(BIN)/python -m pytest tests

openapi: setup
	$(BIN)/reloc openapi --out openapi/openapi.json

openapi-check: setup
	$(BIN)/reloc openapi --check

clean:
	rm -rf $(VENV) .pytest_cache
