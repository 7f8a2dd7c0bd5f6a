"""Every benchmark layout, read from a small file in its real shape; bad rows reported with
their line numbers and skipped; the results file's torn line; the offline judge."""

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hypereyes_eval import records
from hypereyes_eval.bench import load
from hypereyes_eval.judges import gold_text
from hypereyes_eval.judges.match import MatchJudge, contains, f1, normalize
from hypereyes_eval.records import Record


def jsonl(path: Path, *rows: object) -> Path:
    path.write_text("\n".join(r if isinstance(r, str) else json.dumps(r) for r in rows) + "\n")
    return path


def test_our_schema_with_list_answers_urls_and_bad_rows(tmp_path: Path) -> None:
    bench = load(
        jsonl(
            tmp_path / "ours.jsonl",
            {
                "id": "q1",
                "question": "Who are these two?",
                "images": ["a.jpg", "https://example.org/b.jpg"],
                "answers": [["Eileen Collins", "Grace Hopper"]],
                "category": "multi",
            },
            {"question": "Text only?", "answers": ["yes"]},
            "{not json",
            {"id": "q4", "question": "   ", "answers": ["x"]},
            {"id": "q5", "question": "No answers?", "answers": []},
            {"id": "q1", "question": "Again?", "answers": ["x"]},
            ["a", "list"],
            {"id": "q8", "question": "Extra?", "answers": ["x"], "colour": "red"},
        )
    )
    assert [i.id for i in bench.items] == ["q1", "2"]
    first = bench.items[0]
    assert first.images == ["a.jpg", "https://example.org/b.jpg"]
    assert first.answers == [["Eileen Collins", "Grace Hopper"]]
    assert first.category == "multi"
    assert bench.items[1].images == [] and bench.items[1].category is None
    problems = {p.line: p.message for p in bench.problems}
    assert sorted(problems) == [3, 4, 5, 6, 7, 8]
    assert problems[3].startswith("not valid JSON")
    assert problems[4].startswith("question:")
    assert problems[5].startswith("answers:")
    assert "already taken" in problems[6]
    assert "JSON object" in problems[7]
    assert problems[8].startswith("colour:")
    assert bench.name == "ours" and bench.root == tmp_path


def test_mmsearch(tmp_path: Path) -> None:
    bench = load(
        jsonl(
            tmp_path / "mmsearch.jsonl",
            {
                "sample_id": "news_0",
                "query": "What is the name of the rocket in the image?",
                "query_image": "images/news_0.png",
                "image_search_result": None,
                "area": "news",
                "subfield": "space",
                "timestamp": "2024-08-01",
                "gt_requery": "rocket name",
                "gt_answer": "Falcon 9",
                "alternative_gt_answers": ["Falcon-9", "SpaceX Falcon 9"],
            },
            {
                "sample_id": "news_1",
                "query": "Text?",
                "query_image": None,
                "gt_answer": "x",
                "alternative_gt_answers": [],
                "area": "knowledge",
            },
            {"sample_id": "news_2", "query": "No answer?", "query_image": None, "area": "news"},
        )
    )
    first, second = bench.items
    assert (first.id, first.question, first.category) == (
        "news_0",
        "What is the name of the rocket in the image?",
        "news",
    )
    assert first.images == ["images/news_0.png"]
    assert first.answers == ["Falcon 9", "Falcon-9", "SpaceX Falcon 9"]
    assert second.images == [] and second.answers == ["x"]
    assert [(p.line, p.message) for p in bench.problems] == [(3, "gt_answer: missing")]


def test_browsecomp_vl_as_a_json_array(tmp_path: Path) -> None:
    path = tmp_path / "bcvl.json"
    path.write_text(
        json.dumps(
            [
                {
                    "id": 17,
                    "question": "Which museum?",
                    "image_path": "img/17.jpg",
                    "answers": ["Brooklyn Museum"],
                    "level": 2,
                },
                {"id": 18, "question": "No image?", "answers": "one answer"},
                {"id": 19, "image_path": "img/19.jpg", "answers": ["x"]},
            ]
        )
    )
    bench = load(path)
    assert [(i.id, i.images, i.answers, i.category) for i in bench.items] == [
        ("17", ["img/17.jpg"], ["Brooklyn Museum"], "2"),
        ("18", [], ["one answer"], None),
    ]
    assert [(p.line, p.message) for p in bench.problems] == [(3, "question: missing")]


