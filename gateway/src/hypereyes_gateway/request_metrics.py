"""The ASGI middleware that counts requests by route template and status, and times them
to their first byte.

It sits inside Starlette's ServerErrorMiddleware, which turns an unhandled exception into
the 500 (our JSON error body, `hypereyes.errors`): such a request sends no response through
here, so it is counted as a 500 on its way out, and the exception goes on to be answered
and logged as before. (An exception after the response started is counted by the status
already sent: that status is what the client got.)"""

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
        started = False

        def count(status: int) -> None:
            # The template (`/v1/runs/{run_id}`), not the path: labels stay bounded.
            route = getattr(scope.get("route"), "path", "unmatched")
            metrics.REQUESTS.labels(route, str(status)).inc()
            metrics.DURATION.labels(route).observe(time.perf_counter() - began)

        async def timed(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                count(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, timed)
        except Exception:
            if not started:
                count(500)  # what ServerErrorMiddleware, outside us, answers
            raise
