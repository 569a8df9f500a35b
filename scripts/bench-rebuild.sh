#!/usr/bin/env bash
# Cluster rebuild time on a 4096 × (obs+act) buffer: this project vs sklearn (ward tree + KMeans),
# side by side on the same z-scored points from random-action rollouts.
# Usage: scripts/bench-rebuild.sh [N]   (default 4096). Writes results/bench-rebuild.csv.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
n=${1:-4096}
scripts/setup-deps.sh --oracle
scripts/build.sh   # the suite's build, shared by every script
tmp=$(mktemp -d)
mkdir -p results
echo "env,n,dim,ours_nc,ours_tree_s,ours_kmeans_s,ours_total_s,sk_nc,sk_tree_s,sk_kmeans_s,sk_total_s" > results/bench-rebuild.csv
printf '| env | n × d | this project: tree + K-means (N_c) | sklearn: tree + KMeans (N_c) | ratio |\n|---|---|---|---|---|\n'
for env in hopper-v3 ant-v3; do
  sk=$(cd tests/oracle && "$root/.deps/venv/bin/python" bench_rebuild.py --env "$env" --n "$n" --out "$tmp/$env.json")
  ours=$(target/release/clusterer bench-rebuild --points "$tmp/$env.json")
  .deps/venv/bin/python - "$env" "$ours" "$sk" <<'PY'
import json, sys
env, o, s = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
with open("results/bench-rebuild.csv", "a") as f:
    f.write(",".join(map(str, [env, o["n"], o["dim"], o["n_clusters"], o["tree_s"], o["kmeans_s"], o["total_s"], s["n_clusters"], s["tree_s"], s["kmeans_s"], s["total_s"]])) + "\n")
print(f"| {env} | {o['n']} × {o['dim']} | {o['tree_s']:.3f} + {o['kmeans_s']:.3f} = {o['total_s']:.3f} s ({o['n_clusters']}) "
      f"| {s['tree_s']:.3f} + {s['kmeans_s']:.3f} = {s['total_s']:.3f} s ({s['n_clusters']}) | {o['total_s'] / s['total_s']:.2f} |")
PY
done
rm -rf "$tmp"
