#!/usr/bin/env bash
# Runs the fuzz targets of tests/fuzz with cargo fuzz (nightly toolchain, `cargo install
# cargo-fuzz`): `scripts/fuzz.sh [RUNS] [TARGET...]`, RUNS executions each (default 10M), all
# targets by default, starting from tests/fuzz/seeds/TARGET. New inputs that reach new code go
# into tests/fuzz/corpus/TARGET, minimised at the end (`cargo fuzz cmin`) and committed; the
# suite replays seeds and corpus on stable (tests/fuzz/tests/corpus.rs).
#
# Built without a sanitizer (-s none): the targets' unsafe code is the matmul kernel, whose
# bounds the tests check, and AddressSanitizer would also instrument libhdf5 and MuJoCo, which are
# not ours to fix. With debug assertions (-a), so an integer overflow is a finding.
# FUZZ_MAX_SECONDS=N stops each target after N seconds instead (the file-backed targets, dataset
# and checkpoint, run some 10^3 inputs per second): the log then says how many runs it made.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
runs=${1:-10000000}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(frame cluster_model weights dataset checkpoint)
scripts/setup-deps.sh
# The frame limit (proto::wire::MAX_FRAME, 64 MiB) plus the decoder's working space: an
# allocation past this is a finding.
rss_mb=512
for t in "${targets[@]}"; do
  echo "== $t: $runs runs"
  mkdir -p "tests/fuzz/corpus/$t"
  cargo +nightly fuzz run --fuzz-dir tests/fuzz -s none -a -O "$t" "tests/fuzz/corpus/$t" "tests/fuzz/seeds/$t" -- \
    -runs="$runs" -max_total_time="${FUZZ_MAX_SECONDS:-0}" -rss_limit_mb=$rss_mb -malloc_limit_mb=$rss_mb -timeout=30 -print_final_stats=1 2>&1 |
    tee "target/fuzz-$t.log" | grep -E "^(#[0-9]+ +DONE|stat::|==[0-9]+== ERROR|SUMMARY|Done)" || true
  grep -qE "^Done [0-9]+ runs" "target/fuzz-$t.log" || { echo "$t stopped early (a finding?): see target/fuzz-$t.log" >&2; exit 1; }
  [ -n "${FUZZ_MAX_SECONDS:-}" ] || grep -q "^Done $runs runs" "target/fuzz-$t.log" || { echo "$t did not make its $runs runs" >&2; exit 1; }
  cargo +nightly fuzz cmin --fuzz-dir tests/fuzz -s none -a -O "$t" "tests/fuzz/corpus/$t" > "target/fuzz-$t-cmin.log" 2>&1
done
