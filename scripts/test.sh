#!/usr/bin/env bash
# The whole test suite, from a fresh clone: installs MuJoCo, the model XMLs, libhdf5 and the
# Python oracle (scripts/setup-deps.sh --oracle), then runs every Rust test, the oracle-parity
# tests included, and ends with one "N passed, N failed" line over all of them.
# Tests build in release: the suite is numeric (physics, SAC updates) and shares one build with
# the binaries the README's training command runs.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
scripts/setup-deps.sh --oracle
# Formatting first: it takes a second, and rustfmt.toml is the house style.
cargo fmt --all -- --check || { echo "cargo fmt --all would reformat the files above" >&2; exit 1; }
# The build the training command shares (scripts/build.sh), then the tests on it.
scripts/build.sh
log=$(mktemp)
set +e
cargo test --workspace --release --locked --no-fail-fast "$@" 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
set -e
passed=$(awk '/^test result:/ { for (i = 1; i < NF; i++) if ($(i + 1) ~ /^passed/) s += $i } END { print s + 0 }' "$log")
failed=$(awk '/^test result:/ { for (i = 1; i < NF; i++) if ($(i + 1) ~ /^failed/) s += $i } END { print s + 0 }' "$log")
rm -f "$log"
if [ "${passed:-0}" -eq 0 ]; then
  echo "no test ran" >&2
  exit 1
fi
echo "${passed} passed, ${failed:-0} failed"
# The one CPU-dependent path a test cannot reach everywhere: say so rather than count it passed.
grep -qw avx512f /proc/cpuinfo ||
  echo "this CPU has no AVX-512: proto's direct::tests::the_avx512_tile_gives_the_avx2_tiles_bits could not run its AVX-512 tile (an AVX-512 machine checks it)"
exit "$status"
