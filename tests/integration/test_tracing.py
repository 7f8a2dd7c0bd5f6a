"""One `/v1/ask` is one trace across processes: gateway → Redis stream → worker → `chat`
and `execute_tool` → search adapter → upstream, caught by a local OTLP/HTTP receiver."""

import base64
import http.server
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
from opentelemetry.proto.collector.trace.v1.trace_service_pb2 import ExportTraceServiceRequest

from demo.mosaics import HERE, MOSAICS
from hypereyes_harness.procs import SERVICE_TOKEN, start_fake_serpapi
from hypereyes_harness.stack import Stack, stack
from hypereyes_harness.supervisor import free_port, wait_until
from tests.conftest import FAKE_SERPAPI_KEY

TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"
ADAPTER_SEARCH = ("hypereyes-search", "POST /v1/search")
"""The adapter's span of one search request: the run makes two."""


@dataclass(frozen=True)
class Span:
    service: str
    name: str
    trace_id: str
    span_id: str
    parent_id: str
    attributes: dict[str, Any]
    start: int = 0
    """Nanoseconds since the epoch."""


class _Receiver(http.server.BaseHTTPRequestHandler):
    spans: list[Span]

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        request = ExportTraceServiceRequest.FromString(body)
        for resource in request.resource_spans:
            attrs = {a.key: a.value.string_value for a in resource.resource.attributes}
            for scope in resource.scope_spans:
                for span in scope.spans:
                    self.spans.append(
                        Span(
                            service=attrs.get("service.name", ""),
                            name=span.name,
                            trace_id=span.trace_id.hex(),
                            span_id=span.span_id.hex(),
                            parent_id=span.parent_span_id.hex(),
                            attributes={a.key: _value(a.value) for a in span.attributes},
                            start=span.start_time_unix_nano,
                        )
                    )
        self.send_response(200)
        self.send_header("Content-Type", "application/x-protobuf")
        self.end_headers()

    def log_message(self, format: str, *args: object) -> None:
        return None


def _value(value: Any) -> Any:
    kind = value.WhichOneof("value")
    return getattr(value, kind) if kind else None


@pytest.fixture(scope="module")
def received() -> Iterator[tuple[str, list[Span]]]:
    spans: list[Span] = []
    handler = type("Receiver", (_Receiver,), {"spans": spans})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", free_port()), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}", spans
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def hx(received: tuple[str, list[Span]]) -> Iterator[Stack]:
    fake, fake_url = start_fake_serpapi()
    common = {"OTEL_EXPORTER_OTLP_ENDPOINT": received[0], "OTEL_BSP_SCHEDULE_DELAY": "100"}
    adapter = {
        "SEARCH_BACKEND": "serpapi",
        "SERPAPI_API_KEY": FAKE_SERPAPI_KEY,
        "SERPAPI_BASE_URL": fake_url,
        "SEARCH_URL_SIGNING_KEY": "test-signing-key",
    }
    try:
        with stack(common_env=common, adapter_env=adapter) as running:
            yield running
    finally:
        fake.stop()


def ancestors(span: Span, spans: list[Span]) -> list[str]:
    by_id = {s.span_id: s for s in spans}
    chain = []
    while span.parent_id in by_id:
        span = by_id[span.parent_id]
        chain.append(span.name)
    return chain


def test_one_ask_is_one_trace_from_the_gateway_to_the_upstream(
    hx: Stack, received: tuple[str, list[Span]]
) -> None:
    image = base64.b64encode((HERE / MOSAICS[0].file).read_bytes()).decode()
    body = {"question": MOSAICS[0].question, "images": [{"data": image}]}
    headers = {**hx.headers(), "traceparent": f"00-{TRACE_ID}-00f067aa0ba902b7-01"}
    answer = httpx.post(f"{hx.gateway}/v1/ask", json=body, headers=headers, timeout=60).json()
    assert answer["status"] == "completed" and answer["tool_rounds"] == 2
    spans = received[1]

    def traced() -> list[Span]:
        return [s for s in spans if s.trace_id == TRACE_ID]

    def complete() -> bool:
        names = [s.name for s in traced()]
        # Each service exports in batches of its own: the adapter's second search may come
        # after every other span.
        searches = [s for s in traced() if (s.service, s.name) == ADAPTER_SEARCH]
        return (
            names.count("chat hypereyes-policy-sim") == 3
            and len(searches) == 2
            and {
                "POST /v1/ask",
                "invoke_agent hypereyes",
                "execute_tool image_search",
                "execute_tool text_search",
                "serpapi google_lens",
                "serpapi google",
            }
            <= set(names)
        )

    wait_until(complete, timeout_s=30, what="the run's spans from every service")
    trace = traced()
    by_name = {s.name: s for s in trace}
    gateway = by_name["POST /v1/ask"]
    assert gateway.service == "hypereyes-gateway"
    assert gateway.parent_id == "00f067aa0ba902b7"  # the caller's span, from traceparent
    agent = by_name["invoke_agent hypereyes"]
    assert agent.service == "hypereyes-orchestrator"
    assert "POST /v1/ask" in ancestors(agent, trace)  # through the stream entry
    children = [s for s in trace if s.parent_id == agent.span_id]
    assert sorted(s.name for s in children if s.service == "hypereyes-orchestrator") == [
        "chat hypereyes-policy-sim",
        "chat hypereyes-policy-sim",
        "chat hypereyes-policy-sim",
        "execute_tool image_search",
        "execute_tool text_search",
    ]
    chats = sorted((s for s in children if s.name.startswith("chat ")), key=lambda s: s.start)
    for chat in chats:
        assert chat.attributes["gen_ai.operation.name"] == "chat"
        assert chat.attributes["gen_ai.usage.input_tokens"] > 0
    # The mosaic's bytes once, then its uuid; its 2 crops' bytes once, then theirs.
    sent = [
        (c.attributes["hypereyes.images.data"], c.attributes["hypereyes.images.uuid"])
        for c in chats
    ]
    assert sent == [(1, 0), (2, 1), (0, 3)]
    assert [s.name for s in children if s.service == "hypereyes-search"] == [ADAPTER_SEARCH[1]] * 2
    for upstream in (s for s in trace if s.name.startswith("serpapi ")):
        chain = ancestors(upstream, trace)
        assert chain[:2] == [
            "search image" if "lens" in upstream.name else "search text",
            "search.batch",
        ]
        assert {"POST /v1/search", "invoke_agent hypereyes", "POST /v1/ask"} <= set(chain)
        assert FAKE_SERPAPI_KEY not in str(upstream.attributes)
    # No secret on any span: neither SerpAPI's key nor the token our services send.
    for span in trace:
        assert SERVICE_TOKEN not in str(span.attributes), span.name
