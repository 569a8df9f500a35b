# A local cluster in containers: learner (the router), clusterer, actors, Prometheus, Grafana.
#
#   docker compose -f deploy/docker-compose.yml up --build --scale actor=4
#   ENV=halfcheetah-v3 RATIO=211 docker compose -f deploy/docker-compose.yml up --scale actor=2
#   docker compose -f deploy/docker-compose.yml --profile router up   # actors via a zenohd router
#
# Grafana: http://localhost:3000 (dashboard "Selective Sampling"), Prometheus: http://localhost:9090.
# The learner resumes from its checkpoint in the learner-data volume whenever it restarts.
version: "3.8"

x-image: &image
  image: selective-sampling:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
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
        --out /data/run --metrics 0.0.0.0:9100 --checkpoint-every 25000;
        fi
    volumes:
      - learner-data:/data
    ports:
      - "7447:7447"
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
    ports:
      - "7448:7447"

  prometheus:
    image: prom/prometheus:v3.5.0
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "9090:9090"

  grafana:
    image: grafana/grafana:12.1.0
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/selective-sampling.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "3000:3000"
    depends_on: [prometheus]

volumes:
  learner-data:
