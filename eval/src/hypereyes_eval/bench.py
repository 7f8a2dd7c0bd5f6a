"""Benchmarks: our JSONL schema, and the layouts public benchmarks ship, as `Item`s.

Our schema, one JSON object a line:

    {"id": "q1", "question": "Who are these two people?", "images": ["two_people.jpg"],
     "answers": [["Eileen Collins", "Grace Hopper"]], "category": "multi-entity"}

`images` are paths (relative to the benchmark's folder) or http(s) URLs; `answers` are the
accepted answers, any one of which is right; an answer that is a list names several
entities, all of which must be in the response. The loaders of the public layouts
(`alternative_gt_answers` abbreviated `alternatives`):

| format | question | images | answers | id | category |
|---|---|---|---|---|---|
| `mmsearch` | `query` | `query_image` | `gt_answer`, `alternatives` | `sample_id` | `area` |
| `browsecomp-vl` | `question` | `image_path` | `answers` | `id` | `level` |
| `simplevqa` (LiveVQA too) | `prompt` | `file_path` | `answers` | `id` | `category` |
| `parquet` | `question` | `images` (paths, or `{bytes, path}`) | `answer` | `id` | `category` |

A row that can't be read is a `Problem` with its line (row) number, and is skipped.
"""

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

Format = Literal["hypereyes", "mmsearch", "browsecomp-vl", "simplevqa", "parquet"]
FORMATS: tuple[Format, ...] = ("hypereyes", "mmsearch", "browsecomp-vl", "simplevqa", "parquet")

Text = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1)]
Answer = Text | Annotated[list[Text], Field(min_length=1)]
"""One accepted answer: a string, or the entities all of which it must name."""


class Item(BaseModel):
    """One question of a benchmark, in our schema."""

    model_config = ConfigDict(extra="forbid")

    id: Text
    question: Text
    images: list[Text | bytes] = Field(default_factory=list)
    """Paths (relative to the benchmark's folder), http(s) URLs, or the bytes themselves."""
    answers: Annotated[list[Answer], Field(min_length=1)]
    category: Text | None = None


@dataclass(frozen=True)
class Problem:
    line: int
    message: str

    def __str__(self) -> str:
        return f"line {self.line}: {self.message}"


@dataclass
class Bench:
    name: str
    root: Path
    """Where relative image paths start."""
    items: list[Item] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)


Row = dict[str, Any]


def load(path: Path, format: Format | None = None, *, images_root: Path | None = None) -> Bench:
    """The benchmark at `path` (JSONL, a JSON array, or Parquet), its format detected from
    the first row unless given. Unreadable rows are `problems`, never an exception; a
    missing file is a `FileNotFoundError`."""
    bench = Bench(path.stem, images_root or path.parent)
    if format == "parquet" or (format is None and path.suffix == ".parquet"):
        format, rows = "parquet", _parquet_rows(path)
    else:
        rows = _json_rows(path, bench.problems)
    seen: set[str] = set()
    for line, row in rows:
        format = format or _detect(row)
        try:
            item = Item.model_validate(_convert(format, row, line))
        except (ValidationError, ValueError, TypeError) as exc:
            bench.problems.append(Problem(line, _explain(exc)))
            continue
        if item.id in seen:
            bench.problems.append(Problem(line, f"the id {item.id!r} is already taken"))
            continue
        seen.add(item.id)
        bench.items.append(item)
    return bench


def _json_rows(path: Path, problems: list[Problem]) -> Iterator[tuple[int, Row]]:
    text = path.read_text(encoding="utf-8")
    if text.lstrip().startswith("["):
        try:
            rows = json.loads(text)
        except json.JSONDecodeError as exc:
            problems.append(Problem(exc.lineno, f"not valid JSON: {exc.msg}"))
            return
        yield from _objects(enumerate(rows, start=1), problems)
        return
    parsed: list[tuple[int, Any]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            parsed.append((number, json.loads(line)))
        except json.JSONDecodeError as exc:
            problems.append(Problem(number, f"not valid JSON: {exc.msg}"))
    yield from _objects(parsed, problems)


def _objects(
    rows: "Iterator[tuple[int, Any]] | list[tuple[int, Any]]", problems: list[Problem]
) -> Iterator[tuple[int, Row]]:
    for number, row in rows:
        if isinstance(row, dict):
            yield number, row
        else:
            problems.append(Problem(number, f"a row is a JSON object, not {type(row).__name__}"))


def _parquet_rows(path: Path) -> Iterator[tuple[int, Row]]:
    import pyarrow.parquet as pq  # here: a second of import that only Parquet needs

    yield from enumerate(pq.read_table(path).to_pylist(), start=1)


def _detect(row: Row) -> Format:
    if "query" in row and "gt_answer" in row:
        return "mmsearch"
    if "prompt" in row and "file_path" in row:
        return "simplevqa"
    if "image_path" in row:
        return "browsecomp-vl"
    return "hypereyes"


def _explain(exc: Exception) -> str:
    if not isinstance(exc, ValidationError):
        return str(exc)
    first = exc.errors()[0]
    where = ".".join(str(part) for part in first["loc"]) or "the row"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {first['msg']}{more}"


@dataclass(frozen=True)
class _Layout:
    """Where a public layout keeps each field of ours."""

    question: str
    images: str
    answers: tuple[str, ...]
    """The keys whose values, in order, are the accepted answers (the first required)."""
    id: str = "id"
    category: str = "category"


_LAYOUTS: dict[Format, _Layout] = {
    "mmsearch": _Layout(
        "query",
        "query_image",
        ("gt_answer", "alternative_gt_answers"),
        id="sample_id",
        category="area",
    ),
    "browsecomp-vl": _Layout("question", "image_path", ("answers",), category="level"),
    "simplevqa": _Layout("prompt", "file_path", ("answers",)),
    "parquet": _Layout("question", "images", ("answer",)),
}


def _convert(format: Format, row: Row, line: int) -> Row:
    """A row in our schema: ours as it is (so unknown keys are refused), the others mapped."""
    if format == "hypereyes":
        return {**row, "id": _id(row, "id", line)}
    layout = _LAYOUTS[format]
    first = layout.answers[0]
    if not _list(row.get(first)):
        raise ValueError(f"{first}: missing")
    if row.get(layout.question) in (None, ""):
        raise ValueError(f"{layout.question}: missing")
    return {
        "id": _id(row, layout.id, line),
        "question": row[layout.question],
        "images": [_image(image) for image in _list(row.get(layout.images))],
        "answers": [answer for key in layout.answers for answer in _list(row.get(key))],
        "category": _category(row.get(layout.category)),
    }


def _list(value: Any) -> list[Any]:
    if value in (None, ""):
        return []
    return value if isinstance(value, list) else [value]


def _id(row: Row, key: str, line: int) -> str:
    value = row.get(key)
    return str(value) if value not in (None, "") else str(line)


def _image(image: Any) -> str | bytes:
    """A path or URL; or Hugging Face's image struct `{bytes, path}` (the bytes first)."""
    if isinstance(image, dict):
        if image.get("bytes"):
            return bytes(image["bytes"])
        if image.get("path"):
            return str(image["path"])
        raise ValueError("images: an image has neither bytes nor a path")
    if isinstance(image, str | bytes):
        return image
    raise ValueError(f"images: an image is a path or {{bytes, path}}, not {type(image).__name__}")


def _category(value: Any) -> str | None:
    return None if value in (None, "") else str(value)
