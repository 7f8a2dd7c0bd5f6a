"""vLLM's multimodal cache as a client sees it: an image sent with a `uuid` is kept under
it, and a later part naming that uuid with no data is answered from what is kept.

Kept are the data URLs, least recently used out first past `SIM_MM_CACHE_MB`; 0 keeps
nothing, so that every part sent by uuid alone misses. A miss is vLLM's own 400.
"""

from collections import OrderedDict
from collections.abc import Sequence

from hypereyes.openai_chat import ChatMessage, ImageURL
from hypereyes_policy_sim import metrics


class CacheMiss(Exception):
    """An image named by uuid alone that is not kept (vLLM's message)."""

    def __init__(self, index: int) -> None:
        super().__init__(f"Cache miss for image at index {index} but data is not provided.")


class MediaCache:
    def __init__(self, max_bytes: int, model: str) -> None:
        self._max_bytes = max_bytes
        self._model = model
        self._urls: OrderedDict[str, str] = OrderedDict()
        self._bytes = 0

    def resolve(self, messages: Sequence[ChatMessage]) -> None:
        """Give every image part named by uuid alone its data again, in place; keep the
        images sent with their data. Raises CacheMiss for the first one not kept."""
        parts = [part for message in messages for part in message.image_parts()]
        for index, part in enumerate(parts):
            if part.uuid is None:
                continue
            metrics.MM_CACHE_QUERIES.labels(self._model).inc()
            if part.image_url is not None:
                self._keep(part.uuid, part.image_url.url)
                continue
            url = self._urls.get(part.uuid)
            if url is None:
                raise CacheMiss(index)
            metrics.MM_CACHE_HITS.labels(self._model).inc()
            self._urls.move_to_end(part.uuid)
            part.image_url = ImageURL(url=url)

    def _keep(self, uuid: str, url: str) -> None:
        if uuid in self._urls:
            metrics.MM_CACHE_HITS.labels(self._model).inc()
            self._urls.move_to_end(uuid)
            return
        if len(url) > self._max_bytes:
            return
        self._urls[uuid] = url
        self._bytes += len(url)
        while self._bytes > self._max_bytes:
            _, evicted = self._urls.popitem(last=False)
            self._bytes -= len(evicted)
