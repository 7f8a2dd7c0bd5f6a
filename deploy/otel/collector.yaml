# OpenTelemetry collector for the HyperEyes stack: traces in over OTLP (HTTP 4318 from our
# services, gRPC 4317 from vLLM), out to Jaeger over OTLP/gRPC and to the debug log.
# docker-compose.yml mounts this at /etc/otelcol-contrib/config.yaml.
#
#   otelcol-contrib validate --config=deploy/otel/collector.yaml
extensions:
  health_check:
    endpoint: 0.0.0.0:13133

receivers:
  otlp:
    protocols:
      grpc:
        endpoint: 0.0.0.0:4317
      http:
        endpoint: 0.0.0.0:4318

processors:
  # First in the pipeline: refuse data (the senders retry) before the container's 512 MiB
  # limit is reached.
  memory_limiter:
    check_interval: 1s
    limit_mib: 400
    spike_limit_mib: 100
  batch:
    send_batch_size: 1024
    timeout: 1s

exporters:
  otlp/jaeger:
    endpoint: jaeger:4317
    tls:
      insecure: true
  debug:
    verbosity: basic

service:
  extensions: [health_check]
  pipelines:
    traces:
      receivers: [otlp]
      processors: [memory_limiter, batch]
      exporters: [otlp/jaeger, debug]
