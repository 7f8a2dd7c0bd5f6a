"""The gateway's OpenAPI document is one a client can be generated from: a third-party
validator accepts it, every reference in it resolves, and every status the bad-input
table gets from a route is documented for that route, with the error body of its path."""

import re
from collections.abc import Iterator
from typing import Any, get_args

import pytest
from openapi_spec_validator import validate

from hypereyes_api.events import EVENT_MODELS, EventType
from hypereyes_api.v1 import AskResponse
from hypereyes_gateway.app import create_app
from hypereyes_gateway.auth import digest
from hypereyes_gateway.errors import OPENAI_PATHS
from hypereyes_gateway.settings import GatewaySettings
from tests.integration.test_gateway_bad_input import CASES, Req

COMPONENTS = "#/components/schemas/"


@pytest.fixture(scope="module")
def spec() -> dict[str, Any]:
    # Building the app connects to nothing: the document needs no Redis.
    return create_app(GatewaySettings(HYPEREYES_API_KEYS=digest("k"))).openapi()


def refs(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        if isinstance(node.get("$ref"), str):
            yield node["$ref"]
        for value in node.values():
            yield from refs(value)
    elif isinstance(node, list):
        for item in node:
            yield from refs(item)


def resolve(spec: dict[str, Any], ref: str) -> Any:
    assert ref.startswith("#/"), f"{ref} points outside the document"
    node: Any = spec
    for part in ref.removeprefix("#/").split("/"):
        key = part.replace("~1", "/").replace("~0", "~")
        assert isinstance(node, dict) and key in node, f"{ref} does not resolve"
        node = node[key]
    return node


def operation(spec: dict[str, Any], method: str, path: str) -> tuple[str, dict[str, Any]]:
    """The template a concrete path matches, and its operation for `method`."""
    path = path.partition("?")[0]
    for template, operations in spec["paths"].items():
        if re.fullmatch(re.sub(r"\{[^}/]+\}", "[^/]+", template), path):
            found: dict[str, Any] = operations[method.lower()]
            return template, found
    raise AssertionError(f"{method} {path} is not in the document")


def test_a_third_party_validator_accepts_the_document(spec: dict[str, Any]) -> None:
    validate(spec)


def test_every_reference_resolves(spec: dict[str, Any]) -> None:
    found = set(refs(spec))
    assert f"{COMPONENTS}ChatRequest" in found
    for ref in found:
        resolve(spec, ref)


def test_the_ask_body_is_documented_as_json_and_as_a_form(spec: dict[str, Any]) -> None:
    content = spec["paths"]["/v1/ask"]["post"]["requestBody"]["content"]
    json_body = content["application/json"]["schema"]
    assert {"question", "images", "session_id", "options"} <= set(json_body["properties"])
    assert "max_turns" in json_body["properties"]["options"]["properties"]
    form = content["multipart/form-data"]["schema"]
    assert form["required"] == ["question"] and form["properties"]["image"]["type"] == "array"


@pytest.mark.parametrize(("req", "status"), [pytest.param(*c.values[:2], id=c.id) for c in CASES])
def test_what_the_bad_input_table_gets_is_documented(
    spec: dict[str, Any], req: Req, status: int
) -> None:
    path = req.path.format(run="run_1", response="resp_1")
    template, documented = operation(spec, req.method, path)
    assert str(status) in documented["responses"], f"{req.method} {template} answers {status}"


def test_every_error_is_documented_with_its_paths_body(spec: dict[str, Any]) -> None:
    for template, operations in spec["paths"].items():
        body = "OpenAIErrorResponse" if template.startswith(OPENAI_PATHS) else "ErrorResponse"
        for method, documented in operations.items():
            for status, response in documented["responses"].items():
                if status.startswith("2"):
                    continue
                schema = response["content"]["application/json"]["schema"]
                assert schema == {"$ref": COMPONENTS + body}, (method, template, status)


@pytest.mark.parametrize(
    ("method", "path"), [("post", "/v1/ask"), ("get", "/v1/runs/{run_id}/events")]
)
def test_a_run_stream_documents_every_events_data(
    spec: dict[str, Any], method: str, path: str
) -> None:
    media = spec["paths"][path][method]["responses"]["200"]["content"]["text/event-stream"]
    branches = media["itemSchema"]["oneOf"]
    documented = {branch["properties"]["event"]["const"]: branch for branch in branches}
    # /v1/ask opens with run.queued, the run as queued, before the run's own events; a
    # stream cut off ends with stream.error.
    opening = ["run.queued"] if path == "/v1/ask" else []
    assert list(documented) == [*opening, *get_args(EventType), "stream.error"]

    def data(kind: str) -> Any:
        return resolve(spec, documented[kind]["properties"]["data"]["contentSchema"]["$ref"])

    if opening:
        assert set(data("run.queued")["properties"]) == set(AskResponse.model_fields)
        assert "id" not in documented["run.queued"]["required"]
    for kind, model in EVENT_MODELS.items():
        shown = AskResponse if kind == "run.finished" else model
        assert set(data(kind)["properties"]) == set(shown.model_fields), kind
        assert "id" in documented[kind]["required"], kind
    assert set(data("stream.error")["properties"]) == {"message", "run_id"}
    regions = resolve(
        spec, data("tool.started")["properties"]["regions"]["anyOf"][0]["items"]["$ref"]
    )
    assert {"image_id", "box"} <= set(regions["properties"])
