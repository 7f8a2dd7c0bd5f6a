"""What the OpenAPI document says beyond what FastAPI sees in a route's signature: the
errors each route answers, with their body (OpenAI's on the OpenAI paths), streams, and
request bodies a route reads itself."""

from dataclasses import dataclass
from typing import Any, get_args

from fastapi import FastAPI
from fastapi.encoders import jsonable_encoder
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from hypereyes.errors import ErrorResponse
from hypereyes.openai_chat import OpenAIErrorResponse
from hypereyes_api.events import EVENT_MODELS
from hypereyes_api.v1 import AskResponse, StreamError
from hypereyes_gateway.openai.chat.protocol import Chunk
from hypereyes_gateway.openai.responses.protocol import RESPONSE_EVENTS

Responses = dict[int | str, dict[str, Any]]
OPENAPI_VERSION = "3.2.0"
"""3.2, for its `itemSchema`: what each event of a stream is (3.1 has no field for it)."""
COMPONENTS = "#/components/schemas/"
DONE = "[DONE]"
"""The data of OpenAI's last event."""

_RETRY_AFTER = {
    "Retry-After": {
        "description": "Seconds to wait before retrying.",
        "schema": {"type": "integer"},
    }
}
_ERRORS: dict[int, dict[str, Any]] = {
    400: {"description": "The request can't be parsed, or asks for what is not supported."},
    401: {
        "description": "No valid API key: send `Authorization: Bearer <key>`.",
        "headers": {"WWW-Authenticate": {"schema": {"type": "string"}}},
    },
    403: {
        "description": "Not allowed here: recording an evaluation's searches on a gateway "
        "that does not (`GATEWAY_SEARCH_RECORDING`)."
    },
    404: {"description": "No such run, session or model (unknown, expired, or another key's)."},
    409: {
        "description": "The session's last question is still being answered: ask the "
        "follow-up once it has its answer."
    },
    410: {"description": "The session's images have expired: start a new session."},
    413: {"description": "The request body is over the size limit."},
    415: {"description": "The body is neither JSON nor a multipart form."},
    422: {"description": "A field is invalid: `error.param` names it, `error.message` says why."},
    429: {
        "description": "Over a limit (requests per minute, runs at once, the backlog).",
        "headers": _RETRY_AFTER,
    },
    502: {"description": "The run failed, was cancelled or has no result."},
    503: {
        "description": "Not available: no orchestrator worker is alive (or Redis is down).",
        "headers": _RETRY_AFTER,
    },
    504: {"description": "The run did not finish in time; it may still be followed."},
}


def errors(*statuses: int) -> Responses:
    """The errors a route answers, with the common error body."""
    return {status: {"model": ErrorResponse, **_ERRORS[status]} for status in statuses}


def openai_errors(*statuses: int) -> Responses:
    """The errors an OpenAI-compatible route answers, with OpenAI's error body. Any other
    4xx has that body too; saying so also keeps FastAPI from documenting a 422 of its own
    for a route with a body (invalid input is a 400 on these paths)."""
    other = {"model": OpenAIErrorResponse, "description": "Any other refusal."}
    return {status: {"model": OpenAIErrorResponse, **_ERRORS[status]} for status in statuses} | {
        "4XX": other
    }


@dataclass(frozen=True)
class Event:
    """One kind of event of a stream: its `event:` (None: the stream's events name none,
    as OpenAI's chat chunks), its `data:` (JSON of a model, of one of several models, or a
    literal string) and whether it has an `id:`."""

    event: str | None
    data: type[BaseModel] | tuple[type[BaseModel], ...] | str
    id: bool = False

    @property
    def models(self) -> tuple[type[BaseModel], ...]:
        return () if isinstance(self.data, str) else _models(self.data)


def _models(data: type[BaseModel] | tuple[type[BaseModel], ...]) -> tuple[type[BaseModel], ...]:
    return data if isinstance(data, tuple) else (data,)


_RUN_EVENTS = tuple(
    Event(kind, AskResponse if kind == "run.finished" else model, id=True)
    for kind, model in EVENT_MODELS.items()
)
RUN_STREAM = (*_RUN_EVENTS, Event("stream.error", StreamError))
"""A run's events, each `id:` its stream id (for `Last-Event-ID`), `run.finished` carrying
the run as `GET /v1/runs/{id}` answers it; or, cut off, `stream.error` last."""
ASK_STREAM = (Event("run.queued", AskResponse), *RUN_STREAM)
"""`/v1/ask`'s: the run as queued first, without an id (it is not one of the run's events)."""
CHAT_STREAM = (Event(None, (Chunk, OpenAIErrorResponse)), Event(None, DONE))
"""OpenAI's: chunks (or, cut off, the error) and then `[DONE]`, with no `event:` or `id:`."""
RESPONSE_STREAM = tuple(Event(kind, model) for kind, model in RESPONSE_EVENTS.items())
"""The Responses API's events, each `event:` its data's `type`."""

STREAMED = tuple(
    dict.fromkeys(
        model
        for stream in (ASK_STREAM, CHAT_STREAM, RESPONSE_STREAM)
        for event in stream
        for model in event.models
    )
)
"""The models of the streams' data: their schemas join the document's components
(`install`), where nothing else puts them (FastAPI sees no stream's models)."""


