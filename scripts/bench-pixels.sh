#!/usr/bin/env bash
# The image update against PyTorch, interleaved (issue 30): ROUNDS rounds of
#   learner bench-update --env lane-change-v0 --env-config observation=image (this project)
#   scripts/bench-pixels-torch.py (the same networks and DrQ-v2 schedule in torch)
# back to back at SIZE x SIZE (64), batch BATCH (256), THREADS threads, so that a noisy host hits both alike;
# STRIDED=2 is the lighter encoder (`--encoder-strided 2`; 1, DrQ's, by default).
# Prints every run and the medians; BENCH_PY is a Python with torch.
#   BENCH_PY=<venv>/bin/python [LEARNER=<binary>] [STRIDED=2] [BATCH=128] [SIZE=128] scripts/bench-pixels.sh [ROUNDS] [THREADS]
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
: "${BENCH_PY:?set BENCH_PY to a Python with torch}"
rounds=${1:-8}
threads=${2:-2}
strided=${STRIDED:-1}
batch=${BATCH:-256}
size=${SIZE:-64}
learner="${LEARNER:-$root/target/release/learner}"
[ -x "$learner" ] || { echo "build first: scripts/build.sh" >&2; exit 1; }
echo "cpu: $(lscpu | sed -n 's/^Model name: *//p') (family $(lscpu | sed -n 's/^CPU family: *//p') model $(lscpu | sed -n 's/^Model: *//p')), $(nproc) cores; torch $("$BENCH_PY" -c 'import torch; print(torch.__version__)'); threads $threads; strided $strided; batch $batch; size $size"
echo "| round | ours ms | ours GFLOP/s | ours vs own 1024³ ceiling | torch ms | torch / ours |"
echo "|---|---|---|---|---|---|"
ours_all=() torch_all=()
for r in $(seq 1 "$rounds"); do
  o=$("$learner" bench-update --env lane-change-v0 --env-config observation=image --env-config image_size="$size" --encoder-strided "$strided" --batch-size "$batch" --iters 10 --threads "$threads")
  t=$("$BENCH_PY" "$root/scripts/bench-pixels-torch.py" --size "$size" --batch "$batch" --strided "$strided" --threads "$threads" --iters 10)
  line=$(python3 - "$o" "$t" "$r" <<'PY'
import json, sys
o, t, r = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3]
print(f"| {r} | {o['update_pair_ms']:.0f} | {o['update_gflops']:.1f} | {100 * o['vs_ceiling']:.0f} % of {o['matmul_peak_gflops']:.0f} | {t['update_pair_ms']:.0f} | {t['update_pair_ms'] / o['update_pair_ms']:.2f} |")
print(o['update_pair_ms'], t['update_pair_ms'])
PY
)
  echo "$line" | head -1
  read -r om tm <<<"$(echo "$line" | tail -1)"
  ours_all+=("$om") torch_all+=("$tm")
done
python3 - "${ours_all[*]}" "${torch_all[*]}" <<'PY'
import statistics, sys
o = [float(v) for v in sys.argv[1].split()]
t = [float(v) for v in sys.argv[2].split()]
ratios = sorted(b / a for a, b in zip(o, t))
print(f"median: ours {statistics.median(o):.0f} ms, torch {statistics.median(t):.0f} ms, "
      f"torch / ours {statistics.median(t) / statistics.median(o):.2f} (per round: {ratios[0]:.2f} to {ratios[-1]:.2f})")
PY
