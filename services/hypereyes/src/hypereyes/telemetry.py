"""One way for every service to expose Prometheus metrics and to trace with OpenTelemetry."""

import logging
from typing import TYPE_CHECKING

from fastapi import FastAPI, Response
from opentelemetry import trace
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from hypereyes import multiprocess
from hypereyes.settings import ServiceSettings

if TYPE_CHECKING:
    from opentelemetry.sdk.trace import SpanProcessor, TracerProvider

#: Shared histogram buckets (seconds) for request and upstream latencies.
LATENCY_BUCKETS_S = (
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
    60.0,
)


def setup_tracing(
    service_name: str,
    settings: ServiceSettings,
    *,
    processor: "SpanProcessor | None" = None,
) -> "TracerProvider | None":
    """Install this process's tracer provider, when there is somewhere to send spans.

    Spans are exported over OTLP/HTTP when `OTEL_EXPORTER_OTLP_ENDPOINT` is set, and to
    `processor` when one is given (tests pass an in-memory exporter's). With neither, no
    provider is installed: OpenTelemetry's API then makes non-recording spans that cost
    next to nothing and still carry an incoming trace context on to outgoing calls.
    """
    if not settings.OTEL_EXPORTER_OTLP_ENDPOINT and processor is None:
        return None
    # The SDK and the OTLP exporter (protobuf, requests) are imported only here: a
    # service that sends no spans doesn't pay for them at every start.
    from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
    from opentelemetry.sdk.resources import SERVICE_NAME, Resource
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import BatchSpanProcessor

    resource = Resource.create({SERVICE_NAME: settings.OTEL_SERVICE_NAME or service_name})
    provider = TracerProvider(resource=resource)
    if settings.OTEL_EXPORTER_OTLP_ENDPOINT:
        endpoint = settings.OTEL_EXPORTER_OTLP_ENDPOINT.rstrip("/") + "/v1/traces"
        provider.add_span_processor(BatchSpanProcessor(OTLPSpanExporter(endpoint=endpoint)))
    if processor is not None:
        provider.add_span_processor(processor)
    trace.set_tracer_provider(provider)
    return provider


def mount_metrics(app: FastAPI) -> None:
    """Serve the process's metrics (or, run as several processes, the service's) in
    Prometheus text format at `GET /metrics`."""
    registry = multiprocess.registry()

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    # httpx logs every request URL at INFO, and upstream URLs can carry API keys.
    logging.getLogger("httpx").setLevel(logging.WARNING)
    logging.getLogger("httpcore").setLevel(logging.WARNING)
