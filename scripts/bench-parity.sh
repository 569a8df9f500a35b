#!/usr/bin/env bash
# Issue 15 item 4: does the distributed system learn as one process does? hopper-v3, cleanrl
# preset, learner on one thread, two runs at a time, resumable (a stopped run resumes from its
# checkpoint, a finished one is skipped).
#   scripts/bench-parity.sh [STEPS] ["SEED ..."] ["MODE ..."]
# Modes: sync (`learner train`, same binary and machine as the others); dist-N (N actors, window 1,
# batch 32, publish every 128 updates); dist-1-nolag (1 actor, window 1, batch 1, publish every
# update: no policy lag beyond one step); dist-N-lowlag (N actors, batch 8, publish every 32
# updates: with 4, 32 transitions in flight and fresher weights than dist-1's); sync-envsN
# (`learner train --envs N`: N envs in lockstep with the live policy, so dist-N's interleaved data
# without its policy lag). Actor 0 explores from the run's own seed and streams,
# so dist-1-nolag differs from sync only by when weights arrive.
# Aggregate: learner aggregate --out results/distributed/parity --budgets 50000,100000 \
#   --threshold hopper-v3=2000 --envs hopper-v3 sync=results/distributed/parity/sync \
#   dist-1=results/distributed/parity/dist-1 ...
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
steps=${1:-100000}
seeds=${2:-"1 2 3 4 5"}
modes=${3:-"sync dist-1 dist-1-nolag dist-2 dist-4"}
scripts/setup-deps.sh
scripts/build.sh   # the suite's build, shared by every script
# A copy, so that rebuilding target/ under a running benchmark cannot change its binaries.
bin=$(mktemp -d /tmp/bench-parity-bin.XXXX)
cp target/release/learner target/release/actor "$bin/"
jobs=()
for seed in $seeds; do for mode in $modes; do jobs+=("$mode $seed"); done; done
run_one() {
  local mode=$1 seed=$2 dir port resume=() pids=()
  dir="results/distributed/parity/$mode/hopper-v3/seed-$seed"
  mkdir -p "$dir"
  if [ -f "$dir/eval.csv" ] && tail -n1 "$dir/eval.csv" | grep -q "^$steps,"; then echo "done: $dir"; return; fi
  [ -d "$dir/checkpoint" ] && resume=(--resume "$dir")
  echo "start: $dir ${resume[*]}"
  local common=(--env hopper-v3 --seed "$seed" --steps "$steps" --preset cleanrl --threads 1 --checkpoint-every 10000 --out "$dir")
  if [ "$mode" = sync ]; then
    "$bin/learner" train "${common[@]}" "${resume[@]}" >> "$dir/log.txt" 2>&1 || echo "FAILED: $dir"
  elif [[ $mode == sync-envs* ]]; then
    "$bin/learner" train "${common[@]}" --envs "${mode#sync-envs}" "${resume[@]}" >> "$dir/log.txt" 2>&1 || echo "FAILED: $dir"
  else
    local actors=${mode#dist-}; actors=${actors%-nolag}; actors=${actors%-lowlag}
    local publish=128 batch=32
    [[ $mode == *-nolag ]] && { publish=1; batch=1; }
    # N actors with one actor's lag: a quarter of the batch, weights 4x as often.
    [[ $mode == *-lowlag ]] && { publish=32; batch=8; }
    port=$((17100 + seed * 16 + ${#mode} + actors))
    "$bin/learner" --listen "tcp/127.0.0.1:$port" --publish-every "$publish" "${common[@]}" "${resume[@]}" >> "$dir/log.txt" 2>&1 &
    local learner=$!
    for ((i = 0; i < actors; i++)); do
      "$bin/actor" --env hopper-v3 --connect "tcp/127.0.0.1:$port" --seed "$seed" --id "$i" --window 1 --batch "$batch" \
        >> "$dir/actor-$i.log" 2>&1 &
      pids+=($!)
    done
    wait "$learner" || echo "FAILED: $dir"
    kill "${pids[@]}" 2>/dev/null || true
    wait "${pids[@]}" 2>/dev/null || true
  fi
  echo "end: $dir $(tail -n1 "$dir/eval.csv")"
}
export -f run_one; export steps bin
# Stopping the benchmark stops its runs: no new run starts, the learners checkpoint on SIGTERM,
# and their actors go after them.
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run_one {}' &
runner=$!
trap 'pkill -KILL -P $runner; kill -KILL $runner; pkill -TERM -f "$bin/learner"; sleep 10; pkill -TERM -f "$bin/actor"; exit 143' TERM INT
wait $runner
