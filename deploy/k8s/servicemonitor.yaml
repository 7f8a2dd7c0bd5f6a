# Prometheus Operator (monitoring.coreos.com, installed separately) scrapes every pod
# behind a Service labelled hypereyes.io/metrics=true. Job names are those of
# deploy/prometheus/prometheus.yml (gateway, orchestrator, search-adapter; vLLM as job
# `policy` with server=vllm), so the same rules and dashboards apply. Many Prometheus
# installs select ServiceMonitors by a label (e.g. `release: <helm release>`): add it here.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: hypereyes
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  jobLabel: app.kubernetes.io/name
  selector:
    matchLabels:
      app.kubernetes.io/part-of: hypereyes
      hypereyes.io/metrics: "true"
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
---
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: vllm
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: vllm
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      relabelings:
        - action: replace
          targetLabel: job
          replacement: policy
        - action: replace
          targetLabel: server
          replacement: vllm
