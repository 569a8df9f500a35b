#!/usr/bin/env bash
# Follows a `learner train` run that is making an expert and, at every new checkpoint, keeps the
# policy (RUN/snapshots/step-K/: config.toml, net_spec.json, weights.safetensors) and scores it
# with `learner record` over EPISODES deterministic episodes from reset(seed 100 + i), the same
# rollouts a dataset is later recorded with. Scores go to RUN/snapshots/returns.csv; the best
# snapshot is then recorded with `learner record --run RUN/snapshots/step-K ...`.
# Why: a SAC run's return goes up and down, and the last checkpoint is not always its best.
# Usage: scripts/snapshot-expert.sh RUN [EPISODES] [POLL_SECONDS]   (returns when the run ends)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
run=${1:?usage: snapshot-expert.sh RUN [EPISODES] [POLL_SECONDS]}
episodes=${2:-10}; poll=${3:-60}
[ -f "$run/config.toml" ] || { echo "snapshot-expert: $run/config.toml is missing: not a run folder" >&2; exit 1; }
snaps="$run/snapshots"
mkdir -p "$snaps"
[ -f "$snaps/returns.csv" ] || echo "step,episodes,return_mean,return_std" > "$snaps/returns.csv"
step_of() { sed -n 's/^  "step": \([0-9]*\),$/\1/p' "$1/checkpoint/state.json" 2>/dev/null; }
target=$(sed -n 's/^steps = \([0-9]*\)$/\1/p' "$run/config.toml")
while :; do
  step=$(step_of "$run")
  if [ -n "$step" ] && [ ! -d "$snaps/step-$step" ]; then
    tmp="$snaps/.step-$step"
    rm -rf "$tmp" && mkdir -p "$tmp"
    cp "$run/config.toml" "$run/net_spec.json" "$tmp/"
    cp "$run/checkpoint/weights.safetensors" "$tmp/"
    # The checkpoint is swapped in by a rename: if it moved on while we copied, try again later.
    if [ "$(step_of "$run")" = "$step" ]; then
      mv "$tmp" "$snaps/step-$step"
      probe=$(mktemp -d)
      target/release/learner record --run "$snaps/step-$step" --episodes "$episodes" --seed 100 \
        --out "$probe/ds" --dataset-id probe/snapshot-v0 > /dev/null
      python3 - "$probe/ds/returns.json" "$step" <<'PY' | tee -a "$snaps/returns.csv"
import json, sys
r = json.load(open(sys.argv[1]))
print("%s,%d,%.1f,%.1f" % (sys.argv[2], r["episodes"], r["return_mean"], r["return_std"]))
PY
      rm -rf "$probe"
    else
      rm -rf "$tmp"
    fi
  fi
  if [ -n "$step" ] && [ "$step" = "$target" ]; then break; fi
  if ! pgrep -f -- "--out $run\$|--resume $run\$|--out $run |--resume $run " > /dev/null; then
    # The run stopped (or was never started here); one last look for a checkpoint it left.
    [ "$(step_of "$run")" = "$step" ] && break
  fi
  sleep "$poll"
done
