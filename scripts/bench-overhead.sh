#!/usr/bin/env bash
# End-to-end cost of selective sampling per env step: the same short hopper run (15k steps, 10k
# of them with updates) with plain SAC sampling and with each selection mode, timed by the CPU
# seconds the process used (user + sys), which other jobs on the machine do not inflate the way
# they inflate wall time. Usage: scripts/bench-overhead.sh [ENV] [STEPS]
# Appends to results/bench-overhead.csv (with the time and the load average, since other jobs
# still add some cache contention) and prints a markdown table.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
env=${1:-hopper-v3}; steps=${2:-15000}
scripts/setup-deps.sh
scripts/build.sh   # the suite's build, shared by every script
data="datasets/$env-expert"
[ -d "$data" ] || { echo "bench-overhead: $data is missing (an expert dataset is needed for the 112 ratio)" >&2; exit 1; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
common=(--env "$env" --steps "$steps" --seed 1 --threads 1 --eval-every 0 --eval-episodes 1 --checkpoint-every 0 --log-every 5000)
declare -A modes=(
  [sac]=""
  [ss-112-softmax]="--exploration softmax --ratio 112 --expert-dataset $data"
  [ss-112-argmax-group]="--exploration argmax-group --ratio 112 --expert-dataset $data"
  [argmax-q]="--exploration argmax-q"
)
mkdir -p results
out=results/bench-overhead.csv
[ -f "$out" ] || echo "date,load1,env,steps,mode,cpu_s,cpu_ms_per_step,overhead_vs_sac" > "$out"
printf '| mode | CPU s (%s steps) | ms / step | vs SAC |\n|---|---|---|---|\n' "$steps"
base=""
for mode in sac ss-112-softmax ss-112-argmax-group argmax-q; do
  # shellcheck disable=SC2086
  /usr/bin/time -f "%U %S" -o "$tmp/$mode.time" target/release/learner train "${common[@]}" ${modes[$mode]} \
    --out "$tmp/$mode" > "$tmp/$mode.log" 2>&1 || { echo "bench-overhead: $mode failed, see below" >&2; tail "$tmp/$mode.log" >&2; exit 1; }
  cpu=$(awk '{ print $1 + $2 }' "$tmp/$mode.time")
  base=${base:-$cpu}
  row=$(awk -v c="$cpu" -v b="$base" -v n="$steps" 'BEGIN { printf "%.1f,%.3f,%+.1f%%", c, 1000 * c / n, 100 * (c - b) / b }')
  echo "$(date -u +%FT%TZ),$(cut -d' ' -f1 /proc/loadavg),$env,$steps,$mode,$row" >> "$out"
  IFS=, read -r c ms pct <<< "$row"
  echo "| $mode | $c | $ms | $pct |"
done
