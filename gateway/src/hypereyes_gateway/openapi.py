"""What the OpenAPI document says beyond what FastAPI sees in a route's signature: the
errors each route answers, with their body (OpenAI's on the OpenAI paths), streams, and
request bodies a route reads itself."""

from typing import Any

from pydantic import BaseModel

from hypereyes.errors import ErrorResponse
from hypereyes.openai_chat import OpenAIErrorResponse
from hypereyes_gateway.api import AskResponse
from hypereyes_orchestrator.events import EVENT_MODELS

Responses = dict[int | str, dict[str, Any]]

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


def event_stream(description: str) -> Responses:
    """A 200 that is (also) a stream of Server-Sent Events."""
    return {
        200: {
            "description": description,
            "content": {"text/event-stream": {"schema": {"type": "string"}}},
        }
    }


def run_event_stream(description: str, *, queued: bool = False) -> Responses:
    """A 200 that is (also) a run's events as Server-Sent Events: each frame's `event:` is
    the event's type, `data:` the event as JSON and `id:` its stream id (for
    `Last-Event-ID`); `x-events` gives the schema of each type's data. The last,
    `run.finished`, carries the run as `GET /v1/runs/{id}` answers it; with `queued`, so
    does a first `run.queued`, without an id."""
    response = event_stream(description)
    media = response[200]["content"]["text/event-stream"]
    kinds: dict[str, type[BaseModel]] = {"run.queued": AskResponse} if queued else {}
    kinds |= {
        kind: AskResponse if kind == "run.finished" else model
        for kind, model in EVENT_MODELS.items()
    }
    media["x-events"] = {kind: inline_schema(model) for kind, model in kinds.items()}
    return response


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
