"""A conversation kept with its runs instead of in a session: the Responses API's chain of
`previous_response_id`s, each response continuing one before it.

A run asked in a chain records what it was asked with in its metadata: `context`, the
earlier exchanges it was given (a JSON list of [question, answer], cleaned and within
`GATEWAY_MAX_CONTEXT_CHARS`, as the policy read them), and `asked`, its question as the
chain names it (with the images it brought, when it brought any). Its images are its
own request's: the chain's before it, then its own, in order. A question continuing that
run is asked with exactly that context, the run's own exchange, and its images: the chain
that ends at the run, whatever else continued it or an earlier response, so branches
never mix. Nothing is shared and nothing written but the new run: two requests
continuing one response at once each read it alone, on any gateway replica, and a
response is continued as long as its run is kept (`ORCH_RUN_TTL_S`).
"""

import json
from collections.abc import Sequence
from dataclasses import dataclass

from hypereyes_api.runs import RunInfo
from hypereyes_gateway.sessions import MAX_HISTORY

CONTEXT, ASKED = "context", "asked"


@dataclass(frozen=True)
class Earlier:
    """What a question continues: the images before it (sha256, in the order they came)
    and the earlier exchanges (question, answer), oldest first."""

    images: Sequence[str] = ()
    exchanges: Sequence[tuple[str, str]] = ()

    @classmethod
    def after(cls, info: RunInfo) -> "Earlier":
        """What a question continuing the ended run `info` sees: the run's context, then its
        own exchange when it answered (the newest `MAX_HISTORY` exchanges, as a session
        keeps), and all its images."""
        metadata = info.request.metadata
        exchanges = _exchanges(metadata.get(CONTEXT))
        asked = metadata.get(ASKED) or metadata.get("question")
        answer = info.result.answer if info.result is not None else None
        if asked and answer:
            exchanges.append((asked, answer))
        return cls(tuple(info.request.images), tuple(exchanges[-MAX_HISTORY:]))


def recorded(history: Sequence[tuple[str, str]], asked: str, question: str) -> dict[str, str]:
    """The metadata a run of a chain keeps for whoever continues it: the exchanges it was
    given (`history`) and, when it differs from the `question` as asked, its question as
    the chain names it (`asked`)."""
    tags = {CONTEXT: json.dumps(list(history), ensure_ascii=False)} if history else {}
    if asked != question:
        tags[ASKED] = asked
    return tags


def _exchanges(raw: str | None) -> list[tuple[str, str]]:
    try:
        pairs = json.loads(raw) if raw else []
    except ValueError:
        return []
    if not isinstance(pairs, list):
        return []
    return [
        (q, a)
        for q, a in (p for p in pairs if isinstance(p, list) and len(p) == 2)
        if isinstance(q, str) and isinstance(a, str)
    ]
