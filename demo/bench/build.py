"""Build the demo benchmark: multi-entity mosaics and single-picture lookups of the demo
corpus, with gold answers from its pages.

    PYTHONPATH=. .venv/bin/python -m demo.bench.build      # (re)writes demo/bench/

Three categories, IMEB-style and simpler:

- `multi-entity`: a mosaic of 2–6 pictures, "name every person or thing": every picture's
  entity must be named (the answer is a list: all of it).
- `mosaic-lookup`: a mosaic where one picture holds the key to a fact in the corpus.
- `single-image`: one picture, one fact about it.

Building is deterministic, so the files can be checked against a fresh build.
"""

import io
import json
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

from PIL import Image

from demo.mosaics import grid
from hypereyes_search.settings import DEMO_CORPUS_DIR

HERE = Path(__file__).parent
CELL = 224
SINGLE_SIDE = 320
QUALITY = 85

ENTITIES = {
    "astronaut.jpg": "Eileen Collins",
    "grace_hopper.jpg": "Grace Hopper",
    "chelsea.jpg": "cat",
    "coffee.jpg": "coffee",
    "coins.jpg": "coins",
    "rocket.jpg": "Falcon 9",
    "hubble_deep_field.jpg": "Hubble",
}
"""What naming each picture takes: the words a correct answer has (containment)."""

NAME_EVERY = "Name every person or thing in this picture, one for each of its pictures."


@dataclass(frozen=True)
class Lookup:
    picture: str
    question: str
    answers: tuple[str, ...]


LOOKUPS = (
    Lookup("astronaut.jpg", "Who is the person in this picture?", ("Eileen Collins",)),
    Lookup(
        "astronaut.jpg",
        "Which Space Shuttle mission did the person in this picture command first?",
        ("STS-93",),
    ),
    Lookup(
        "astronaut.jpg",
        "Which Space Shuttle mission did the person in this picture pilot first?",
        ("STS-63",),
    ),
    Lookup("grace_hopper.jpg", "Who is the person in this picture?", ("Grace Hopper",)),
    Lookup(
        "grace_hopper.jpg",
        "Which programming language did the person in this picture strongly influence?",
        ("COBOL",),
    ),
    Lookup(
        "grace_hopper.jpg",
        "Which early computer did the person in this picture program?",
        ("Harvard Mark I",),
    ),
    Lookup("rocket.jpg", "Which rocket is this?", ("Falcon 9",)),
    Lookup("rocket.jpg", "Which satellite did the rocket in this picture carry?", ("DSCOVR",)),
    Lookup(
        "rocket.jpg",
        "Where is the launch pad in this picture?",
        ("Cape Canaveral", "Space Launch Complex 40"),
    ),
    Lookup(
        "coins.jpg",
        "The coins in this picture come from a city buried by which volcano?",
        ("Mount Vesuvius", "Vesuvius"),
    ),
    Lookup("coins.jpg", "Which museum holds the coins in this picture?", ("Brooklyn Museum",)),
    Lookup(
        "hubble_deep_field.jpg",
        "In which constellation is the patch of sky in this picture?",
        ("Fornax",),
    ),
    Lookup("chelsea.jpg", "Who took this photograph of a cat?", ("Stefan van der Walt",)),
    Lookup(
        "coffee.jpg",
        "Which espresso bar is this photograph of a coffee courtesy of?",
        ("Pikolo Espresso Bar", "Pikolo"),
    ),
)


@dataclass(frozen=True)
class MosaicLookup:
    pictures: tuple[str, ...]
    columns: int
    question: str
    answers: tuple[str, ...]


