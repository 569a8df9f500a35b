#!/usr/bin/env bash
# The main job from a fresh clone: installs MuJoCo and the model XMLs (scripts/setup-deps.sh),
# builds, and trains SAC (preset cleanrl) on hopper-v3 in one process, into runs/hopper-v3.
# Any learner flag may follow, e.g. `scripts/train.sh --env halfcheetah-v3 --steps 300000 --out runs/hc`.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
scripts/setup-deps.sh
echo "train.sh: building (the suite's build, shared with scripts/test.sh: scripts/build.sh)"
scripts/build.sh
args=("$@")
has() { for a in "${args[@]}"; do [[ $a == "$1" || $a == "$1="* ]] && return 0; done; return 1; }
# hopper-v3 only when nothing else names the env: a --config file's env, or a resumed run's, wins.
has --env || has --config || has --resume || args=(--env hopper-v3 "${args[@]}")
has --out || has --resume || args+=(--out "runs/$(date +%Y%m%d-%H%M%S)")
exec target/release/learner train "${args[@]}"
