#!/usr/bin/env bash
# Issue 30 item 8: a learner, a clusterer and 2 actors on the lane-change camera at 64×64, over
# loopback; the bytes per second the actors put on the wire, and per transition, in two runs:
#   warm-up   learning_starts never reached: the learner inserts as fast as the actors send
#   learning  learning_starts 2000: SAC updates on pictures set the pace (batch 256, DrQ encoder)
# Results: results/distributed/pixels-wire.json and a line per phase on stdout.
#   scripts/bench-pixels-wire.sh [SECONDS_PER_PHASE=40]
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
secs=${1:-40}
# shellcheck source=scripts/distributed-bench-common.sh
source scripts/distributed-bench-common.sh
sent() { # port → transition bytes the actor published
  curl -s "127.0.0.1:$1/metrics" | awk '/^ss_bytes_sent_total\{.*kind="transitions"/ { s += $2 } END { printf "%.0f\n", s + 0 }'
}

steps() { # env steps both actors have taken
  python3 -c "print(sum(map(float, '$(metric 17813 ss_actor_env_steps_total) $(metric 17814 ss_actor_env_steps_total)'.split())))"
}
ep=tcp/127.0.0.1:17801
measure() { # phase learning_starts: start the four processes, measure $secs seconds, stop them
  local name=$1 starts=$2 b0 s0 b1 s1
  "$bin/learner" --listen "$ep" --env lane-change-v0 --env-config observation=image --out "$tmp/$name" \
    --steps 1000000000 --learning-starts "$starts" --eval-every 0 --log-every 100000 \
    --metrics 127.0.0.1:17811 2>"$tmp/$name-learner.log" &
  local pids=($!)
  sleep 1
  "$bin/clusterer" --connect "$ep" --ratio 110 --cluster-size 1024 --on-policy-degree 512 \
    --metrics 127.0.0.1:17812 2>"$tmp/$name-clusterer.log" &
  pids+=($!)
  for i in 1 2; do
    "$bin/actor" --env lane-change-v0 --env-config observation=image --connect "$ep" --id "$i" \
      --exploration softmax --metrics "127.0.0.1:$((17812 + i))" 2>"$tmp/$name-actor$i.log" &
    pids+=($!)
  done
  # Past start-up (and, learning, past learning_starts: updates set the pace).
  sleep 10
  until [ "$starts" -gt 100000 ] || [ "$(metric 17811 ss_learner_updates_total)" != "0.000000" ]; do sleep 2; done
  # Per transition the actors sent (the learner may have taken fewer yet: its window).
  b0=$(( $(sent 17813) + $(sent 17814) )); s0=$(steps)
  sleep "$secs"
  b1=$(( $(sent 17813) + $(sent 17814) )); s1=$(steps)
  kill "${pids[@]}" 2>/dev/null || true
  wait "${pids[@]}" 2>/dev/null || true
  python3 - "$name" "$b0" "$b1" "$s0" "$s1" "$secs" <<'PY'
import json, sys
name, b0, b1, s0, s1, secs = sys.argv[1], *map(float, sys.argv[2:])
steps = s1 - s0
row = {"phase": name, "seconds": secs, "bytes_per_s": (b1 - b0) / secs, "steps_per_s": steps / secs,
       "bytes_per_transition": (b1 - b0) / steps if steps else None,
       "f32_bytes_per_transition": 2 * 64 * 64 * 3 * 4}
print(json.dumps(row))
PY
}
{
  measure warm-up 1000000000
  measure learning 2000
} | tee "$tmp/rows.jsonl"
python3 -c "import json,sys; json.dump([json.loads(l) for l in open(sys.argv[1]) if l.startswith('{')], open(sys.argv[2],'w'), indent=1)" \
  "$tmp/rows.jsonl" "$out/pixels-wire.json"
echo "wrote $out/pixels-wire.json (lscpu: $(lscpu | sed -n 's/^Model name: *//p'))"
