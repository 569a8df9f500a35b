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
# FUZZ_FORK=1 runs libFuzzer's fork mode, which goes on past a crash: for `dataset`, whose inputs
# can segfault Debian's libhdf5 itself. Each crash it keeps is then replayed alone and must be a
# signal inside libhdf5 under gdb, or, if it does not crash alone, an error in libhdf5 under
# valgrind (those go to target/fuzz-$t-libhdf5/); a panic or a crash in any other
# code is a finding, and the script fails. FUZZ_JOBS=N (fork mode only, default 1) runs N
# children at once, one per free core. To stop a fork-mode run early, send SIGINT to the fuzzer
# alone (pkill -INT -f 'release/dataset -'): the script still replays its crashes, prints its
# executions and minimises the corpus, then fails for the runs it did not make.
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
fork=()
# Fork mode would also pass over timeouts and out-of-memory inputs by default: those are findings.
[ -z "${FUZZ_FORK:-}" ] || fork=(-fork="${FUZZ_JOBS:-1}" -ignore_crashes=1 -ignore_timeouts=0 -ignore_ooms=0)
[ -z "${FUZZ_FORK:-}" ] || { command -v gdb && command -v valgrind; } > /dev/null || { echo "FUZZ_FORK needs gdb and valgrind to tell libhdf5's crashes from findings (apt-get install gdb valgrind)" >&2; exit 1; }
# A fork-mode child can hang for good: when glibc finds libhdf5's heap corrupt it aborts, and
# libFuzzer's crash handler then waits on malloc's lock, which the aborting call holds (seen in
# session 24). The parent would wait on that child forever. So a child whose log says it got a
# deadly signal and that is still alive 20 s later is killed, its log kept in
# target/fuzz-$t-stuck/ (the input is lost: the handler never wrote it), and counted below.
watchdog() {
  local t=$1 pid log
  declare -A seen
  while sleep 10; do
    for pid in $(pgrep -f "release/$t .*-stop_file=" || true); do
      log=$(readlink "/proc/$pid/fd/1" 2> /dev/null) || continue
      grep -q "deadly signal" "$log" 2> /dev/null || continue
      if [ -n "${seen[$pid]:-}" ] && [ $(( $(date +%s) - seen[$pid] )) -ge 20 ]; then
        cp "$log" "target/fuzz-$t-stuck/$pid.log" 2> /dev/null || true
        kill -9 "$pid" 2> /dev/null || true
      else
        seen[$pid]=${seen[$pid]:-$(date +%s)}
      fi
    done
  done
}
for t in "${targets[@]}"; do
  echo "== $t: $runs runs${fork:+ (fork mode)}"
  mkdir -p "tests/fuzz/corpus/$t" "tests/fuzz/artifacts/$t" "target/fuzz-$t-stuck"
  stamp=$(mktemp)
  dog=
  if [ ${#fork[@]} -gt 0 ]; then
    watchdog "$t" &
    dog=$!
  fi
  cargo +nightly fuzz run --fuzz-dir tests/fuzz -s none -a -O "$t" "tests/fuzz/corpus/$t" "tests/fuzz/seeds/$t" -- \
    -runs="$runs" -max_total_time="${FUZZ_MAX_SECONDS:-0}" -rss_limit_mb=$rss_mb -malloc_limit_mb=$rss_mb -timeout=30 -print_final_stats=1 "${fork[@]}" 2>&1 |
    tee "target/fuzz-$t.log" | grep -E "^(#[0-9]+ +(DONE|pulse)|#[0-9]+: |stat::|==[0-9]+== ERROR|SUMMARY|Done|INFO: fuzzed for|INFO: exiting)" || true
  [ -z "$dog" ] || kill "$dog" 2> /dev/null || true
  if [ ${#fork[@]} -eq 0 ]; then
    grep -qE "^Done [0-9]+ runs" "target/fuzz-$t.log" || { echo "$t stopped early (a finding?): see target/fuzz-$t.log" >&2; exit 1; }
    [ -n "${FUZZ_MAX_SECONDS:-}" ] || grep -q "^Done $runs runs" "target/fuzz-$t.log" || { echo "$t did not make its $runs runs" >&2; exit 1; }
  else
    # Fork mode's status lines count every child's executions: the last one is the run's total,
    # also when it was stopped (SIGINT to the fuzzer, which then still has its crashes checked).
    made=$(sed -n 's/^#\([0-9]*\): cov:.*/\1/p' "target/fuzz-$t.log" | tail -1)
    echo "$t: ${made:-no} executions"
    mkdir -p "target/fuzz-$t-libhdf5"
    for f in $(find "tests/fuzz/artifacts/$t" -type f -newer "$stamp"); do
      # Without a sanitizer libFuzzer prints no stack; gdb's names where the signal hit. The
      # innermost frame outside libc must be libhdf5's. The index cache saves a third of each
      # replay's time (the binary's symbols are read once). Where gdb finds glibc's debug info, its
      # frames name glibc's own relative sources ("./malloc/malloc.c", "../sysdeps/…") instead of
      # libc.so: both are glibc (seen on a fresh VM, where glibc's abort in libhdf5's malloc was
      # otherwise taken for a finding).
      out=$(timeout 120 gdb -batch -iex "set index-cache enabled on" -ex run -ex bt --args target/x86_64-unknown-linux-gnu/release/"$t" "$f" 2>&1 || true)
      first=$(grep -E "^#[0-9]+ " <<<"$out" | grep -v -E "libc\.so|sysdeps|memcpy|memmove| at \.\.?/[a-z_]+/[A-Za-z0-9_.-]+\.c:" | head -1)
      # A fork child runs many inputs in one process, and libhdf5's corruption of the heap may
      # only bring it down on a later one: replayed alone the input then exits normally. Valgrind
      # still sees the bad access; the innermost frame of its first error outside valgrind and
      # libc must be libhdf5's. An input that valgrind finds clean stays a finding.
      if ! grep -q "^#0 " <<<"$out" && ! grep -q "panicked at" <<<"$out"; then
        out=$(timeout 600 valgrind -q --num-callers=40 target/x86_64-unknown-linux-gnu/release/"$t" "$f" 2>&1 || true)
        first=$(grep -E "^==[0-9]+== +(at|by) 0x" <<<"$out" | grep -v -E "vgpreload|vg_replace|libc\.so|memcpy|memmove" | head -1)
      fi
      if grep -q "panicked at" <<<"$out" || ! grep -q "libhdf5" <<<"$first"; then
        echo "$t: $f is a finding, not a libhdf5 crash:" >&2; tail -30 <<<"$out" >&2; exit 1
      fi
      mv "$f" "target/fuzz-$t-libhdf5/"
    done
    echo "$t: $(ls "target/fuzz-$t-libhdf5" | wc -l) inputs crash libhdf5 itself (kept in target/fuzz-$t-libhdf5/)"
    # A hung child is only libhdf5's if glibc said the heap was corrupt before the signal: a
    # panic of ours aborts with a sound heap, and its handler writes the input and exits.
    for log in target/fuzz-$t-stuck/*.log; do
      [ -e "$log" ] && [ "$log" -nt "$stamp" ] || continue
      grep -qE "^(malloc|free|realloc|double free|corrupted)" "$log" || { echo "$t: a hung child without glibc's heap message: $log" >&2; exit 1; }
    done
    echo "$t: $(find "target/fuzz-$t-stuck" -name '*.log' -newer "$stamp" | wc -l) children hung after glibc found the heap corrupt (killed; logs in target/fuzz-$t-stuck/)"
    [ -n "${FUZZ_MAX_SECONDS:-}" ] || [ "${made:-0}" -ge "$runs" ] || { echo "$t did not make its $runs runs (${made:-no count}): see target/fuzz-$t.log" >&2; cmin_then_fail=1; }
  fi
  rm -f "$stamp"
  cargo +nightly fuzz cmin --fuzz-dir tests/fuzz -s none -a -O "$t" "tests/fuzz/corpus/$t" > "target/fuzz-$t-cmin.log" 2>&1
  [ -z "${cmin_then_fail:-}" ] || exit 1
done
