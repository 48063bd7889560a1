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
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgspec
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
        threads: the threads viser started for it (its event loop, which serialises and sends
            the scene to each client), so that serve can give them their priority.
    """

    def __init__(self) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="wand-teleop-view-")
        directory = Path(self._dir.name)
        directory.chmod(stat.S_IRWXU)
        self.socket_path = directory / "viser.sock"
        before = set(threading.enumerate())
        # viser prints its (here meaningless) TCP URLs even when not verbose.
        with _viser_binds_unix(self.socket_path), contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        self.threads = [t for t in threading.enumerate() if t not in before]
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


#: What a read-only page's messages may be, to reach viser: its camera (the page's own view; the
#: participant's server has no camera callback).
READ_ONLY_PASSES = frozenset({"ViewerCameraMessage"})
#: The pages' title (viser's client says "Viser").
PAGE_TITLE = "wand-teleop"
#: viser's client shows "Software WebGL rendering detected" (a notice that covers the top left of
#: the scene until closed) when the WebGL renderer's name, read through the
#: ``WEBGL_debug_renderer_info`` extension, is a software one; without the extension it skips
#: that check (its documented path for browsers that hide the renderer). Our pages hide the
#: extension from it; nothing else of the client uses it. The renderer's name stays readable
#: to our own tests as ``window.wandRenderer``.
HIDE_RENDERER_NOTICE = (
    "<script>(() => {"
    "const name = 'WEBGL_debug_renderer_info';"
    "for (const C of [self.WebGLRenderingContext, self.WebGL2RenderingContext]) {"
    " if (!C) continue; const get = C.prototype.getExtension;"
    " C.prototype.getExtension = function (n) {"
    "  if (n !== name) return get.call(this, n);"
    "  const info = get.call(this, n);"
    "  if (info) self.wandRenderer = this.getParameter(info.UNMASKED_RENDERER_WEBGL);"
    "  return null; }; }"
    "})();</script>"
)


def client_page(head_extra: str = "") -> bytes:
    """viser's client page titled :data:`PAGE_TITLE`, with :data:`HIDE_RENDERER_NOTICE` and
    ``head_extra`` before its own scripts."""
    text = VISER_CLIENT.read_text(encoding="utf-8")
    if "<title>Viser</title>" not in text or "</head>" not in text:
        raise ViewUnavailable(f"viser {viser.__version__}'s client page has no <title> to rewrite")
    text = text.replace("<title>Viser</title>", f"<title>{PAGE_TITLE}</title>", 1)
    # Before the bundle (its first <script>): the notice check runs when the app mounts.
    first_script = text.index("<script")
    text = text[:first_script] + HIDE_RENDERER_NOTICE + head_extra + text[first_script:]
    return text.encode("utf-8")


class ViserRelay:
    """viser's client page and WebSocket on the console's server, relayed to ``socket_path``.

    Args:
        socket_path: the private viser's socket.
        path: where the page and its WebSocket are served (the client connects to the URL it
            was loaded from, without a trailing slash).
        head_extra: HTML added to the page's head (styles for the participant's page).
        read_only: relay viser's messages to the page; of what the page sends, only
            :data:`READ_ONLY_PASSES` reaches viser (its camera: viser counts a client as
            connected from its first camera message); the rest is dropped here (counted in
            :attr:`dropped`).
    """

    def __init__(
        self,
        socket_path: Path,
        path: str = "/",
        head_extra: str = "",
        read_only: bool = False,
    ) -> None:
        self.socket_path = socket_path
        self.path = path
        self.read_only = read_only
        self.dropped = 0
        self._page = client_page(head_extra)

    def install(self, app: Starlette) -> None:
        """Add the page (``GET path``) and the WebSocket (``path``) to ``app``."""
        app.router.add_route(self.path, self.page, methods=["GET"], include_in_schema=False)
        app.router.add_websocket_route(self.path, self.websocket)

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
            await _pump(ws, upstream, self._passes if self.read_only else None)
        finally:
            await upstream.close()

    def _passes(self, message: bytes | str) -> bool:
        """Whether a message from a read-only page may go to viser (its camera only)."""
        try:
            raw = message.encode() if isinstance(message, str) else message
            decoded = msgspec.msgpack.decode(raw)
        except (msgspec.DecodeError, TypeError):
            decoded = None
        if isinstance(decoded, dict) and decoded.get("type") in READ_ONLY_PASSES:
            return True
        self.dropped += 1
        return False


async def _pump(
    ws: WebSocket,
    upstream: websockets.asyncio.client.ClientConnection,
    passes: Callable[[bytes | str], bool] | None = None,
) -> None:
    """Relay both ways; with ``passes``, what the page sends only where it says so."""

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
            data = message.get("bytes")
            if data is None:
                data = message.get("text")
            if data is None or (passes is not None and not passes(data)):
                continue
            await upstream.send(data)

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


__all__ = [
    "PAGE_TITLE",
    "VISER_CLIENT",
    "PrivateViser",
    "ViewUnavailable",
    "ViserRelay",
    "client_page",
    "start_private_viser",
]
