# sea-serve: the two commands of the README, and the steps behind them.
#   make serve   serve models/sea-tiny on :8080 (HTTP)
#   make test    every test (Rust and Python); what CI runs
SHELL := /bin/bash
PY := .venv/bin/python
CARGO_ARGS ?=

.PHONY: serve test test-rust test-python lint setup-ort setup-venv model clean

serve: setup-ort
	cargo run $(CARGO_ARGS) --bin sea-serve -- serve

test: setup-ort setup-venv lint test-rust test-python

setup-ort:
	./scripts/setup-ort.sh

setup-venv:
	./scripts/setup-venv.sh

lint:
	cargo fmt --all -- --check
	cargo clippy --all-targets -- -D warnings

test-rust: setup-ort
	cargo test $(CARGO_ARGS)

test-python: setup-venv
	cd models && ../$(PY) -m pytest -q

# Rebuild models/sea-tiny from scratch (synthetic data → train → eval → export); ~20 min on 2 cores.
model: setup-venv
	./scripts/build-sea-tiny.sh

clean:
	cargo clean
	rm -rf .venv .ort models/build models/data
