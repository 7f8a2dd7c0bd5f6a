"""The ASGI middleware that counts requests by route template and status, and times them
to their first byte."""

import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from hypereyes_gateway import metrics


class RequestMetrics:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        began = time.perf_counter()

        async def timed(message: Message) -> None:
            if message["type"] == "http.response.start":
                # The template (`/v1/runs/{run_id}`), not the path: labels stay bounded.
                route = getattr(scope.get("route"), "path", "unmatched")
                metrics.REQUESTS.labels(route, str(message["status"])).inc()
                metrics.DURATION.labels(route).observe(time.perf_counter() - began)
            await send(message)

        await self.app(scope, receive, timed)
