"""A model-free policy that still exercises the whole pipeline with real parallel fan-out.

1. Look: find the cells of a mosaic (or take the whole image) and search them all in one
   UGS `image_search`.
2. Read: one `text_search` batching each entity title that came back with the question's
   keywords.
3. Answer every entity it found: its name (the image result's title) and the sentence
   of its best text result (else image result) that shares most words with the question.

A turn that finds the "no tool calls remaining" hint answers at once. It reads both
observation profiles (`hypereyes` and `plain`).
"""

import json
import re
from collections.abc import Sequence

from hypereyes.openai_chat import ChatMessage, VLLMChatRequest
from hypereyes_policy_sim.policies import PolicyError
from hypereyes_policy_sim.policies.grid import grid_cells
from hypereyes_policy_sim.tokens import decode_data_url

_IMAGE_BLOCK = re.compile(
    r"\[ ?(img_\d+) (?:图像搜索结果|image search results)\]: ?\n(.*?)(?=\n\[ ?img_\d+ |\Z)", re.S
)
_TITLE = re.compile(r"(?:标题|Title): (.*)")
_CONTENT = re.compile(r"(?:内容|Content): (.*)")
_TEXT_RESULTS = re.compile(r"\[(?:查询词|Query) \d+\]")
_TEXT_BLOCK = re.compile(r"\[(?:查询词|Query) \d+\]: (.*?)(?=\[(?:查询词|Query) \d+\]: |\Z)", re.S)
_NO_CALLS_LEFT = ("您不能再调用工具了", "you have no tool calls remaining")
_WORD = re.compile(r"[\w'-]+")
_STOPWORDS = frozenset(
    re.findall(
        r"\w+",
        "a an and are as at be by did do does for from had has have how in is it its of on "
        "or the these this those to was were what when where which who whom whose why with",
    )
)
_MAX_KEYWORDS = 5


def _keywords(question: str) -> str:
    words = [w for w in _WORD.findall(question) if w.lower() not in _STOPWORDS and len(w) > 2]
    return " ".join(words[:_MAX_KEYWORDS])


def _tool_call(name: str, arguments: dict[str, object]) -> str:
    return "<tool_call>" + json.dumps({"name": name, "arguments": arguments}) + "</tool_call>"


class HeuristicPolicy:
    def next_turn(self, request: VLLMChatRequest) -> str:
        user = next((m for m in request.messages if m.role == "user"), None)
        if user is None:
            raise PolicyError("the conversation has no user message")
        last = request.messages[-1].text()
        if any(marker in last for marker in _NO_CALLS_LEFT) or _TEXT_RESULTS.search(last):
            return self._answer(request.messages)
        titles = self._titles(last)
        if titles:
            return self._read(titles, user.text())
        if not any(m.role == "assistant" for m in request.messages):
            return self._look(user)
        return self._answer(request.messages)

    def _look(self, user: ChatMessage) -> str:
        urls = user.image_urls()
        if not urls:
            return (
                "<reason>No image was given, so I search the question's keywords.</reason>"
                + _tool_call("text_search", {"input": [_keywords(user.text()) or user.text()]})
            )
        cells = grid_cells(decode_data_url(urls[0]))
        if not cells:
            return "<reason>One subject: search the whole image.</reason>" + _tool_call(
                "image_search", {"image_id": "img_0"}
            )
        return (
            f"<reason>The image is a mosaic of {len(cells)} pictures: search them all at once."
            "</reason>" + _tool_call("image_search", {"image_id": "img_0", "area": cells})
        )

    @staticmethod
    def _titles(observation: str) -> list[str]:
        """The best title of every image block of an observation."""
        titles = []
        for _, block in _IMAGE_BLOCK.findall(observation):
            match = _TITLE.search(block)
            if match and match.group(1).strip() and match.group(1).strip() not in titles:
                titles.append(match.group(1).strip())
        return titles

    def _read(self, titles: list[str], question: str) -> str:
        keywords = _keywords(question)
        queries = [f"{title} {keywords}".strip() for title in titles]
        return (
            f"<reason>Found {len(titles)} entities; look them up together.</reason>"
            + _tool_call("text_search", {"input": queries})
        )

    def _answer(self, messages: Sequence[ChatMessage]) -> str:
        user = next(m for m in messages if m.role == "user")
        found = self._found(messages, _words(user.text()))
        answer = "; ".join(found) if found else "I could not find it"
        return (
            f"<reason>Answering from what the searches returned.</reason><answer>{answer}</answer>"
        )

    def _found(self, messages: Sequence[ChatMessage], words: set[str]) -> list[str]:
        """A line per entity the image search named: its name, and the sentence of its
        text result (else of its image result) closest to the question. Without an image
        search, the closest sentence of each text result."""
        observations = [m.text() for m in messages if m.role == "user"][1:]
        looked = next((o for o in observations if _IMAGE_BLOCK.search(o)), "")
        read = next((o for o in reversed(observations) if _TEXT_RESULTS.search(o)), "")
        texts = _TEXT_BLOCK.findall(read)
        titles = self._titles(looked)
        if not titles:
            return [_closest(block, words) for block in texts if _CONTENT.search(block)]
        # The read turn searched one query per title, in this order.
        read_of = dict(zip(titles, texts, strict=True)) if len(texts) == len(titles) else {}
        seen_of: dict[str, str] = {}
        for _, block in _IMAGE_BLOCK.findall(looked):
            best = _TITLE.search(block)
            if best:
                seen_of.setdefault(best.group(1).strip(), block)
        lines = []
        for title in titles:
            text = read_of.get(title, "")
            block = text if _CONTENT.search(text) else seen_of.get(title, "")
            lines.append(f"{_name(title)}: {_closest(block, words)}")
        return lines


def _words(text: str) -> set[str]:
    return {w.lower() for w in _WORD.findall(text) if w.lower() not in _STOPWORDS and len(w) > 2}


def _name(title: str) -> str:
    """An image result's title, its description after " - " left out."""
    return title.partition(" - ")[0].strip()


def _closest(block: str, words: set[str]) -> str:
    """The sentence of the block's best result sharing most words with the question."""
    content = _CONTENT.search(block)
    if content is None:
        return "not found"
    sentences = [s.strip().rstrip(".") for s in content.group(1).split(". ") if s.strip()]
    return max(sentences, key=lambda s: len(_words(s) & words), default="not found")
