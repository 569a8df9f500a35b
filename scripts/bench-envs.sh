#!/usr/bin/env bash
# Env steps/s with random actions, side by side on this machine in one run:
#   this project (actor bench-env) | raw mj_step x frame_skip from Rust | gymnasium v4 | raw mj_step from Python
# Usage: scripts/bench-envs.sh [STEPS]   (default 100000). Writes results/bench-envs.csv and prints a table.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
steps=${1:-100000}
scripts/setup-deps.sh --oracle
scripts/build.sh   # the suite's build, shared by every script
py=.deps/venv/bin/python
mkdir -p results
csv=results/bench-envs.csv
echo "env,steps,rust_env,rust_raw,gymnasium,python_raw" > "$csv"
printf '| env | this project | raw mj_step (Rust) | gymnasium v4 | raw mj_step (Python) | vs Rust raw | vs Python raw | vs gymnasium |\n|---|---|---|---|---|---|---|---|\n'
for env in hopper-v3 halfcheetah-v3 walker2d-v3 ant-v3 reacher-v2 pendulum-v1; do
  rust=$(target/release/actor bench-env --env "$env" --steps "$steps" 2>/dev/null)
  pyr=$(cd tests/oracle && "$root/$py" bench_envs.py --env "$env" --steps "$steps")
  "$py" - "$rust" "$pyr" "$csv" <<'EOF2'
import json, sys
r, p, csv = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3]
f = lambda x: "-" if x is None else f"{x:,.0f}"
pct = lambda a, b: "-" if (a is None or b is None) else f"{100 * a / b:.0f} %"
with open(csv, "a") as out:
    out.write(",".join(str(x) for x in [r["env"], r["steps"], r["env_steps_per_s"], r["raw_steps_per_s"], p["gym_steps_per_s"], p["raw_steps_per_s"]]) + "\n")
print(f"| {r['env']} | {f(r['env_steps_per_s'])} | {f(r['raw_steps_per_s'])} | {f(p['gym_steps_per_s'])} | {f(p['raw_steps_per_s'])} "
      f"| {pct(r['env_steps_per_s'], r['raw_steps_per_s'])} | {pct(r['env_steps_per_s'], p['raw_steps_per_s'])} | {pct(r['env_steps_per_s'], p['gym_steps_per_s'])} |")
EOF2
done
