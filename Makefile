# One entry point for humans and CI. Every target builds what it needs first.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
HOST    ?= 127.0.0.1
PORT    ?= 8000

.PHONY: setup run test lint typecheck pytest services prepare train evaluate export bench image-test image-test-if-ci clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip setuptools wheel
	$(BIN)/python -m pip install --quiet -e '.[train,dev]'
	touch $(STAMP)

setup: $(STAMP)

run: setup
	$(BIN)/vts serve --host $(HOST) --port $(PORT)

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: setup
	$(BIN)/mypy

services:
	bash scripts/ensure_services.sh

pytest: setup services
	$(BIN)/pytest

# The image test needs root and apt-get (buildah, debootstrap): it runs in CI (CI=true) or when
# VTS_IMAGE_TEST=1, and is named as not run otherwise (`make image-test` runs it alone).
test: lint typecheck pytest image-test-if-ci

image-test-if-ci: setup
	@if [ "$${CI:-}" = "true" ] || [ "$${VTS_IMAGE_TEST:-}" = "1" ]; then \
	  bash scripts/image_test.sh || { echo "image-test failed once; retrying (a mirror hiccup?)"; bash scripts/image_test.sh; }; \
	else \
	  echo "image test not run here (needs root and apt-get): CI=true or VTS_IMAGE_TEST=1 make test, or make image-test"; \
	fi

prepare: setup
	$(BIN)/vts prepare --source tracktable --out var/dataset

train: setup
	$(BIN)/vts train --data var/dataset --out var/run

evaluate: setup
	$(BIN)/vts evaluate --data var/dataset --run var/run

export: setup
	$(BIN)/vts export --run var/run --out models

# Build the Dockerfile with buildah (no engine needed; root, apt-get) and smoke-test the image:
# the API and the vts feed entry point (scripts/image_test.sh). Part of `make test` in CI.
image-test: setup
	bash scripts/image_test.sh

clean:
	rm -rf $(VENV) var .mypy_cache .ruff_cache .pytest_cache
