"""Spans of the search adapter and the orchestrator worker, caught with the OpenTelemetry
SDK's in-memory exporter."""

from collections.abc import AsyncIterator, Sequence

import httpx
import pytest
from opentelemetry import propagate, trace
from opentelemetry.sdk.trace import ReadableSpan
from opentelemetry.sdk.trace.export import SimpleSpanProcessor
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
from redis.asyncio import Redis

from demo.mosaics import HERE, MOSAICS
from hypereyes.telemetry import setup_tracing
from hypereyes_harness.procs import SERVICE_AUTH, start_policy_sim, start_search_adapter
from hypereyes_orchestrator.app import create_app as worker_app
from hypereyes_orchestrator.client import OrchestratorClient
from hypereyes_orchestrator.settings import OrchestratorSettings
from hypereyes_search.app import create_app
from hypereyes_search.settings import SearchSettings
from tests.conftest import FAKE_SERPAPI_KEY

EXPORTER = InMemorySpanExporter()


def ancestors(span: ReadableSpan, spans: Sequence[ReadableSpan]) -> list[int]:
    by_id = {s.context.span_id: s for s in spans}
    chain = []
    while span.parent is not None and span.parent.span_id in by_id:
        chain.append(span.parent.span_id)
        span = by_id[span.parent.span_id]
    return chain


@pytest.fixture(scope="module", autouse=True)
def tracing() -> None:
    setup_tracing("hypereyes-search", SearchSettings(), processor=SimpleSpanProcessor(EXPORTER))


@pytest.fixture
async def adapter(redis_url: str, fake_serpapi: str, redis_sync: object) -> AsyncIterator[str]:
    settings = SearchSettings(
        REDIS_URL=redis_url,
        SEARCH_BACKEND="serpapi",
        SERPAPI_API_KEY=FAKE_SERPAPI_KEY,
        SERPAPI_BASE_URL=fake_serpapi,
    )
    app = create_app(settings)
    async with app.router.lifespan_context(app):
        yield app  # type: ignore[misc]


async def test_a_batch_continues_the_callers_trace_with_a_span_per_upstream_request(
    adapter: object,
) -> None:
    EXPORTER.clear()
    tracer = trace.get_tracer("test")
    with tracer.start_as_current_span("orchestrator turn") as caller:
        headers: dict[str, str] = dict(SERVICE_AUTH)
        propagate.inject(headers)
    transport = httpx.ASGITransport(app=adapter)  # type: ignore[arg-type]
    async with httpx.AsyncClient(transport=transport, base_url="http://adapter") as client:
        body = {"entries": [{"text": "Hubble"}, {"text": "Apollo 11"}]}
        response = await client.post("/v1/search", json=body, headers=headers)
    assert response.status_code == 200
    spans = {s.name: s for s in EXPORTER.get_finished_spans()}
    server = spans["POST /v1/search"]  # FastAPI's own server span
    assert server.kind == trace.SpanKind.SERVER
    assert server.context.trace_id == caller.get_span_context().trace_id
    assert server.parent is not None and server.parent.span_id == caller.get_span_context().span_id
    batch = spans["search.batch"]
    assert server.context.span_id in ancestors(batch, EXPORTER.get_finished_spans())
    assert batch.attributes is not None and batch.attributes["search.entries"] == 2
    upstream = [s for s in EXPORTER.get_finished_spans() if s.name == "serpapi google"]
    assert len(upstream) == 2  # one per upstream request
    for span in upstream:
        assert span.kind == trace.SpanKind.CLIENT
        assert batch.context.span_id in ancestors(span, EXPORTER.get_finished_spans())
        assert span.attributes is not None
        assert span.attributes["http.response.status_code"] == 200
        assert "api_key" not in str(span.attributes) and FAKE_SERPAPI_KEY not in str(
            span.attributes
        )


async def test_a_runs_spans_continue_the_submitters_trace_through_the_stream(
    redis_url: str, redis_sync: object
) -> None:
    """The worker runs in this process (for the in-memory exporter); policy-sim and the
    search adapter are real processes. The trace context travels in the stream entry."""
    sim, sim_url = start_policy_sim({})
    adapter, adapter_url = start_search_adapter({"REDIS_URL": redis_url})
    settings = OrchestratorSettings(
        REDIS_URL=redis_url, POLICY_URL=f"{sim_url}/v1", SEARCH_URL=adapter_url
    )
    app = worker_app(settings)
    connection = Redis.from_url(redis_url)
    try:
        async with app.router.lifespan_context(app):
            EXPORTER.clear()
            with trace.get_tracer("test").start_as_current_span("gateway request") as caller:
                run_id = await OrchestratorClient(connection).submit(
                    MOSAICS[0].question, [(HERE / MOSAICS[0].file).read_bytes()]
                )
            result = await OrchestratorClient(connection).wait(run_id)
    finally:
        await connection.aclose()
        sim.stop()
        adapter.stop()
    assert result.status == "completed"
    spans = EXPORTER.get_finished_spans()
    agent = next(s for s in spans if s.name == "invoke_agent hypereyes")
    assert agent.context.trace_id == caller.get_span_context().trace_id
    assert agent.parent is not None and agent.parent.span_id == caller.get_span_context().span_id
    chats = [s for s in spans if s.name == "chat hypereyes-policy-sim"]
    tools = [s for s in spans if s.name.startswith("execute_tool ")]
    assert len(chats) == 3 and [s.name for s in tools] == [
        "execute_tool image_search",
        "execute_tool text_search",
    ]
    for span in chats + tools:
        assert agent.context.span_id in ancestors(span, spans)
    assert all(int(str((s.attributes or {})["gen_ai.usage.input_tokens"])) > 0 for s in chats)
    assert (tools[0].attributes or {})["hypereyes.invocations"] == 2
