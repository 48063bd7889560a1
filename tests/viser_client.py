"""viser's WebSocket from the client's side, without a browser: what the tests and the
benchmarks (which import this module) need to be a viewer that ``serve`` draws for and to read
what it draws.

viser counts a client as connected, and sends it scene updates, from its first
``ViewerCameraMessage`` (a browser sends one when the page opens). Each binary frame viser sends
is an 8-byte little-endian uncompressed size, an 8-byte compressed length, then that many bytes
of zstd-compressed msgpack ``{"messages": [...]}``, each message a dict with its ``type``.
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator
from typing import Any

import msgspec
import viser
import websockets
import zstandard
from websockets.asyncio.client import ClientConnection

#: The subprotocol viser's server accepts (its own version).
SUBPROTOCOL = websockets.Subprotocol(f"viser-v{viser.__version__}")


def client_message(kind: str, **fields: Any) -> bytes:
    """A message as viser's client sends it: msgpack of its fields and its type."""
    return msgspec.msgpack.encode({"type": kind, **fields})


#: A browser's camera at 1280 x 800 looking at the origin.
CAMERA_MESSAGE = client_message(
    "ViewerCameraMessage",
    wxyz=[1.0, 0.0, 0.0, 0.0],
    position=[1.0, 0.0, 0.5],
    fov=1.0,
    near=0.01,
    far=100.0,
    image_height=800,
    image_width=1280,
    look_at=[0.0, 0.0, 0.0],
    up_direction=[0.0, 0.0, 1.0],
)


@contextlib.asynccontextmanager
async def viewer(url: str, **connect: Any) -> AsyncIterator[ClientConnection]:
    """A connection to viser's WebSocket at ``url`` that has sent :data:`CAMERA_MESSAGE`.

    ``connect``: more keyword arguments for ``websockets.connect`` (headers, compression).
    """
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None, **connect) as ws:
        await ws.send(CAMERA_MESSAGE)
        yield ws


class SceneFrames:
    """Decodes the frames viser sends (one zstd decompressor for a connection)."""

    def __init__(self) -> None:
        self._zstd = zstandard.ZstdDecompressor()

    def messages(self, frame: bytes) -> list[dict[str, Any]]:
        """The messages of one frame, in order."""
        size = int.from_bytes(frame[:8], "little")
        compressed = int.from_bytes(frame[8:16], "little")
        inner = msgspec.msgpack.decode(
            self._zstd.decompress(frame[16 : 16 + compressed], max_output_size=size)
        )
        return list(inner.get("messages", ()))

    def positions(self, frame: bytes, name: str) -> list[dict[str, Any]]:
        """The frame's ``SetPositionMessage`` of scene node ``name``, in order."""
        return [
            m
            for m in self.messages(frame)
            if m.get("type") == "SetPositionMessage" and m.get("name") == name
        ]
