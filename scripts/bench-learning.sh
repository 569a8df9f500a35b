#!/usr/bin/env bash
# Learning benchmark: SAC on MuJoCo envs over several seeds, two runs at a time, resumable.
# Usage: scripts/bench-learning.sh STEPS "ENV ..." "SEED ..." [PRESET] [extra learner flags...]
#   e.g. scripts/bench-learning.sh 100000 "hopper-v3 halfcheetah-v3" "1 2 3"
# Runs land in results/runs/sac-PRESET/ENV/seed-S/ (eval.csv, curve.png, ...); a run that was
# stopped resumes from its checkpoint, a finished one is skipped. At the end it aggregates
# (summary.md, summary.csv, one PNG per env with ±1 std bands) into results/runs/sac-PRESET/,
# as `target/release/learner aggregate --out results/runs/sac-PRESET --budgets STEPS
# sac-PRESET=results/runs/sac-PRESET` does. `learner grid` does all of this from a TOML file.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
steps=$1; envs=$2; seeds=$3; preset=${4:-cleanrl}; shift $(( $# < 4 ? $# : 4 ))
extra=("$@")
scripts/setup-deps.sh
scripts/build.sh   # the suite's build, shared by every script
jobs=()
for env in $envs; do for seed in $seeds; do jobs+=("$env $seed"); done; done
run_one() {
  local env=$1 seed=$2 dir="results/runs/sac-$preset/$1/seed-$2"
  mkdir -p "$dir"
  if [ -f "$dir/eval.csv" ] && tail -n1 "$dir/eval.csv" | grep -q "^$steps,"; then echo "done: $dir"; return; fi
  local resume=()
  # checkpoint.old alone: a crash mid-swap, still a run to resume.
  { [ -d "$dir/checkpoint" ] || [ -d "$dir/checkpoint.old" ]; } && resume=(--resume)
  echo "start: $dir ${resume[*]}"
  # One tensor thread each: two runs share the two cores without contending.
  # shellcheck disable=SC2086
  target/release/learner train --env "$env" --seed "$seed" --steps "$steps" --preset "$preset" $extra_flags \
    --threads 1 --out "$dir" "${resume[@]}" >> "$dir/log.txt" 2>&1 || echo "FAILED: $dir (see $dir/log.txt)"
  echo "end: $dir $(tail -n1 "$dir/eval.csv")"
}
export -f run_one; export steps preset
export extra_flags="${extra[*]:-}"
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run_one {}'
target/release/learner aggregate --out "results/runs/sac-$preset" --budgets "$steps" "sac-$preset=results/runs/sac-$preset"
