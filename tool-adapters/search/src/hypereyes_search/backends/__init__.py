"""Search backends: `local` (offline corpus) and `serpapi` (Google through SerpAPI)."""

from hypereyes_search.backends.base import Backend, BackendError, CorpusError, ImageQuery

__all__ = ["Backend", "BackendError", "CorpusError", "ImageQuery"]
