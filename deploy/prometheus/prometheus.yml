# Scrapes every process of the compose cluster; actor replicas are found through Docker's DNS,
# which answers the service name with one address per replica.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: learner
    static_configs:
      - targets: ["learner:9100"]
  - job_name: clusterer
    static_configs:
      - targets: ["clusterer:9102"]
  - job_name: actor
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9101
        refresh_interval: 15s
