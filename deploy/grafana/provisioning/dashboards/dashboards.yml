apiVersion: 1
providers:
  - name: selective-sampling
    type: file
    options:
      path: /var/lib/grafana/dashboards
