"""An offline index over a corpus directory: BM25 text search, perceptual-hash image search.

Corpus layout: `documents.jsonl` (`id, title, url, text` per line) and `images.jsonl`
(`id, file, title, url, text`; `file` relative to the corpus directory). Either may be
absent. Scores, both in [0, 1]:

- text: ranked by BM25 (bm25s, English stop words, Snowball stemming); the score is the
  query's IDF-weighted coverage, the share of the query's (rarity-weighted) terms that the
  document contains — 1.0 when it has them all, whatever its length.
- image: `1 − hamming(pHash(query), pHash(image)) / 32`, clipped at 0 (64-bit hashes; 32
  bits apart is what unrelated images average). A resized or re-encoded copy of an indexed
  image scores near 1; a crop of a small part of one is not reliably found, since a
  perceptual hash describes the whole picture.
"""

import asyncio
import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import bm25s
import imagehash
import numpy as np
import Stemmer
from bm25s.stopwords import STOPWORDS_EN
from PIL import Image
from pydantic import BaseModel, ValidationError

from hypereyes.images import decode_image
from hypereyes_search.api import SearchItem
from hypereyes_search.backends.base import CorpusError, ImageQuery

_WORD = re.compile(r"(?u)\b\w\w+\b")
_STOPWORDS = frozenset(STOPWORDS_EN)
_HASH_BITS_UNRELATED = 32

_Record = TypeVar("_Record", bound=BaseModel)


class Document(BaseModel):
    id: str
    title: str
    url: str
    text: str


class ImageRecord(BaseModel):
    id: str
    file: str
    title: str
    url: str
    text: str


def _read_jsonl(path: Path, model: type[_Record]) -> list[_Record]:
    if not path.exists():
        return []
    records = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            records.append(model.model_validate_json(line))
        except ValidationError as exc:
            raise CorpusError(f"{path.name} line {number}: {exc.errors()[0]['msg']}") from None
    return records


class _Analyzer:
    """Lower-case words of two letters or more, English stop words out, Snowball stems."""

    def __init__(self) -> None:
        self._stemmer = Stemmer.Stemmer("english")

    def __call__(self, text: str) -> list[str]:
        words = [w for w in _WORD.findall(text.lower()) if w not in _STOPWORDS]
        return list(self._stemmer.stemWords(words))


@dataclass(frozen=True)
class _TextIndex:
    docs: list[Document]
    retriever: bm25s.BM25
    terms: list[frozenset[str]]
    doc_freq: dict[str, int]

    def idf(self, term: str) -> float:
        n, df = len(self.docs), self.doc_freq.get(term, 0)
        return math.log(1 + (n - df + 0.5) / (df + 0.5))


class LocalBackend:
    name = "local"

    def __init__(self, corpus_dir: Path) -> None:
        self._dir = corpus_dir
        if not corpus_dir.is_dir():
            raise CorpusError(f"SEARCH_CORPUS_DIR {corpus_dir} is not a directory")
        self._analyze = _Analyzer()
        self._fingerprint = self._corpus_fingerprint()
        self._images = _read_jsonl(corpus_dir / "images.jsonl", ImageRecord)
        self._text = self._build_text_index(_read_jsonl(corpus_dir / "documents.jsonl", Document))
        self._hashes = self._hash_images()

    def _corpus_fingerprint(self) -> str:
        digest = hashlib.sha256()
        for path in sorted(p for p in self._dir.rglob("*") if p.is_file()):
            digest.update(str(path.relative_to(self._dir)).encode())
            digest.update(path.read_bytes())
        return digest.hexdigest()[:16]

    def _build_text_index(self, records: list[Document]) -> _TextIndex:
        # Image pages are searchable by text too, as a web page about a picture would be.
        docs = records + [
            Document(id=r.id, title=r.title, url=r.url, text=r.text) for r in self._images
        ]
        tokens = [self._analyze(f"{d.title} {d.text}") for d in docs]
        retriever = bm25s.BM25()
        if docs:
            retriever.index(tokens, show_progress=False)
        terms = [frozenset(t) for t in tokens]
        doc_freq: dict[str, int] = {}
        for doc_terms in terms:
            for term in doc_terms:
                doc_freq[term] = doc_freq.get(term, 0) + 1
        return _TextIndex(docs=docs, retriever=retriever, terms=terms, doc_freq=doc_freq)

    def _hash_images(self) -> np.ndarray:
        """One row per image: its 64 pHash bits."""
        rows = []
        for record in self._images:
            path = self._dir / record.file
            try:
                image = decode_image(path.read_bytes()).image
            except (OSError, ValueError) as exc:
                raise CorpusError(
                    f"images.jsonl {record.id}: can't read {record.file}: {exc}"
                ) from None
            rows.append(imagehash.phash(image).hash.flatten())
        return np.array(rows, dtype=bool).reshape(len(rows), 64)

    def cache_options(self) -> dict[str, Any]:
        return {"corpus": self._fingerprint}

    async def text(self, query: str, top_k: int) -> list[SearchItem]:
        return await asyncio.to_thread(self.search_text, query, top_k)

    def search_text(self, query: str, top_k: int) -> list[SearchItem]:
        index = self._text
        query_terms = set(self._analyze(query))
        known = [t for t in query_terms if t in index.doc_freq]
        if not known:
            return []
        scores = index.retriever.get_scores(known)
        total_idf = sum(index.idf(t) for t in query_terms)
        ranked = np.argsort(-scores, kind="stable")[:top_k]
        items = []
        for i in ranked:
            if scores[i] <= 0:
                break
            covered = sum(index.idf(t) for t in query_terms & index.terms[i])
            doc = index.docs[i]
            score = round(covered / total_idf, 4)
            items.append(SearchItem(title=doc.title, content=doc.text, url=doc.url, score=score))
        return items

    async def image(self, query: ImageQuery, top_k: int) -> list[SearchItem]:
        # In the thread: the thumbnail is decoded when first read.
        return await asyncio.to_thread(lambda: self.search_image(query.thumbnail, top_k))

    def search_image(self, image: Image.Image, top_k: int) -> list[SearchItem]:
        if not self._images:
            return []
        bits = imagehash.phash(image).hash.flatten()
        distances = (self._hashes != bits).sum(axis=1)
        items = []
        for i in np.argsort(distances, kind="stable")[:top_k]:
            score = max(0.0, 1.0 - float(distances[i]) / _HASH_BITS_UNRELATED)
            if score == 0:
                break
            record = self._images[i]
            items.append(
                SearchItem(title=record.title, content=record.text, url=record.url, score=score)
            )
        return items

    async def aclose(self) -> None:
        return None
