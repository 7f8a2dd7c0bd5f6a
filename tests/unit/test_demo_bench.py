"""The demo benchmark: rebuilt byte for byte, loadable, and every picture of it findable by
what will search it — policy-sim's grid detector, the UGS crop, the local image index."""

import json

import pytest

from demo.bench.build import ENTITIES, HERE, build
from hypereyes.images import crop_box, decode_image
from hypereyes_eval.bench import load
from hypereyes_policy_sim.policies.grid import grid_cells
from hypereyes_search.backends.local import LocalBackend
from hypereyes_search.settings import DEMO_CORPUS_DIR

URLS = {
    json.loads(line)["file"].removeprefix("images/"): json.loads(line)["url"]
    for line in (DEMO_CORPUS_DIR / "images.jsonl").read_text().splitlines()
    if line.strip()
}
BY_NAME = {name: URLS[picture] for picture, name in ENTITIES.items()}


@pytest.fixture(scope="module")
def index() -> LocalBackend:
    return LocalBackend(DEMO_CORPUS_DIR)


def test_the_shipped_files_are_what_the_builder_makes() -> None:
    rows, images = build()
    shipped = [json.loads(line) for line in (HERE / "demo.jsonl").read_text().splitlines()]
    assert shipped == rows
    assert 30 <= len(rows) <= 60
    for name, data in images.items():
        assert (HERE / "images" / name).read_bytes() == data
    assert sorted(p.name for p in (HERE / "images").iterdir()) == sorted(images)


def test_it_loads_in_our_schema_with_every_category() -> None:
    bench = load(HERE / "demo.jsonl")
    assert bench.problems == []
    assert {item.category for item in bench.items} == {
        "multi-entity",
        "mosaic-lookup",
        "single-image",
    }


def test_every_multi_entity_cell_is_found_and_identified(index: LocalBackend) -> None:
    bench = load(HERE / "demo.jsonl")
    for item in (i for i in bench.items if i.category == "multi-entity"):
        (names,) = item.answers
        assert isinstance(names, list)
        image = decode_image((HERE / str(item.images[0])).read_bytes()).image
        cells = grid_cells(image)
        assert len(cells) == len(names), item.id
        for box, name in zip(cells, names, strict=True):
            assert index.search_image(crop_box(image, box), 1)[0].url == BY_NAME[name], item.id


def test_every_single_picture_is_identified(index: LocalBackend) -> None:
    bench = load(HERE / "demo.jsonl")
    for item in (i for i in bench.items if i.category == "single-image"):
        image = decode_image((HERE / str(item.images[0])).read_bytes()).image
        assert index.search_image(image, 1)[0].score > 0.9, item.id