def test_simplevqa_and_livevqa(tmp_path: Path) -> None:
    bench = load(
        jsonl(
            tmp_path / "simplevqa.jsonl",
            {
                "id": "s1",
                "prompt": "What breed is this?",
                "file_path": "images/s1.jpg",
                "answers": ["tabby", "tabby cat"],
                "category": "animals",
            },
            {"prompt": "Where?", "file_path": "images/s2.jpg", "answers": None},
        )
    )
    (item,) = bench.items
    assert (item.id, item.question, item.images, item.answers, item.category) == (
        "s1",
        "What breed is this?",
        ["images/s1.jpg"],
        ["tabby", "tabby cat"],
        "animals",
    )
    assert [(p.line, p.message) for p in bench.problems] == [(2, "answers: missing")]


def test_parquet_with_huggingface_image_structs(tmp_path: Path) -> None:
    image = {"bytes": b"\x89PNG-bytes", "path": "a.png"}
    table = pa.table(
        {
            "id": ["p1", "p2", "p3", "p4"],
            "question": ["Who is this?", "And this?", None, "Bytes and no path?"],
            "answer": ["Grace Hopper", "COBOL", "x", "y"],
            "images": [[image], [{"bytes": None, "path": "rel/b.png"}], [], [image, image]],
            "category": ["people", None, "x", "y"],
        }
    )
    path = tmp_path / "vdr.parquet"
    pq.write_table(table, path)
    bench = load(path)
    assert [(i.id, i.answers) for i in bench.items] == [
        ("p1", ["Grace Hopper"]),
        ("p2", ["COBOL"]),
        ("p4", ["y"]),
    ]
    assert bench.items[0].images == [b"\x89PNG-bytes"]
    assert bench.items[1].images == ["rel/b.png"]
    assert bench.items[0].category == "people" and bench.items[1].category is None
    assert [(p.line, p.message) for p in bench.problems] == [(3, "question: missing")]


def test_a_missing_benchmark_is_an_error_and_the_format_can_be_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "nowhere.jsonl")
    path = jsonl(tmp_path / "odd.jsonl", {"prompt": "Q?", "file_path": "x.jpg", "answers": ["a"]})
    assert load(path, "simplevqa").items[0].question == "Q?"
    assert load(path, "hypereyes").problems[0].message.startswith("question:")


def test_normalisation_and_containment() -> None:
    assert normalize("  The Falcon-9, launched!  ") == "falcon 9 launched"
    assert contains("It was STS-93 on Columbia.", "sts 93")
    assert not contains("STS-930", "STS-93")
    assert not contains("anything", "  ")
    assert f1("the Falcon 9 rocket", "Falcon 9") == pytest.approx(0.8)
    assert f1("nothing alike", "Falcon 9") == 0.0


async def test_the_match_judge_needs_every_entity_of_a_list_answer() -> None:
    judge = MatchJudge()
    both = await judge.judge(
        "Who?", "Eileen Collins; and Grace Hopper", [["Grace Hopper", "Eileen Collins"]]
    )
    one = await judge.judge("Who?", "Eileen Collins alone", [["Grace Hopper", "Eileen Collins"]])
    alternative = await judge.judge("Which?", "Vesuvius, clearly", ["Mount Vesuvius", "Vesuvius"])
    assert (both.correct, one.correct, alternative.correct) == (True, False, True)
    assert both.judge == "match" and both.f1 is not None and 0 < both.f1 <= 1
    assert gold_text(["Mount Vesuvius", ["a", "b"]]) == "Mount Vesuvius (also accepted: a, b)"


def test_a_torn_last_line_is_ignored_and_the_next_record_stands(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    good = Record(id="1", bench="b", question="Q?", answers=["a"], options={}, status="completed")
    path.write_text(good.model_dump_json() + "\n" + good.model_dump_json()[:25])
    assert [r.id for r in records.read(path)] == ["1"]
    appender = records.Appender(path)
    appender.write(good.model_copy(update={"id": "2"}))
    appender.close()
    assert [r.id for r in records.read(path)] == ["1", "2"]
    path.write_text("not a record\n" + good.model_dump_json() + "\n")
    with pytest.raises(records.ResultsError, match=r"results\.jsonl:1"):
        records.read(path)
