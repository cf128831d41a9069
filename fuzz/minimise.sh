#!/usr/bin/env bash
# Minimises what fuzzing found into the committed corpus fuzz/corpora/<target>: from the
# inputs of fuzz/corpora/<target> (committed) and fuzz/corpus/<target> (fuzz/run.sh's working
# corpus, ignored) under 16 KiB, libFuzzer's -merge=1 keeps, smallest first, only those that
# add coverage beyond the seeds (fuzz/seeds/<target>, replayed anyway). Larger inputs are
# left out: for the image target they are mutated photographs of up to 1 MiB, which would
# add ~100 MB to the repository for the last ~9 % of edges (docs/reliability.md); the seeds
# carry the real-size paths. `cargo test` replays every file kept (tests/integration/fuzz_regressions.rs)
# and fuzz/run.sh starts from them.
#
#   fuzz/minimise.sh [target...]   (default: every target with a working corpus)
set -euo pipefail
cd "$(dirname "$0")/.."
MAX_BYTES=16384
targets=("$@")
if [[ ${#targets[@]} -eq 0 ]]; then
  for d in fuzz/corpus/*/; do targets+=("$(basename "$d")"); done
fi
export RUSTC_BOOTSTRAP=1
for t in "${targets[@]}"; do
  stage=$(mktemp -d) out=$(mktemp -d)
  mkdir -p "fuzz/corpora/$t" "fuzz/corpus/$t"
  find "fuzz/corpora/$t" "fuzz/corpus/$t" -type f -size -${MAX_BYTES}c -exec cp -t "$stage" {} +
  cp fuzz/seeds/"$t"/* "$out"/
  max_len=65536  # as fuzz/run.sh: the seeds' whole length counts towards what they cover
  [[ $t == image || $t == raw_frame || $t == oip_request ]] && max_len=1048576
  cargo fuzz run -O "$t" "$out" "$stage" -- -merge=1 -max_len=$max_len -rss_limit_mb=2048 \
    -malloc_limit_mb=512 -timeout=10 2>&1 | grep -E "MERGE-OUTER: [0-9]+ new files" || true
  for f in fuzz/seeds/"$t"/*; do rm -f "$out/$(basename "$f")"; done
  rm -rf "fuzz/corpora/$t" "$stage"
  mv "$out" "fuzz/corpora/$t"
  chmod 755 "fuzz/corpora/$t"
  echo "$t: $(find "fuzz/corpora/$t" -type f | wc -l) inputs, $(du -sh "fuzz/corpora/$t" | cut -f1)"
done
