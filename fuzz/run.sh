#!/usr/bin/env bash
# Runs the fuzz targets with libFuzzer + AddressSanitizer (cargo-fuzz), each for RUNS
# executions (default 2,000,000), from the committed seeds in fuzz/seeds/<target> into a
# working corpus in fuzz/corpus/<target> (ignored). Crashers land in fuzz/artifacts/<target>;
# each one found becomes a file in fuzz/regressions/<target>, replayed by `cargo test`
# (tests/fuzz_regressions.rs).
#
#   fuzz/run.sh [target...]        targets: image http_request grpc_request (default: all)
#
# cargo-fuzz needs nightly flags (-Zsanitizer); RUSTC_BOOTSTRAP=1 lets the stable toolchain
# accept them.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-2000000}
targets=("$@"); [[ ${#targets[@]} -gt 0 ]] || targets=(image http_request grpc_request)
command -v cargo-fuzz >/dev/null || cargo install --locked cargo-fuzz
export RUSTC_BOOTSTRAP=1
./scripts/setup-ort.sh >/dev/null
for t in "${targets[@]}"; do
  mkdir -p "fuzz/corpus/$t"
  # rss/malloc limits turn a run-away allocation into a reported failure.
  cargo fuzz run -O "$t" "fuzz/corpus/$t" "fuzz/seeds/$t" -- \
    -runs="$RUNS" -rss_limit_mb=2048 -malloc_limit_mb=512 -max_len=65536 -timeout=10 \
    -print_final_stats=1 2>&1 | tee "fuzz/last-$t.log" | grep -E "^#[0-9]+.*(DONE|pulse)|stat::|ERROR|panicked" || true
done
