"""The offline backend over the shipped demo corpus."""

import io
import json
from pathlib import Path

import pytest
from PIL import Image

from hypereyes_search.backends.base import CorpusError
from hypereyes_search.backends.local import LocalBackend
from hypereyes_search.settings import DEMO_CORPUS_DIR


@pytest.fixture(scope="module")
def backend() -> LocalBackend:
    return LocalBackend(DEMO_CORPUS_DIR)


def image_records() -> list[dict[str, str]]:
    lines = (DEMO_CORPUS_DIR / "images.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def test_demo_corpus_is_small_and_attributed() -> None:
    size = sum(p.stat().st_size for p in DEMO_CORPUS_DIR.rglob("*") if p.is_file())
    assert size < 3_000_000
    attribution = (DEMO_CORPUS_DIR / "ATTRIBUTION.md").read_text()
    for record in image_records():
        assert record["file"] in attribution


@pytest.mark.parametrize(
    ("query", "expected_url"),
    [
        ("first woman to pilot the Space Shuttle", "https://en.wikipedia.org/wiki/Eileen_Collins"),
        (
            "programming language designed with Grace Hopper's influence",
            "https://en.wikipedia.org/wiki/COBOL",
        ),
        ("volcano that buried Pompeii", "https://en.wikipedia.org/wiki/Mount_Vesuvius"),
    ],
)
def test_text_search_ranks_the_relevant_page_high(
    backend: LocalBackend, query: str, expected_url: str
) -> None:
    items = backend.search_text(query, 3)
    assert expected_url in [item.url for item in items]
    assert all(0.0 <= item.score <= 1.0 for item in items)
    assert items == sorted(items, key=lambda i: -i.score) or len({i.score for i in items}) > 1


def test_score_is_query_coverage(backend: LocalBackend) -> None:
    full = backend.search_text("Vesuvius eruption", 1)[0]
    partial = backend.search_text("Vesuvius eruption zyzzyvaqx", 1)[0]
    assert full.score == 1.0
    assert 0.0 < partial.score < 0.6  # an unknown, rare term weighs heavily against it


def test_text_search_without_matches_is_empty(backend: LocalBackend) -> None:
    assert backend.search_text("zyzzyvaqx plumbus", 3) == []
    assert backend.search_text("the of and", 3) == []  # stop words only


@pytest.mark.parametrize("record", image_records(), ids=lambda r: r["id"])
def test_a_resized_reencoded_copy_finds_its_image_first(
    backend: LocalBackend, record: dict[str, str]
) -> None:
    original = Image.open(DEMO_CORPUS_DIR / record["file"]).convert("RGB")
    copy = original.resize((original.width * 3 // 5, original.height * 3 // 5))
    buffer = io.BytesIO()
    copy.save(buffer, format="WEBP", quality=50)
    items = backend.search_image(Image.open(buffer).convert("RGB"), 3)
    assert items[0].url == record["url"]
    assert items[0].score > 0.8
    assert all(item.score < items[0].score for item in items[1:])


def test_a_bad_corpus_line_is_reported_with_its_line_number(tmp_path: Path) -> None:
    (tmp_path / "documents.jsonl").write_text(
        '{"id": "a", "title": "t", "url": "u", "text": "x"}\n{"id": 3}\n'
    )
    with pytest.raises(CorpusError, match=r"documents\.jsonl line 2"):
        LocalBackend(tmp_path)


def test_a_missing_corpus_directory_is_reported(tmp_path: Path) -> None:
    with pytest.raises(CorpusError, match="not a directory"):
        LocalBackend(tmp_path / "nope")


def test_corpus_changes_change_the_cache_options(tmp_path: Path) -> None:
    doc = {"id": "a", "title": "Alpha", "url": "https://a.example", "text": "alpha beta"}
    (tmp_path / "documents.jsonl").write_text(json.dumps(doc) + "\n")
    before = LocalBackend(tmp_path).cache_options()
    (tmp_path / "documents.jsonl").write_text(json.dumps({**doc, "text": "gamma"}) + "\n")
    assert LocalBackend(tmp_path).cache_options() != before
