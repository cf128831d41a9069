#!/usr/bin/env bash
# Runs the fuzz targets with libFuzzer + AddressSanitizer (cargo-fuzz), each for FUZZ_SECONDS
# (default 1800: the second reliability round's 30 minutes per target) or RUNS executions,
# whichever comes first, from the committed seeds in fuzz/seeds/<target> and the committed,
# minimised corpus of earlier runs in fuzz/corpora/<target> (fuzz/minimise.sh makes it) into
# a working corpus in fuzz/corpus/<target> (ignored). Crashers land in fuzz/artifacts/<target>; each
# one found becomes a file in fuzz/regressions/<target>, replayed by `cargo test`
# (tests/integration/fuzz_regressions.rs). Inputs may be as large as the real files they start from
# (1 MiB for images, frames and OIP bodies; 4 KiB for intent text).
#
#   fuzz/run.sh [target...]   targets: image raw_frame oip_request http_request grpc_request intent_text
#                                     repository_request
#   FUZZ_SECONDS=300 fuzz/run.sh image
#
# cargo-fuzz needs nightly flags (-Zsanitizer); RUSTC_BOOTSTRAP=1 lets the stable toolchain
# accept them.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-100000000}
TIME=${FUZZ_SECONDS:-1800}
targets=("$@"); [[ ${#targets[@]} -gt 0 ]] || targets=(image raw_frame oip_request http_request grpc_request intent_text repository_request)
command -v cargo-fuzz >/dev/null || cargo install --locked cargo-fuzz
export RUSTC_BOOTSTRAP=1
./scripts/setup-build.sh
./scripts/setup-ort.sh >/dev/null
for t in "${targets[@]}"; do
  mkdir -p "fuzz/corpus/$t" "fuzz/corpora/$t"
  max_len=65536
  [[ $t == image || $t == raw_frame || $t == oip_request ]] && max_len=1048576
  # The server refuses a text over --max-text-bytes (512) before tokenizing; 4 KiB covers
  # that limit raised eightfold, and keeps the tokenizer target from spending its time on
  # 64 KiB texts no request can carry.
  [[ $t == intent_text ]] && max_len=4096
  # rss/malloc limits turn a run-away allocation into a reported failure.
  cargo fuzz run -O "$t" "fuzz/corpus/$t" "fuzz/seeds/$t" "fuzz/corpora/$t" -- \
    -runs="$RUNS" -max_total_time="$TIME" -rss_limit_mb=2048 -malloc_limit_mb=512 -max_len=$max_len -timeout=10 \
    -print_final_stats=1 2>&1 | tee "fuzz/last-$t.log" | grep -E "INITED|^#[0-9]+.*(DONE|pulse)|stat::|ERROR|panicked" || true
done
