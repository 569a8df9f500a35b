#!/usr/bin/env bash
# A whole distributed run on one machine, no docker and no router: the learner listens on
# loopback, a clusterer and N actors connect to it. Ctrl-C stops everything (the learner
# checkpoints first; run the same command with --resume to continue).
#
#   scripts/local-cluster.sh [--env hopper-v3] [--actors 2] [--envs-per-actor 1] [--port 7447]
#                            [--exploration softmax|argmax-group|sac] [--ratio 112]
#                            [--expert-dataset DIR] [--out DIR] [--resume] [-- LEARNER FLAGS…]
#
# Metrics: learner :9100, clusterer :9102, actor i :911i (Prometheus text on /metrics).
# Logs: OUT/logs/{learner,clusterer,actor-i}.log.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

env=hopper-v3 actors=2 envs=1 port=7447 exploration=softmax ratio=112 expert="" out="" resume=0
while [[ $# -gt 0 ]]; do
  case "$1" in
    --env) env=$2; shift 2 ;;
    --actors) actors=$2; shift 2 ;;
    --envs-per-actor) envs=$2; shift 2 ;;
    --port) port=$2; shift 2 ;;
    --exploration) exploration=$2; shift 2 ;;
    --ratio) ratio=$2; shift 2 ;;
    --expert-dataset) expert=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --resume) resume=1; shift ;;
    --) shift; break ;;
    *) echo "local-cluster: unknown option '$1' (see the header of $0)" >&2; exit 2 ;;
  esac
done
[[ "$actors" =~ ^[1-9][0-9]*$ ]] || { echo "local-cluster: --actors must be a positive integer, got '$actors'" >&2; exit 2; }
out=${out:-runs/cluster-$env-$(date +%Y%m%d-%H%M%S)}
# With no --expert-dataset the committed one for the env is used when the ratio wants experts.
if [[ -z "$expert" && "$ratio" =~ ^..[1-9]$ && -d "datasets/$env-expert" ]]; then expert="datasets/$env-expert"; fi
if [[ "$ratio" =~ ^..[1-9]$ && -z "$expert" && "$exploration" != sac ]]; then
  echo "local-cluster: ratio $ratio has an expert part but there is no datasets/$env-expert; pass --expert-dataset or a ratio ending in 0" >&2
  exit 2
fi

scripts/setup-deps.sh
scripts/build.sh   # the suite's build: nothing to rebuild after scripts/test.sh or train.sh
bin=target/release
mkdir -p "$out/logs"
endpoint="tcp/127.0.0.1:$port"

pids=()
learner=""
cleanup() {
  for p in "${pids[@]:-}"; do kill "$p" 2>/dev/null || true; done
  wait 2>/dev/null || true
}
trap cleanup EXIT
trap 'kill -INT "$learner" 2>/dev/null || true' INT TERM

if [[ $resume == 1 ]]; then
  "$bin/learner" --resume "$out" --listen "$endpoint" --metrics 127.0.0.1:9100 "$@" 2>"$out/logs/learner.log" &
else
  "$bin/learner" --listen "$endpoint" --env "$env" --out "$out" --metrics 127.0.0.1:9100 "$@" 2>"$out/logs/learner.log" &
fi
learner=$!
if [[ "$exploration" != sac ]]; then
  "$bin/clusterer" --connect "$endpoint" --ratio "$ratio" ${expert:+--expert-dataset "$expert"} \
    --metrics 127.0.0.1:9102 >"$out/logs/clusterer.log" 2>&1 &
  pids+=($!)
fi
for i in $(seq 1 "$actors"); do
  "$bin/actor" --env "$env" --connect "$endpoint" --id "$i" --envs "$envs" --exploration "$exploration" \
    --metrics "127.0.0.1:$((9110 + i))" >"$out/logs/actor-$i.log" 2>&1 &
  pids+=($!)
done
echo "local-cluster: learner + ${actors} actor(s)$([[ $exploration != sac ]] && echo ' + clusterer') on $endpoint; results in $out, logs in $out/logs" >&2
# The learner's progress line (steps, steps/s, return, ETA) goes to its log; follow it here.
tail -n +1 -F "$out/logs/learner.log" 2>/dev/null | grep --line-buffered -v "zenoh::" >&2 &
pids+=($!)
status=0
wait "$learner" || status=$?
exit "$status"
