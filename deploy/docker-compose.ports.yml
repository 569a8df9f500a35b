# The ports a user's cluster publishes on the host (scripts/compose-up.sh adds this file):
# the learner's Zenoh endpoint for actors on other machines, and the dashboards on loopback only.
version: "3.8"
services:
  learner:
    ports: ["7447:7447"]
  zenohd:
    ports: ["7448:7447"]
  prometheus:
    ports: ["127.0.0.1:9090:9090"]
  grafana:
    ports: ["127.0.0.1:3000:3000"]
