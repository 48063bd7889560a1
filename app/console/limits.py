"""Request size limits of the console API, enforced before anything is parsed.

A request body is read by :class:`BodyLimit` (a plain ASGI middleware) in chunks as it arrives:
one that announces more than ``max_body_bytes`` in ``Content-Length``, or sends more, is
answered 413 at once, so a 100 MB body costs the server one chunk, not a parse. A batch of
poses is counted in its raw bytes (:func:`count_poses`) before the JSON parser sees it. The
WebSocket stream's per-message checks are in :func:`check_stream_message`.

Deeply nested JSON needs no scan of ours: the parsers stop at their recursion limits within a
millisecond (``json``: a 400 from FastAPI; pydantic's parser on the stream: an error ack). A
Python scan of a 1 MB body cost the control loop 20 % of its deadlines under a flood of them
(benchmarks/bad_input.py).
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

#: Largest request body the API reads, bytes (a 1 000-pose batch is about 100-160 kB of JSON,
#: by how many digits its numbers carry).
MAX_BODY_BYTES = 1_000_000
#: Most poses in one POST /api/poses batch.
MAX_BATCH_POSES = 1_000
#: Largest WebSocket message acknowledged, bytes (a pose is about 150 bytes); larger ones up to
#: :data:`WS_MAX_MESSAGE_BYTES` get a 413 ack.
MAX_STREAM_MESSAGE_BYTES = 16_384
#: uvicorn's WebSocket limit: a larger message is refused from its frame header, before its
#: payload is read, by closing the socket with 1009 ("message too big"). A 1 MB message read
#: whole cost the loop 1.4 missed ticks each (benchmarks/bad_input.py).
WS_MAX_MESSAGE_BYTES = 65_536

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


class BodyLimit:
    """ASGI middleware: HTTP request bodies over ``max_bytes`` get 413 before the app runs.

    The body is buffered (at most ``max_bytes``) and replayed to the app, so the limit holds
    for chunked bodies too.
    """

    def __init__(
        self,
        app: ASGIApp,
        max_bytes: int = MAX_BODY_BYTES,
        batch_paths: tuple[str, ...] = ("/api/poses",),
        max_batch: int = MAX_BATCH_POSES,
    ) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.batch_paths = batch_paths
        self.max_batch = int(max_batch)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "OPTIONS"):
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    announced = int(value)
                except ValueError:
                    await _reply(send, 400, "invalid Content-Length header")
                    return
                if announced > self.max_bytes:
                    await _too_large(send, self.max_bytes)
                    return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await _too_large(send, self.max_bytes)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if scope.get("path") in self.batch_paths and count_poses(body) > self.max_batch:
            await _reply(send, 413, f"a batch holds at most {self.max_batch} poses")
            return
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


async def _too_large(send: Send, max_bytes: int) -> None:
    await _reply(send, 413, f"request body larger than {max_bytes} bytes")


async def _reply(send: Send, status: int, message: str) -> None:
    body = json.dumps({"detail": message}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def count_poses(body: bytes) -> int:
    """An upper bound on the poses of a batch body: each pose has one ``"t_s"`` key.

    (A key written with escapes escapes the count, but then the body limit and the model's
    ``max_length`` still bound the batch.)
    """
    return body.count(b'"t_s"')


def check_stream_message(message: Message) -> tuple[str | None, int, str]:
    """A WebSocket receive event -> (text to parse, or None, and the status and error to ack).

    Binary frames and oversized messages are refused here, before any parse, with an error the
    stream acknowledges (the socket stays open); a deeply nested one fails in the parser.
    """
    text = message.get("text")
    if text is None:
        data = message.get("bytes") or b""
        return (
            None,
            415,
            (f"binary frame ({len(data)} bytes) refused: send each pose as a JSON text message"),
        )
    if len(text) > MAX_STREAM_MESSAGE_BYTES:
        return (
            None,
            413,
            (f"message of {len(text)} characters refused (limit {MAX_STREAM_MESSAGE_BYTES})"),
        )
    return text, 0, ""
