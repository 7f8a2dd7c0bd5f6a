# Grafana datasource provisioning: the Prometheus that scrapes the HyperEyes services.
# The dashboards reference it by uid (`prometheus`, the default of their `datasource` variable).
apiVersion: 1

datasources:
  - name: Prometheus
    type: prometheus
    uid: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # Match Prometheus' scrape interval so $__rate_interval covers at least four scrapes.
      timeInterval: 15s
      httpMethod: POST
