# A local cluster in containers: learner (the router), clusterer, actors, Prometheus, and
# optionally Grafana and a zenohd router. What a user runs is scripts/compose-up.sh, which builds
# the images (without a registry: deploy/build-images.sh) and adds docker-compose.ports.yml:
#
#   scripts/compose-up.sh --actors 4
#   ENV=halfcheetah-v3 RATIO=211 scripts/compose-up.sh --actors 2
#   scripts/compose-up.sh --registry --grafana   # images from deploy/Dockerfile, Grafana pulled
#
# This file publishes no port, so several copies (the suite's compose test) can run side by side.
# The learner resumes from its checkpoint in the learner-data volume whenever it restarts.
version: "3.8"

x-image: &image
  image: selective-sampling:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  # A crashed or OOM-killed process comes back. Docker (20.10, Debian's) counts `docker kill` as
  # a manual stop, which no policy undoes: `docker start` it.
  restart: unless-stopped
  environment:
    RUST_LOG: ${RUST_LOG:-info}

services:
  learner:
    <<: *image
    command:
      - sh
      - -c
      - >-
        if [ -d /data/run/checkpoint ]; then
        exec learner --resume /data/run --listen tcp/0.0.0.0:7447 --metrics 0.0.0.0:9100;
        else
        exec learner --listen tcp/0.0.0.0:7447 --env ${ENV:-hopper-v3} --steps ${STEPS:-1000000}
        --out /data/run --metrics 0.0.0.0:9100 --checkpoint-every ${CHECKPOINT_EVERY:-25000}
        --eval-every ${EVAL_EVERY:-5000};
        fi
    volumes:
      - learner-data:/data
    stop_grace_period: 2m

  clusterer:
    <<: *image
    command: >-
      clusterer --connect tcp/learner:7447 --ratio ${RATIO:-112}
      --expert-dataset /opt/ss/datasets/${ENV:-hopper-v3}-expert --metrics 0.0.0.0:9102
    depends_on: [learner]

  # Scale with --scale actor=N; each replica draws its own actor id.
  actor:
    <<: *image
    command: >-
      actor --env ${ENV:-hopper-v3} --connect tcp/${ZENOH_ENDPOINT_HOST:-learner}:7447
      --exploration ${EXPLORATION:-softmax} --envs ${ENVS_PER_ACTOR:-1} --metrics 0.0.0.0:9101
    depends_on: [learner]

  # Optional: a zenohd router for actors on other hosts; its router.json5, certificates and
  # credentials come from deploy/zenoh/gen-certs.sh and gen-credentials.sh (see docs/distributed.md).
  zenohd:
    image: eclipse/zenoh:1.10.2
    profiles: [router]
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh:/etc/zenoh:ro

  # build-images.sh makes selective-sampling-prometheus from Debian's package; with a registry,
  # PROMETHEUS_IMAGE=prom/prometheus:v3.5.0 (same flags).
  prometheus:
    image: ${PROMETHEUS_IMAGE:-selective-sampling-prometheus:latest}
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    restart: unless-stopped

  # Needs a registry (no Debian package exists): scripts/compose-up.sh --grafana.
  grafana:
    image: grafana/grafana:12.1.0
    profiles: [grafana]
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/selective-sampling.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    depends_on: [prometheus]

volumes:
  learner-data:
