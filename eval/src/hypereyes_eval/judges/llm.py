"""The LLM judge: the paper's judge prompt to any OpenAI-compatible model, its JSON reply
parsed strictly — `extracted_final_answer`, `reasoning`, `correct` ("yes"/"no"),
`confidence` (0–100) — and asked again when it can't be (prose, a refusal, broken JSON).
Every reply is kept in the judgement (`raw`). A judge model that can't be asked is an
error (`JudgeUnavailable`), never a verdict."""

import json
import re
from typing import Annotated, Literal

import openai
from pydantic import BaseModel, BeforeValidator, Field, ValidationError

from hypereyes.protocol.prompts import judge_prompt
from hypereyes_eval.bench import Answer
from hypereyes_eval.judges import JudgeUnavailable, gold_text
from hypereyes_eval.records import Judgement

_FENCE = re.compile(r"^```(?:json)?\s*(.*?)\s*```$", re.S)


def _yes_no(value: object) -> object:
    return value.strip().lower() if isinstance(value, str) else value


def _percent(value: object) -> object:
    return value.strip().removesuffix("%") if isinstance(value, str) else value


class Verdict(BaseModel):
    extracted_final_answer: str
    reasoning: str
    correct: Annotated[Literal["yes", "no"], BeforeValidator(_yes_no)]
    confidence: Annotated[int, BeforeValidator(_percent), Field(ge=0, le=100)]


class Unparseable(ValueError):
    """The reply is not the judge's JSON."""


def parse(reply: str) -> Verdict:
    """The verdict in `reply`: one JSON object, alone (a ```json fence around it is fine)."""
    text = reply.strip()
    fenced = _FENCE.match(text)
    if fenced:
        text = fenced.group(1)
    try:
        return Verdict.model_validate(json.loads(text))
    except json.JSONDecodeError as exc:
        raise Unparseable(f"not JSON ({exc.msg})") from None
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "the reply"
        raise Unparseable(f"{where}: {first['msg']}") from None


class LLMJudge:
    def __init__(
        self, base_url: str, model: str, *, api_key: str | None = None, attempts: int = 3
    ) -> None:
        self.name = f"llm:{model}"
        self._model = model
        self._attempts = attempts
        self._client = openai.AsyncOpenAI(
            base_url=base_url, api_key=api_key or "none", timeout=120, max_retries=3
        )

    async def judge(self, question: str, response: str, answers: list[Answer]) -> Judgement:
        prompt = judge_prompt(question, response, gold_text(answers))
        raw: list[str] = []
        problem = ""
        for _ in range(self._attempts):
            try:
                reply = await self._ask(prompt)
            except openai.APIError as exc:  # after the SDK's own retries
                why = f"the judge model failed: {type(exc).__name__}: {exc}"
                raise JudgeUnavailable(why) from None
            raw.append(reply)
            try:
                verdict = parse(reply)
            except Unparseable as exc:
                problem = f"unparseable judge reply: {exc}"
                continue
            return Judgement(
                judge=self.name,
                correct=verdict.correct == "yes",
                extracted_final_answer=verdict.extracted_final_answer,
                reasoning=verdict.reasoning,
                confidence=verdict.confidence,
                raw=raw,
            )
        return Judgement(judge=self.name, correct=None, raw=raw, error=problem)

    async def _ask(self, prompt: str) -> str:
        completion = await self._client.chat.completions.create(
            model=self._model,
            messages=[{"role": "user", "content": prompt}],
            temperature=0,
        )
        return completion.choices[0].message.content or ""

    async def aclose(self) -> None:
        await self._client.close()