MOSAIC_LOOKUPS = (
    MosaicLookup(
        ("astronaut.jpg", "grace_hopper.jpg"),
        2,
        "One of these two people commanded a Space Shuttle mission. Which mission was it?",
        ("STS-93",),
    ),
    MosaicLookup(
        ("chelsea.jpg", "rocket.jpg", "coffee.jpg", "hubble_deep_field.jpg"),
        2,
        "One of these pictures shows a rocket on its launch pad. Which satellite did it carry?",
        ("DSCOVR",),
    ),
    MosaicLookup(
        ("chelsea.jpg", "coins.jpg", "coffee.jpg"),
        3,
        "The coins in one of these pictures come from a city buried by which volcano?",
        ("Mount Vesuvius", "Vesuvius"),
    ),
    MosaicLookup(
        ("rocket.jpg", "grace_hopper.jpg", "coins.jpg"),
        3,
        "One of these people strongly influenced a programming language. Which one?",
        ("COBOL",),
    ),
    MosaicLookup(
        ("hubble_deep_field.jpg", "astronaut.jpg"),
        2,
        "In which constellation is the patch of sky in one of these pictures?",
        ("Fornax",),
    ),
    MosaicLookup(
        (
            "coffee.jpg",
            "chelsea.jpg",
            "rocket.jpg",
            "coins.jpg",
            "astronaut.jpg",
            "grace_hopper.jpg",
        ),
        3,
        "Which museum holds the coins in one of these pictures?",
        ("Brooklyn Museum",),
    ),
)


def _multi_entity() -> list[tuple[tuple[str, ...], int]]:
    """Every pair, then triples, fours and a six, in a fixed order: (pictures, columns)."""
    pictures = list(ENTITIES)
    pairs = [(p, 2) for p in combinations(pictures, 2)][::2]
    triples = [(p, 3) for p in combinations(pictures, 3)][::6]
    fours = [(p, 2) for p in combinations(pictures, 4)][::12]
    return [*pairs, *triples, *fours, (tuple(pictures[:6]), 3)]


def _jpeg(image: Image.Image) -> bytes:
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=QUALITY)
    return out.getvalue()


def _mosaic(pictures: tuple[str, ...], columns: int) -> bytes:
    opened = [Image.open(DEMO_CORPUS_DIR / "images" / name) for name in pictures]
    return _jpeg(grid(opened, columns, cell=CELL))


def _single(picture: str) -> bytes:
    image = Image.open(DEMO_CORPUS_DIR / "images" / picture).convert("RGB")
    image.thumbnail((SINGLE_SIDE, SINGLE_SIDE), Image.Resampling.LANCZOS)
    return _jpeg(image)


def build() -> tuple[list[dict[str, object]], dict[str, bytes]]:
    """The benchmark's rows and its images (file name → bytes)."""
    rows: list[dict[str, object]] = []
    images: dict[str, bytes] = {}

    def add(category: str, image: str, data: bytes, question: str, answers: list[object]) -> None:
        images.setdefault(image, data)
        item = {"id": f"{category}-{len(rows) + 1:02d}", "question": question}
        rows.append(
            {**item, "images": [f"images/{image}"], "answers": answers, "category": category}
        )

    for pictures, columns in _multi_entity():
        name = "mosaic-" + "-".join(p.removesuffix(".jpg") for p in pictures) + ".jpg"
        names = [ENTITIES[p] for p in pictures]
        add("multi-entity", name, _mosaic(pictures, columns), NAME_EVERY, [names])
    for lookup in MOSAIC_LOOKUPS:
        name = "mosaic-" + "-".join(p.removesuffix(".jpg") for p in lookup.pictures) + ".jpg"
        data = _mosaic(lookup.pictures, lookup.columns)
        add("mosaic-lookup", name, data, lookup.question, list(lookup.answers))
    for single in LOOKUPS:
        image = f"single-{single.picture}"
        add("single-image", image, _single(single.picture), single.question, list(single.answers))
    return rows, images


def main() -> None:
    rows, images = build()
    (HERE / "images").mkdir(exist_ok=True)
    for name, data in images.items():
        (HERE / "images" / name).write_bytes(data)
    lines = [json.dumps(row, ensure_ascii=False) for row in rows]
    (HERE / "demo.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {len(rows)} items and {len(images)} images to {HERE}")


if __name__ == "__main__":
    main()
