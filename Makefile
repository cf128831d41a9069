# sea-serve: the two commands of the README, and the steps behind them.
#   make serve   serve models/sea-tiny on :8080 (HTTP)
#   make test    every test (Rust and Python); what CI runs
SHELL := /bin/bash
PY := .venv/bin/python
CARGO_ARGS ?=

.PHONY: serve test test-rust test-dist test-python lint deny deny-advisories fuzz load setup-ort setup-venv model clean

serve: setup-ort
	cargo run $(CARGO_ARGS) --bin sea-serve -- serve

test: setup-ort setup-venv lint deny test-rust test-dist test-python

setup-ort:
	./scripts/setup-ort.sh

setup-venv:
	./scripts/setup-venv.sh

lint: setup-venv
	cargo fmt --all -- --check
	cargo clippy --all-targets -- -D warnings
	.venv/bin/hadolint Dockerfile

# Supply chain: licences, banned crates, sources (offline). cargo-deny is installed if missing.
deny:
	command -v cargo-deny >/dev/null || cargo install --locked cargo-deny
	cargo deny check --hide-inclusion-graph licenses bans sources

# RustSec advisories: needs github.com (the advisory database); not reachable on our CI.
deny-advisories:
	command -v cargo-deny >/dev/null || cargo install --locked cargo-deny
	cargo deny check advisories

# libFuzzer runs of every fuzz target (2 M executions each; see fuzz/run.sh). Not in `test`.
fuzz: setup-ort
	./fuzz/run.sh

# Overload, soak (10 min) and graceful-shutdown tests (see tests/load/run.sh). Not in `test`.
load: setup-ort
	./tests/load/run.sh

test-rust: setup-ort
	cargo test $(CARGO_ARGS)

# The container image's build script, outside Docker (debug profile: the test build), and a
# smoke run of its output as the image runs it.
# (Outside the checkout, so nothing finds the repository's .ort/ by accident.)
test-dist: setup-ort
	PROFILE=dev DIST=/tmp/sea-serve-dist ./scripts/build-dist.sh
	DIST=/tmp/sea-serve-dist ./scripts/smoke-dist.sh

test-python: setup-venv
	cd models && ../$(PY) -m pytest -q

# Rebuild models/sea-tiny from scratch (synthetic data → train → eval → export); ~20 min on 2 cores.
model: setup-venv
	./scripts/build-sea-tiny.sh

clean:
	cargo clean
	rm -rf .venv .ort models/build models/data
