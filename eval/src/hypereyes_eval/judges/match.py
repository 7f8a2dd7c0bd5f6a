"""The offline judge: normalised exact match or containment over every gold answer, and
token F1 as MMSearch scores it.

Normalised: Unicode NFKC, case folded, punctuation and the articles a, an, the out, white
space collapsed. A response is correct when, for some gold answer, it equals it or
contains it as whole words; a gold answer that lists entities needs every one of them.
"""

import re
import unicodedata
from collections import Counter

from hypereyes_eval.bench import Answer
from hypereyes_eval.records import Judgement

_ARTICLES = re.compile(r"\b(?:a|an|the)\b")


def normalize(text: str) -> str:
    text = unicodedata.normalize("NFKC", text).casefold()
    text = "".join(" " if unicodedata.category(c).startswith("P") else c for c in text)
    return " ".join(_ARTICLES.sub(" ", text).split())


def contains(response: str, gold: str) -> bool:
    """`gold` in `response` as whole words, both normalised; a blank gold never matches."""
    gold = normalize(gold)
    return bool(gold) and f" {gold} " in f" {normalize(response)} "


def f1(response: str, gold: str) -> float:
    predicted, expected = normalize(response).split(), normalize(gold).split()
    common = sum((Counter(predicted) & Counter(expected)).values())
    if not common:
        return 0.0
    precision, recall = common / len(predicted), common / len(expected)
    return 2 * precision * recall / (precision + recall)


def is_correct(response: str, answer: Answer) -> bool:
    parts = [answer] if isinstance(answer, str) else answer
    return all(contains(response, part) for part in parts)


class MatchJudge:
    name = "match"

    async def judge(self, question: str, response: str, answers: list[Answer]) -> Judgement:
        golds = [a if isinstance(a, str) else " ".join(a) for a in answers]
        return Judgement(
            judge=self.name,
            correct=any(is_correct(response, answer) for answer in answers),
            f1=round(max(f1(response, gold) for gold in golds), 4),
        )

    async def aclose(self) -> None:
        return None
