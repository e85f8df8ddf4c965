# The project's gates: `make lint` and `make test` run what .ci/run runs (and pre-commit, on
# each commit). Run them inside the virtual environment that has the package installed
# (`pip install ".[test,lint]"`).

.PHONY: all lint lint-rust lint-python test test-rust test-python

all: lint test

lint: lint-rust lint-python

lint-rust:
	cargo fmt --check
	cargo clippy --all-targets --features python -- -D warnings

lint-python:
	ruff check .
	ruff format --check .
	python -m mypy
	python -m mypy.stubtest ilqg_rs._core --allowlist .mypy-stubtest-allowlist

test: test-rust test-python

test-rust:
	cargo test --features python

# The README's test command (without the install step): the default suite, slow studies deselected.
test-python:
	python -m pytest
