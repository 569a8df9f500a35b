#!/usr/bin/env bash
# Benchmarks of the distributed plumbing on this machine, real processes over loopback:
#   ingest   learner ingest rate (transitions/s) from 4 actors on pendulum-v1, no updates, so the
#            plumbing alone is measured (batch 256, window 4)
#   latency  weight broadcast latency (publication → decoded in the actor) to 4 actors and the
#            policy lag at steady state, a 256-256 policy trained at UTD 1 on pendulum-v1
# Results: results/distributed/{ingest,latency}.json and a table on stdout.
#   scripts/bench-distributed.sh [SECONDS=30]
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
secs=${1:-30}
# shellcheck source=scripts/distributed-bench-common.sh
source scripts/distributed-bench-common.sh

# --- ingest -----------------------------------------------------------------------------------
"$bin/learner" --listen tcp/127.0.0.1:17701 --env pendulum-v1 --out "$tmp/ingest" --steps 1000000000 \
  --buffer-size 1000000 --learning-starts 1000000000 --eval-every 0 --log-every 100000 --metrics 127.0.0.1:17711 2>"$tmp/ingest-learner.log" &
sleep 1
for i in 1 2 3 4; do
  "$bin/actor" --env pendulum-v1 --connect tcp/127.0.0.1:17701 --id "$i" --batch 256 --window 4 2>"$tmp/ingest-actor$i.log" &
done
sleep 5
a=$(metric 17711 ss_learner_transitions_ingested_total); t0=$(date +%s.%N)
sleep "$secs"
b=$(metric 17711 ss_learner_transitions_ingested_total); t1=$(date +%s.%N)
rejected=$(metric 17711 ss_messages_rejected_total)
pkill -P $$ || true; wait 2>/dev/null || true
rate=$(python3 -c "print(round(($b - $a) / ($t1 - $t0)))")
cat > "$out/ingest.json" <<JSON
{"actors": 4, "env": "pendulum-v1", "batch": 256, "window": 4, "seconds": $secs, "transitions": $(python3 -c "print(int($b - $a))"), "transitions_per_s": $rate, "rejected": $rejected, "cores": $(nproc), "command": "scripts/bench-distributed.sh $secs"}
JSON

# --- latency and lag --------------------------------------------------------------------------
"$bin/learner" --listen tcp/127.0.0.1:17702 --env pendulum-v1 --out "$tmp/lat" --steps 1000000000 --hidden 256,256 \
  --learning-starts 1000 --eval-every 0 --metrics 127.0.0.1:17712 2>"$tmp/lat-learner.log" &
sleep 1
for i in 1 2 3 4; do
  "$bin/actor" --env pendulum-v1 --connect tcp/127.0.0.1:17702 --id "$i" --stats-out "$tmp/lat-actor$i.json" \
    --max-steps 1000000000 --metrics "127.0.0.1:1772$i" 2>"$tmp/lat-actor$i.log" &
done
# Warm-up: learning starts, then the lag histogram is reset by taking differences.
sleep 15
lag0=$(curl -s 127.0.0.1:17712/metrics | grep '^ss_learner_policy_lag_versions_bucket' || true)
sleep "$secs"
lag1=$(curl -s 127.0.0.1:17712/metrics | grep '^ss_learner_policy_lag_versions_bucket' || true)
ups=$(metric 17712 ss_learner_updates_total)
# SIGTERM: each actor writes its exact latencies to its --stats-out file.
pkill -TERM -f "lat-actor" || true; sleep 2
pkill -P $$ || true; wait 2>/dev/null || true
python3 - "$out/latency.json" "$secs" "$ups" <<PY
import json, re, sys
def buckets(text):
    b = {}
    for line in text.splitlines():
        m = re.match(r'(\w+)_bucket\{le="([^"]+)"\} (\S+)', line)
        if m:
            le = float("inf") if m.group(2) == "+Inf" else float(m.group(2))
            b[le] = b.get(le, 0) + float(m.group(3))
    return b
def quantile(b, q):
    items = sorted(b.items()); total = items[-1][1] if items else 0
    for le, c in items:
        if total and c >= q * total: return le
    return None
lag0, lag1 = buckets("""$lag0"""), buckets("""$lag1""")
lag = {k: lag1.get(k, 0) - lag0.get(k, 0) for k in lag1}
import glob
lat = sorted(x for f in glob.glob("$tmp/lat-actor*.json") for x in json.load(open(f))["weight_latencies_ms"])
def exact(v, q): return v[min(len(v) - 1, round((len(v) - 1) * q))] if v else None
res = {"actors": 4, "policy": "256-256 (pendulum-v1)", "publish_every_updates": 128, "seconds": float(sys.argv[2]),
       "updates_total": float(sys.argv[3]),
       "weights_received": len(lat),
       "latency_p50_ms": exact(lat, 0.5), "latency_p99_ms": exact(lat, 0.99), "latency_max_ms": lat[-1] if lat else None,
       "lag_batches": max(lag.values()) if lag else 0,
       "lag_p50_versions": quantile(lag, 0.5), "lag_p99_versions": quantile(lag, 0.99),
       "lag_share_le_1": (lag.get(1.0, 0) / max(lag.values())) if lag and max(lag.values()) else None,
       "command": "scripts/bench-distributed.sh " + sys.argv[2]}
json.dump(res, open(sys.argv[1], "w"), indent=1)
PY
echo "| benchmark | result |"
echo "|---|---|"
python3 - "$out" <<'PY'
import json, sys
i = json.load(open(sys.argv[1] + "/ingest.json")); l = json.load(open(sys.argv[1] + "/latency.json"))
print(f"| ingest, 4 actors → learner | {i['transitions_per_s']:,} transitions/s ({i['cores']} cores, batch {i['batch']}) |")
print(f"| weight broadcast latency, 4 actors, 256-256 | p50 {l['latency_p50_ms']:.2f} ms, p99 {l['latency_p99_ms']:.2f} ms, max {l['latency_max_ms']:.2f} ms ({l['weights_received']} receipts) |")
print(f"| policy lag at steady state | p50 ≤ {l['lag_p50_versions']:g}, p99 ≤ {l['lag_p99_versions']:g} versions; {100*l['lag_share_le_1']:.0f} % of batches ≤ 1 |")
PY
