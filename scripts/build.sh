#!/usr/bin/env bash
# The one build both set-up commands use: the suite's (`cargo test --workspace --release`, its
# features and profile), which also builds the binaries. Building `-p learner` alone resolves
# other features for shared dependencies (the tests' dev-dependencies add some), so the training
# command after the suite rebuilt zenoh and much else for minutes (tried); with one build,
# neither command rebuilds after the other. Costs the training command's first run the test
# binaries' few minutes on a fresh clone. Cargo's progress shows as it goes.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cargo test --workspace --release --locked --no-run "$@"
