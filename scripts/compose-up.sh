#!/usr/bin/env bash
# Starts the local docker-compose cluster (deploy/docker-compose.yml): the learner, the clusterer,
# N actors and Prometheus on http://127.0.0.1:9090, with the learner's Zenoh endpoint on :7447.
# Images are built without a registry (deploy/build-images.sh) unless --registry is given.
# Usage: scripts/compose-up.sh [--actors N] [--registry] [--grafana]
#   ENV, STEPS, RATIO, EXPLORATION, CHECKPOINT_EVERY, EVAL_EVERY are read from the environment.
# Stop: docker-compose -p selective-sampling -f deploy/docker-compose.yml down   (add -v to drop the run)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
actors=2 registry=0 grafana=0
while [ $# -gt 0 ]; do
  case $1 in
    --actors) actors=${2:?--actors needs a number}; shift 2 ;;
    --registry) registry=1; shift ;;
    --grafana) grafana=1; shift ;;
    *) echo "compose-up: unknown argument '$1' (known: --actors N, --registry, --grafana)" >&2; exit 2 ;;
  esac
done
[[ $actors =~ ^[1-9][0-9]*$ ]] || { echo "compose-up: --actors must be a positive integer, not '$actors'" >&2; exit 2; }
if docker compose version > /dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
compose+=(-p selective-sampling -f deploy/docker-compose.yml -f deploy/docker-compose.ports.yml)
[ "$grafana" = 1 ] && compose+=(--profile grafana)
if [ "$registry" = 1 ]; then
  export PROMETHEUS_IMAGE=${PROMETHEUS_IMAGE:-prom/prometheus:v3.5.0}
  "${compose[@]}" build
else
  deploy/build-images.sh
fi
"${compose[@]}" up -d --no-build --scale actor="$actors"
echo "compose-up: Prometheus http://127.0.0.1:9090$([ "$grafana" = 1 ] && echo ", Grafana http://127.0.0.1:3000"); logs: ${compose[*]} logs -f learner"
