"""A request body cap in pure ASGI: 413 before reading when Content-Length is too big, else while counting.

Starlette and uvicorn cap no request body (file parts included), so this middleware does: the
declared ``Content-Length`` is checked first (the body is never read), and for chunked bodies
without one the ``receive`` channel is wrapped and the bytes counted; past the cap the app is cut
off and a 413 problem document is sent (the connection is then closed by the server, which has
not read the rest). Memory does not depend on the body size: nothing here buffers.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from service.problems import PROBLEM_MEDIA_TYPE, problem_body

Scope = dict[str, Any]
Message = dict[str, Any]


class BodyTooLarge(Exception):
    """Raised inside the app's ``receive`` when the body passes the cap."""


class BodyLimitMiddleware:
    """Cap request bodies; ``cap_for(method, path)`` gives the byte limit of each route."""

    def __init__(self, app: Any, cap_for: Callable[[str, str], int]) -> None:
        self.app = app
        self.cap_for = cap_for

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        cap = self.cap_for(scope["method"], scope["path"])
        declared = _content_length(scope)
        if declared is not None and declared > cap:
            await _send_413(send, scope["path"], cap, declared)
            return

        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > cap:
                    raise BodyTooLarge()
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except BodyTooLarge:
            if not started:
                await _send_413(send, scope["path"], cap, None)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", []):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


async def _send_413(send: Callable, path: str, cap: int, declared: int | None) -> None:
    detail = f"the request body is larger than {cap} bytes" + (
        f" (Content-Length {declared})" if declared else ""
    )
    body = json.dumps(
        problem_body("payload_too_large", 413, "request_too_large", detail, path, limit_bytes=cap),
        separators=(",", ":"),
    )
    data = body.encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(data)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": data})
