"""A fake LLM judge: an OpenAI-compatible `POST /v1/chat/completions` that reads the
paper's judge prompt and answers as a judge model would.

By default it answers the prompt's JSON, `correct: yes` when the `[correct_answer]` (its
first alternative; each of its comma-separated entities) is in the `[response]`, case
folded. `POST /_control/replies` with a
list of strings queues replies to send instead, one per request, in order — malformed
JSON, a refusal, a fenced verdict. `GET /_control/requests` lists the prompts received;
`POST /_control/reset` forgets both.

    python tests/fakes/judge.py --port 8766
"""

import argparse
import json
import re
import time
from typing import Any

import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route

REPLIES: list[str] = []
PROMPTS: list[str] = []
_FIELD = re.compile(
    r"^\[(question|response|correct_answer)\]: (.*?)(?=\n\n\[|\n\nYour judgement)", re.S | re.M
)


def _verdict(prompt: str) -> str:
    fields = dict(_FIELD.findall(prompt))
    response, gold = fields.get("response", ""), fields.get("correct_answer", "")
    # The first accepted answer; one that names several entities needs every one.
    parts = gold.split(" (also accepted: ")[0].split(", ")
    correct = all(part and part.casefold() in response.casefold() for part in parts)
    return json.dumps(
        {
            "extracted_final_answer": response[:80] or "None",
            "reasoning": "The response names the correct answer."
            if correct
            else "The response does not name the correct answer.",
            "correct": "yes" if correct else "no",
            "confidence": 90,
        }
    )


async def completions(request: Request) -> JSONResponse:
    body: dict[str, Any] = await request.json()
    prompt = str(body["messages"][-1]["content"])
    PROMPTS.append(prompt)
    reply = REPLIES.pop(0) if REPLIES else _verdict(prompt)
    return JSONResponse(
        {
            "id": f"chatcmpl-fake-{len(PROMPTS)}",
            "object": "chat.completion",
            "created": int(time.time()),
            "model": body.get("model", "fake-judge"),
            "choices": [
                {
                    "index": 0,
                    "message": {"role": "assistant", "content": reply},
                    "finish_reason": "stop",
                }
            ],
            "usage": {"prompt_tokens": 100, "completion_tokens": 30, "total_tokens": 130},
        }
    )


async def control_replies(request: Request) -> JSONResponse:
    replies = await request.json()
    if not isinstance(replies, list) or not all(isinstance(r, str) for r in replies):
        return JSONResponse({"error": "a JSON list of strings"}, 422)
    REPLIES.extend(replies)
    return JSONResponse({"queued": len(REPLIES)})


async def control_requests(request: Request) -> JSONResponse:
    return JSONResponse({"prompts": PROMPTS})


async def control_reset(request: Request) -> JSONResponse:
    REPLIES.clear()
    PROMPTS.clear()
    return JSONResponse({"reset": True})


async def healthz(request: Request) -> JSONResponse:
    return JSONResponse({"status": "ok"})


app = Starlette(
    routes=[
        Route("/v1/chat/completions", completions, methods=["POST"]),
        Route("/_control/replies", control_replies, methods=["POST"]),
        Route("/_control/requests", control_requests, methods=["GET"]),
        Route("/_control/reset", control_reset, methods=["POST"]),
        Route("/healthz", healthz, methods=["GET"]),
    ]
)


def main() -> None:
    parser = argparse.ArgumentParser(description="Fake LLM judge")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8766)
    args = parser.parse_args()
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")


if __name__ == "__main__":
    main()
