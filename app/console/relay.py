"""The viser view behind the console's own server: one port, one origin, one set of checks.

viser's server (a ``websockets`` server serving its client page and its WebSocket on one
port) has no hook for Host, Origin or token checks. So viser does not listen on the network
at all: :func:`start_private_viser` makes it listen on a Unix socket in a directory only this
user can enter (``0700``; a browser cannot open a Unix socket), and :class:`ViserRelay` serves
viser's client page at ``/`` of the console's uvicorn server and relays the page's WebSocket
(also ``/``: the client connects to the URL it was loaded from) to that socket, after
:class:`app.console.security.SecurityMiddleware` has checked the handshake like any request.

viser binds its socket from its own thread inside ``ViserServer(...)``, through
``websockets.asyncio.server.serve(handler, host, port, ...)`` called from
``viser.infra._infra``. For the duration of that constructor only, that module's name
``websockets`` is given a view of the package whose ``asyncio.server.serve`` is
``unix_serve`` on our path; every other attribute is the real package. If the socket does not
appear (a viser that binds differently), serve refuses to start rather than fall back to TCP.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import stat
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import viser
import websockets
import websockets.asyncio.client
import websockets.asyncio.server
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import Response
from starlette.websockets import WebSocket, WebSocketDisconnect

from app.errors import WandError

#: viser's built client: one self-contained HTML file.
VISER_CLIENT = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
_BIND_LOCK = threading.Lock()


class ViewUnavailable(WandError, RuntimeError):
    """viser could not be started on its private socket."""


@contextlib.contextmanager
def _viser_binds_unix(path: Path) -> Iterator[None]:
    import viser.infra._infra as infra

    real = infra.websockets

    def serve(handler: Any, host: Any, port: Any, **kwargs: Any) -> Any:
        return websockets.asyncio.server.unix_serve(handler, path=str(path), **kwargs)

    view = SimpleNamespace(
        **{name: getattr(real, name) for name in ("exceptions", "datastructures")},
        asyncio=SimpleNamespace(server=SimpleNamespace(serve=serve)),
    )
    with _BIND_LOCK:
        infra.websockets = view  # type: ignore[assignment]
        try:
            yield
        finally:
            infra.websockets = real


class PrivateViser:
    """A viser server listening only on a Unix socket in a private directory.

    Attributes:
        server: the :class:`viser.ViserServer` (scene and GUI as usual).
        socket_path: where it listens.
    """

    def __init__(self) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="wand-teleop-view-")
        directory = Path(self._dir.name)
        directory.chmod(stat.S_IRWXU)
        self.socket_path = directory / "viser.sock"
        # viser prints its (here meaningless) TCP URLs even when not verbose.
        with _viser_binds_unix(self.socket_path), contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        if not self.socket_path.is_socket():
            self.server.stop()
            self._dir.cleanup()
            raise ViewUnavailable(
                f"viser {viser.__version__} did not listen on its private socket; "
                "refusing to serve the view on a network port without checks"
            )

    def stop(self) -> None:
        self.server.stop()
        self._dir.cleanup()


def start_private_viser() -> PrivateViser:
    """Start viser on a private Unix socket (see the module docstring)."""
    return PrivateViser()


class ViserRelay:
    """viser's client page and WebSocket on the console's server, relayed to ``socket_path``."""

    def __init__(self, socket_path: Path) -> None:
        self.socket_path = socket_path
        self._page = VISER_CLIENT.read_bytes()

    def install(self, app: Starlette) -> None:
        """Add the page (``GET /``) and the WebSocket (``/``) to ``app``."""
        app.router.add_route("/", self.page, methods=["GET"], include_in_schema=False)
        app.router.add_websocket_route("/", self.websocket)

    async def page(self, request: Request) -> Response:
        return Response(self._page, media_type="text/html; charset=utf-8")

    async def websocket(self, ws: WebSocket) -> None:
        """Relay one client: the handshake was checked by the security middleware."""
        offered = list(ws.scope.get("subprotocols", ()))
        try:
            upstream = await websockets.asyncio.client.unix_connect(
                str(self.socket_path),
                uri="ws://localhost/",
                subprotocols=[websockets.Subprotocol(p) for p in offered] or None,
                max_size=None,  # viser's scene messages (meshes) are large; viser is trusted
                compression=None,
                open_timeout=10,
            )
        except (OSError, websockets.exceptions.WebSocketException, TimeoutError):
            await ws.close(code=1011)
            return
        await ws.accept(subprotocol=upstream.subprotocol)
        try:
            await _pump(ws, upstream)
        finally:
            await upstream.close()


async def _pump(ws: WebSocket, upstream: websockets.asyncio.client.ClientConnection) -> None:
    async def down() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)

    async def up() -> None:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("bytes") is not None:
                await upstream.send(message["bytes"])
            elif message.get("text") is not None:
                await upstream.send(message["text"])

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            exc = task.exception()
            if exc is not None and not isinstance(
                exc, WebSocketDisconnect | websockets.exceptions.ConnectionClosed
            ):
                raise exc
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        with contextlib.suppress(Exception):
            await ws.close()


__all__ = ["VISER_CLIENT", "PrivateViser", "ViewUnavailable", "ViserRelay", "start_private_viser"]
