"""ASGI middleware below FastAPI: the request body limit.

(The per-request size limits are the workers' business: requests are validated there,
under :func:`service.runtime.parsing.limits_in_force`.)
"""

from __future__ import annotations

from service.http.problem_details import PROBLEM_MEDIA_TYPE, problem_bytes


class BodyLimit:
    """Refuse bodies over ``max_body_bytes`` with 413 *while reading* them.

    A declared ``Content-Length`` over the limit is refused before any byte is read; a
    chunked body is counted as it arrives and refused as soon as it passes the limit. The
    accepted body is then replayed to the application.
    """

    def __init__(self, app, max_body_bytes: int) -> None:
        self.app, self.max_body_bytes = app, max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body_bytes:
            return await self._refuse(send, int(declared))
        chunks, size, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                return await self._refuse(send, size)
            chunks.append(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send, size: int) -> None:
        body = problem_bytes(
            413,
            f"request body of at least {size} bytes is over the server's limit max_body_bytes = "
            f"{self.max_body_bytes} (setting DENSITRACK_MAX_BODY_BYTES)",
            "urn:densitrack:problem:limit-exceeded",
        )
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
