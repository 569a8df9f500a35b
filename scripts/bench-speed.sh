#!/usr/bin/env bash
# Training speed in the learning phase (env steps/s at UTD 1, preset cleanrl) on hopper-v3:
# this project (2 threads and 1 thread) vs CleanRL's sac_continuous_action.py (PyTorch, CPU),
# one after the other on this machine; then the update's GFLOP/s (`learner bench-update`, presets
# cleanrl and paper) against torch's matmul GFLOP/s on the same matmul list and against the
# project's own 1024^3 ceiling. Needs CLEANRL_DIR: a CleanRL checkout (the script and
# cleanrl_utils/), and BENCH_PY: a Python with torch, gymnasium[mujoco]==1.4.0, tyro, tensorboard.
# Usage: CLEANRL_DIR=... BENCH_PY=... scripts/bench-speed.sh [STEPS_AFTER_WARMUP]
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
n=${1:-10000}
total=$((5000 + n))
: "${CLEANRL_DIR:?set CLEANRL_DIR to a CleanRL checkout}" "${BENCH_PY:?set BENCH_PY to a Python with torch}"
scripts/setup-deps.sh
scripts/build.sh   # the suite's build, shared by every script
tmp=$(mktemp -d)
ours() { # threads -> steps/s over the learning phase (train.csv rows after step 6000)
  target/release/learner train --env hopper-v3 --steps "$total" --eval-every 0 --log-every 1000 \
    --threads "$1" --out "$tmp/ours-$1" > /dev/null 2>&1
  awk -F, 'NR > 1 && $1 > 6000 { s += $9; k++ } END { printf "%.1f", s / k }' "$tmp/ours-$1/train.csv"
}
cleanrl() { # steps/s between the first SPS print after step 6000 and the last one
  (cd "$tmp" && PYTHONPATH="$CLEANRL_DIR" "$BENCH_PY" "$CLEANRL_DIR/cleanrl/sac_continuous_action.py" --env-id Hopper-v4 \
     --total-timesteps "$total" --seed 1 2>/dev/null) > "$tmp/cleanrl.log"
  "$BENCH_PY" - "$tmp/cleanrl.log" <<'PY'
import re, sys
# SPS lines are printed every 100 steps after learning_starts: step = 5100, 5200, ...
sps = [int(m.group(1)) for m in re.finditer(r"SPS: (\d+)", open(sys.argv[1]).read())]
steps = [5100 + 100 * i for i in range(len(sps))]
el = [s / v for s, v in zip(steps, sps) if v > 0]
i = next(k for k, s in enumerate(steps) if s > 6000)
print(f"{(steps[-1] - steps[i]) / (el[-1] - el[i]):.1f}")
PY
}
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores; flags: $(grep -o -w 'avx512f\|avx2\|amx_tile' /proc/cpuinfo | sort -u | tr '\n' ' ')"
echo
o2=$(ours 2); o1=$(ours 1); c=$(cleanrl)
echo "| implementation | env steps/s (learning phase, hopper-v3, UTD 1) |"
echo "|---|---|"
echo "| this project, 2 threads | $o2 |"
echo "| this project, 1 thread | $o1 |"
echo "| CleanRL sac_continuous_action.py (torch $("$BENCH_PY" -c 'import torch; print(torch.__version__)'), $("$BENCH_PY" -c 'import torch; print(torch.get_num_threads())') threads) | $c |"
echo
echo "| preset | threads | update pair ms | update GFLOP/s | torch matmul GFLOP/s, same matmuls | vs torch | own 1024³ ceiling | vs ceiling |"
echo "|---|---|---|---|---|---|---|---|"
for preset in cleanrl paper; do
  for t in 2 1; do
    j=$(target/release/learner bench-update --preset "$preset" --threads "$t" --iters 100)
    "$BENCH_PY" - "$j" "$preset" "$t" "$root/scripts/bench-matmul-torch.py" <<'PY'
import json, subprocess, sys
ours, preset, t, script = json.loads(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
# hopper-v3: 11-d observation, 3-d action.
cmd = [sys.executable, script, "11", "3", str(ours["batch_size"]), *map(str, ours["hidden"]), "--threads", t]
torch = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
u, tm, peak = ours["update_gflops"], torch["update_matmul_gflops"], ours["matmul_peak_gflops"]
print(f"| {preset} | {t} | {ours['update_pair_ms']:.2f} | {u:.0f} | {tm:.0f} | {100 * u / tm:.0f} % | {peak:.0f} | {100 * u / peak:.0f} % |")
PY
  done
done
rm -rf "$tmp"