def _components(models: tuple[type[BaseModel], ...]) -> tuple[dict[type[BaseModel], str], Any]:
    """Each of `models`' reference, and the schemas by name of `models` as they are sent
    and of the models they hold, written as FastAPI writes the document (no null values)."""
    refs, top = models_json_schema(
        [(model, "serialization") for model in models], ref_template=COMPONENTS + "{model}"
    )
    by_model = {model: refs[model, "serialization"]["$ref"] for model in models}
    return by_model, jsonable_encoder(top.get("$defs", {}), exclude_none=True)


_REFS, _SCHEMAS = _components(STREAMED)


def event_stream(description: str, events: tuple[Event, ...]) -> Responses:
    """A 200 that is (also) a stream of Server-Sent Events, each of `events`: OpenAPI 3.2's
    `itemSchema` gives the schema of one event (`event`, `data`, `id`, `retry`, as the SSE
    parser hands them over), one of `events` as its `event` tells, the schema of its JSON
    `data` as `contentSchema`. Keep-alive comments are not events."""
    return {
        200: {
            "description": description,
            "content": {"text/event-stream": {"itemSchema": item_schema(events)}},
        }
    }


def item_schema(events: tuple[Event, ...]) -> dict[str, Any]:
    """One Server-Sent Event of a stream of `events`, as OpenAPI 3.2 describes SSE."""
    sse: dict[str, Any] = {
        "type": "object",
        "properties": {
            "event": {"type": "string"},
            "data": {"type": "string"},
            "id": {"type": "string"},
            "retry": {"type": "integer", "minimum": 0},
        },
        "required": ["data"],
    }
    return sse | {"oneOf": [_one(event, events) for event in events]}


def _one(event: Event, events: tuple[Event, ...]) -> dict[str, Any]:
    properties: dict[str, Any] = {}
    required = ["data"]
    if event.event is not None:
        properties["event"] = {"const": event.event}
        required.insert(0, "event")
    if isinstance(event.data, str):
        properties["data"] = {"const": event.data}
    else:
        schemas = [_data_schema(model, event.event) for model in _models(event.data)]
        data: dict[str, Any] = {
            "type": "string",
            "contentMediaType": "application/json",
            "contentSchema": schemas[0] if len(schemas) == 1 else {"anyOf": schemas},
        }
        # Told apart from a literal `data:` of the same `event:` (chat's `[DONE]`).
        literals = [e.data for e in events if e.event == event.event and isinstance(e.data, str)]
        if literals:
            data["not"] = {"enum": literals}
        properties["data"] = data
    if event.id:
        properties["id"] = {"type": "string", "pattern": r"^\d+-\d+$"}
        required.append("id")
    return {"properties": properties, "required": required}


def _data_schema(model: type[BaseModel], event: str | None) -> dict[str, Any]:
    """`model`'s schema, by reference; where its `type` is one of several, `event`'s."""
    ref = {"$ref": _REFS[model]}
    field = model.model_fields.get("type")
    kinds = get_args(field.annotation) if field is not None else ()
    if event is None or len(kinds) < 2 or event not in kinds:
        return ref
    return {"allOf": [ref, {"properties": {"type": {"const": event}}}]}


def run_event_stream(description: str, *, queued: bool = False) -> Responses:
    """A 200 that is (also) a run's events as Server-Sent Events (`RUN_STREAM`; with
    `queued`, `ASK_STREAM`): each frame's `event:` is the event's type, `data:` the event
    as JSON and `id:` its stream id (for `Last-Event-ID`). The last, `run.finished`,
    carries the run as `GET /v1/runs/{id}` answers it; with `queued`, so does a first
    `run.queued`, without an id."""
    return event_stream(description, ASK_STREAM if queued else RUN_STREAM)


def install(app: FastAPI) -> None:
    """Make `app`'s document an OpenAPI 3.2 one (`itemSchema` is 3.2's: 3.1's schema of
    the document refuses it), with the models of the streams' data among its components."""
    app.openapi_version = OPENAPI_VERSION
    generate = app.openapi

    def document() -> dict[str, Any]:
        spec = generate()
        schemas = spec.setdefault("components", {}).setdefault("schemas", {})
        for name, schema in _SCHEMAS.items():
            if schemas.setdefault(name, schema) != schema:
                raise ValueError(f"two schemas named {name} in the OpenAPI document")
        return spec

    app.openapi = document  # type: ignore[method-assign]


def inline_schema(model: type[BaseModel]) -> dict[str, Any]:
    """`model`'s JSON schema with its definitions in place, for a request body that a
    route reads itself: FastAPI does not see it, so nothing puts its definitions among the
    document's components for a `$ref` to find. (`model` must not be recursive.)"""
    schema = model.model_json_schema()
    definitions = schema.pop("$defs", {})

    def resolve(node: Any) -> Any:
        if isinstance(node, list):
            return [resolve(item) for item in node]
        if not isinstance(node, dict):
            return node
        ref = node.get("$ref")
        if isinstance(ref, str):
            rest = {k: v for k, v in node.items() if k != "$ref"}
            return resolve(definitions[ref.removeprefix("#/$defs/")]) | resolve(rest)
        return {key: resolve(value) for key, value in node.items()}

    resolved: dict[str, Any] = resolve(schema)
    return resolved
