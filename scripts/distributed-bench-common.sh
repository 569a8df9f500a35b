# Sourced by the distributed benchmarks (bench-distributed.sh, bench-pixels-wire.sh): the
# suite's build, results/distributed/, a scratch folder and child processes cleaned up at exit,
# and a reader of the processes' Prometheus metrics.
scripts/build.sh   # the suite's build, shared by every script
bin=target/release
out=results/distributed
mkdir -p "$out"
tmp=$(mktemp -d)
trap 'pkill -P $$ 2>/dev/null || true; rm -rf "$tmp"' EXIT

metric() { # port name → summed value
  curl -s "127.0.0.1:$1/metrics" | awk -v n="$2" '$1 == n || index($1, n "{") == 1 { s += $2 } END { printf "%.6f\n", s + 0 }'
}
