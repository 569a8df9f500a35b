#!/usr/bin/env bash
# Issue 15 item 4: wall-clock scaling with actors. Whole-system env steps/s on hopper-v3 (cleanrl
# preset, learner on one thread) with 1, 2 and 4 actors, at UTD 0.25 (one critic update every 4
# env steps: the actors set the pace) and at UTD 1 (the learner does), measured in the learning
# phase from the learner's env-step counter over SECONDS. The synchronous `learner train` at the
# same UTD is the reference row. Pause other jobs first: every process here competes for cores.
#   scripts/bench-scaling.sh [SECONDS=60] ["ACTORS ..."] ["UPDATE_EVERY ..."]
# Results: results/distributed/scaling.json and a table on stdout.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
secs=${1:-60}
counts=${2:-"1 2 4"}
utds=${3:-"4 1"}
scripts/build.sh   # the suite's build, shared by every script
bin=$(mktemp -d /tmp/bench-scaling-bin.XXXX)
cp target/release/learner target/release/actor "$bin/"
tmp=$(mktemp -d)
trap 'pkill -P $$ 2>/dev/null || true; rm -rf "$tmp" "$bin"' EXIT
out=results/distributed/scaling.json
starts=5000

metric() { # port name → summed value
  curl -s "127.0.0.1:$1/metrics" | awk -v n="$2" '$1 == n || index($1, n "{") == 1 { s += $2 } END { printf "%.0f\n", s + 0 }'
}

rows=()
port=17800
for every in $utds; do
  # Synchronous reference: the same schedule in one process, its learning-phase rate.
  d="$tmp/sync-$every"
  "$bin/learner" train --env hopper-v3 --preset cleanrl --threads 1 --update-every "$every" --learning-starts $starts \
    --steps $((starts + 200 * secs / every + 2000)) --eval-every 0 --log-every 1000 --out "$d" >/dev/null 2>&1
  rate=$(python3 - "$d/train.csv" $starts <<'PY'
import csv, sys
rows = [r for r in csv.DictReader(open(sys.argv[1])) if int(r["step"]) > int(sys.argv[2]) + 1000]
print(round(sum(float(r["steps_per_s"]) for r in rows) / max(len(rows), 1), 1))
PY
)
  rows+=("{\"mode\": \"sync\", \"update_every\": $every, \"actors\": 0, \"env_steps_per_s\": $rate}")
  echo "sync, update every $every: $rate env steps/s"
  for n in $counts; do
    port=$((port + 1))
    m=$((port + 100))
    d="$tmp/dist-$every-$n"
    "$bin/learner" --listen "tcp/127.0.0.1:$port" --env hopper-v3 --preset cleanrl --threads 1 --update-every "$every" \
      --learning-starts $starts --steps 100000000 --eval-every 0 --log-every 10000 --out "$d" --metrics "127.0.0.1:$m" \
      >"$tmp/learner-$every-$n.log" 2>&1 &
    learner=$!
    pids=()
    for ((i = 0; i < n; i++)); do
      "$bin/actor" --env hopper-v3 --connect "tcp/127.0.0.1:$port" --id "$i" --window 1 --batch 32 >"$tmp/actor-$every-$n-$i.log" 2>&1 &
      pids+=($!)
    done
    # Into the learning phase, then a second for the rate to settle.
    until [ "$(metric $m ss_learner_env_steps_total)" -gt $((starts + 500)) ]; do sleep 1; done
    sleep 5
    a=$(metric $m ss_learner_env_steps_total); t0=$(date +%s.%N)
    sleep "$secs"
    b=$(metric $m ss_learner_env_steps_total); t1=$(date +%s.%N)
    kill "$learner" "${pids[@]}" 2>/dev/null || true
    wait "$learner" "${pids[@]}" 2>/dev/null || true
    rate=$(python3 -c "print(round(($b - $a) / ($t1 - $t0), 1))")
    rows+=("{\"mode\": \"distributed\", \"update_every\": $every, \"actors\": $n, \"env_steps_per_s\": $rate}")
    echo "distributed, update every $every, $n actors: $rate env steps/s"
  done
done
cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
{
  echo "{\"command\": \"scripts/bench-scaling.sh $secs \\\"$counts\\\" \\\"$utds\\\"\", \"cpu\": \"$cpu\", \"cores\": $(nproc), \"seconds\": $secs, \"rows\": ["
  printf '%s\n' "${rows[@]}" | paste -sd, -
  echo "]}"
} >"$out"
echo "wrote $out"
