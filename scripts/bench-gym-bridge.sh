#!/usr/bin/env bash
# The gym: bridge's per-step overhead (issue 12), side by side on this machine in one run:
# gymnasium stepped from Python directly against the same env stepped by `actor bench-env
# --env gym:ID` through actor/python/gym_server.py. Uniform random actions, resets at episode
# ends, best of 3 timed passes on each side.
# Usage: scripts/bench-gym-bridge.sh [HOPPER_STEPS] [RACETRACK_STEPS]   (default 20000, 300)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
hopper_steps=${1:-20000}
race_steps=${2:-300}
scripts/setup-deps.sh --oracle
scripts/build.sh   # the suite's build, shared by every script
py=$root/.deps/venv/bin/python
race_config='{"action": {"type": "ContinuousAction", "longitudinal": true, "lateral": true}}'
echo "CPU: $(lscpu | sed -n 's/^Model name: *//p')"

direct() { # ID STEPS MODULES CONFIG_JSON -> steps/s of gymnasium from Python
  SDL_VIDEODRIVER=dummy "$py" - "$@" <<'PY'
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import gymnasium as gym, numpy as np
gym_id, steps, modules, kwargs = sys.argv[1], int(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])
for m in filter(None, modules.split(",")):
    __import__(m)
env = gym.make(gym_id, **kwargs)
rng = np.random.default_rng(0)
acts = rng.uniform(env.action_space.low, env.action_space.high, size=(steps,) + env.action_space.shape)
best = float("inf")
for _ in range(3):
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in acts:
        _, _, te, tr, _ = env.step(a)
        if te or tr:
            env.reset()
    best = min(best, time.perf_counter() - t0)
print(steps / best)
PY
}

bridged() { # ID STEPS [--env-config ...] -> steps/s through the bridge
  local id=$1 steps=$2; shift 2
  target/release/actor bench-env --env "gym:$id" --env-config "python=$py" "$@" --steps "$steps" --repeats 3 \
    | "$py" -c 'import json,sys; print(json.load(sys.stdin)["env_steps_per_s"])'
}

printf '| env | gymnasium from Python (steps/s) | through the bridge (steps/s) | overhead per step |\n|---|---|---|---|\n'
row() { # NAME DIRECT BRIDGED
  "$py" -c 'import sys; n, d, b = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]); print(f"| {n} | {d:,.0f} | {b:,.0f} | {100 * (d / b - 1):+.1f} % ({1e6 * (1 / b - 1 / d):.1f} µs) |")' "$@"
}
row Hopper-v4 "$(direct Hopper-v4 "$hopper_steps" "" '{}')" "$(bridged Hopper-v4 "$hopper_steps")"
row racetrack-v0 "$(direct racetrack-v0 "$race_steps" highway_env "{\"config\": $race_config}")" \
  "$(bridged racetrack-v0 "$race_steps" --env-config modules=highway_env --env-config "config=$race_config")"
