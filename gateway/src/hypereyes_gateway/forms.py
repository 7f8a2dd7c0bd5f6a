"""The `/v1/ask` body, read by hand because it comes in two shapes: JSON (`AskRequest`) or
a multipart form (the question and options as fields, the images as uploaded files)."""

from typing import Any

from fastapi import Request
from pydantic import ValidationError
from pydantic_core import from_json
from starlette.datastructures import FormData, UploadFile

from hypereyes.errors import describe_location
from hypereyes_api.v1 import AskRequest
from hypereyes_gateway.errors import ApiError
from hypereyes_gateway.gateway import ImageSource
from hypereyes_gateway.openapi import inline_schema

FORM_FIELDS = ("question", "session_id", "options")
MAX_FILES = 51
"""One more than a run may hold: up to there, too many images get the gateway's message."""
MAX_FIELDS = 20

FORM_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["question"],
    "properties": {
        "question": {"type": "string"},
        "image": {
            "type": "array",
            "items": {"type": "string", "format": "binary"},
            "description": "The images, one file part each.",
        },
        "session_id": {"type": "string"},
        "options": {"type": "string", "description": "`AskOptions` as JSON."},
    },
}
ASK_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": inline_schema(AskRequest)},
            "multipart/form-data": {"schema": FORM_SCHEMA},
        },
    }
}
"""`openapi_extra` for the route: both shapes of the body."""


async def ask_body(request: Request) -> tuple[AskRequest, list[ImageSource]]:
    """The request and its uploaded images (none for JSON)."""
    content_type = request.headers.get("content-type", "")
    if content_type.startswith("multipart/form-data"):
        form = await request.form(max_files=MAX_FILES, max_fields=MAX_FIELDS)
        try:
            return await _form(form)
        finally:
            await form.close()
    if not content_type.startswith("application/json"):
        raise ApiError(
            415,
            "send JSON (Content-Type: application/json) or a form (multipart/form-data)",
            reason="invalid",
        )
    try:
        return AskRequest.model_validate_json(await request.body()), []
    except ValidationError as exc:
        raise _invalid(exc) from None


async def _form(form: FormData) -> tuple[AskRequest, list[ImageSource]]:
    unknown = sorted(set(form.keys()) - {"image", *FORM_FIELDS})
    if unknown:
        raise _form_error(
            f"unknown form part `{unknown[0]}`: images go in `image` parts, the rest in "
            "`question`, `session_id` and `options` (JSON)",
            unknown[0],
        )
    uploads: list[ImageSource] = []
    for n, part in enumerate(form.getlist("image")):
        if not isinstance(part, UploadFile):
            raise _form_error("`image` parts must be files", "image")
        uploads.append((f"image[{n}] ({part.filename or 'unnamed'})", await part.read()))
    fields: dict[str, Any] = {}
    for name in FORM_FIELDS:
        value = form.get(name)
        if isinstance(value, UploadFile):
            raise _form_error(f"`{name}` must be a text field, not a file", name)
        if value is not None:
            fields[name] = value
    if "question" not in fields:
        raise _form_error("the form has no `question` field", "question")
    try:
        if "options" in fields:
            # pydantic's parser: bounded nesting (json.loads recurses until it crashes).
            fields["options"] = from_json(fields["options"])
        return AskRequest.model_validate(fields), uploads
    except ValidationError as exc:
        raise _invalid(exc) from None
    except ValueError as exc:
        raise _form_error(f"`options` is not valid JSON ({exc})", "options") from None


def _form_error(message: str, param: str) -> ApiError:
    return ApiError(422, message, param=param, reason="invalid")


def _invalid(exc: ValidationError) -> ApiError:
    first = exc.errors()[0]
    if first.get("type") == "json_invalid":
        detail = (first.get("ctx") or {}).get("error")
        why = f" ({detail})" if detail else ""
        return ApiError(422, f"the body is not valid JSON{why}", reason="invalid")
    param = describe_location(first.get("loc", ()))
    more = f" (and {exc.error_count() - 1} more problems)" if exc.error_count() > 1 else ""
    return ApiError(
        422, f"{param}: {first.get('msg', 'invalid')}{more}", param=param, reason="invalid"
    )
