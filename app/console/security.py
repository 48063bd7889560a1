"""Who may use the console: Host, Origin, fetch-site, content-type and access-token checks.

One ASGI middleware (:class:`SecurityMiddleware`) in front of the whole console application
(the API, the questionnaire page and the relayed viser view), for HTTP requests and WebSocket
handshakes alike, so no route can forget a check. In order:

1. ``Host`` must name the server (:attr:`Access.hosts` at :attr:`Access.port`): a DNS-rebinding
   page, whose requests carry the attacker's host name, gets 400 and no content.
2. ``Origin``, when present, must be one of the console's own origins (403). Browsers send it
   with every state-changing request and every WebSocket handshake; programs (trackers,
   scripts) usually send none, and are held by the token instead. ``Sec-Fetch-Site:
   cross-site`` or ``same-site`` (a page on another port of the same host) outside a top-level
   navigation is refused the same way.
3. The access token, when :attr:`Access.console_token` is set: ``Authorization: Bearer``, the
   ``token`` query parameter or the cookie set by the console's link. Missing or wrong: 401 and
   nothing runs. The tablet token (:attr:`Access.tablet_token`) opens only
   :data:`TABLET_ROUTES`, the pointer's (:attr:`Access.pointer_token`, a phone or headset as
   the hand) only :data:`POINTER_ROUTES`, the participant page's
   (:attr:`Access.participant_token`) only :data:`PARTICIPANT_ROUTES` (403 elsewhere). The role
   is left in the scope (``scope["wand_role"]``) for the pose stream, which names a pointer's
   source itself.
4. State-changing methods take ``application/json`` only (415): an HTML form or a ``text/plain``
   "simple" request, which a foreign page can send without a CORS preflight, never reaches a
   route. A request without a body and without a content type is let through.

Every HTTP response also gets headers that forbid framing the console in another page (so a
foreign page cannot trick a click on a button) and sniffing content types.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import hmac
import html
import ipaddress
import json
import secrets
import socket
from collections.abc import Awaitable, Callable, Iterable, MutableMapping
from dataclasses import dataclass, field
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qsl, urlencode

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: Environment variable that gives the console's access token instead of a generated one.
TOKEN_ENV = "WAND_TELEOP_TOKEN"
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
#: (method, path) pairs the questionnaire tablet's token opens.
TABLET_ROUTES = frozenset(
    {
        ("GET", "/questionnaire"),
        ("GET", "/api/questionnaires/due"),
        ("POST", "/api/questionnaires"),
    }
)
#: (method, path) pairs the pointer's token opens (the page, its settings, the pose stream).
POINTER_ROUTES = frozenset(
    {
        ("GET", "/pointer"),
        ("GET", "/api/pointer"),
        ("GET", "/api/ws/pose"),
    }
)
#: (method, path) pairs the participant page's token opens: the page and its WebSocket (a
#: WebSocket handshake counts as a GET), whose relay drops whatever the page sends.
PARTICIPANT_ROUTES = frozenset({("GET", "/participant")})
#: Pages that a link with ``?token=`` opens: the token moves into a cookie and out of the URL.
LINK_PAGES = frozenset({"/", "/questionnaire", "/pointer", "/participant", "/gamepad"})
#: The 401's reason, by where the token was looked for: nowhere, or a wrong one in the
#: Authorization header, in a link's ``?token=`` or in a cookie (an earlier run's: tokens are
#: new each time serve starts, unless ``--token-file`` or the environment gives one).
TOKEN_REFUSALS = {
    "": "an access token is required: open the console through the URL serve printed, or "
    "send 'Authorization: Bearer <token>'",
    "header": "the Bearer token is not this server's: serve makes new tokens each time it "
    "starts (unless --token-file gives one): use the token it printed this time",
    "link": "this link's token is not this server's: serve makes new tokens each time it "
    "starts (unless --token-file gives one): open the URL it printed this time",
    # A tablet's, pointer's or participant's page: their links are this start's, shown by the
    # console (they stay the same across starts only with --token-file or the environment).
    "role link": "this link's token is not this server's: serve makes new links each time it "
    "starts, unless it is given its console token (--token-file): open the link the console "
    "shows now (its Tablet tab, the pointer's and the participant's links)",
    "cookie": "this browser's access is from an earlier start of serve, whose tokens are no "
    "longer valid: open the URL serve printed this time",
}
#: Where the middleware leaves the request's role ("console", "tablet", "pointer",
#: "participant").
ROLE_KEY = "wand_role"
SECURITY_HEADERS = (
    (b"x-frame-options", b"DENY"),
    (b"content-security-policy", b"frame-ancestors 'none'"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
)


def new_token() -> str:
    """A fresh random token (256 bits, URL-safe)."""
    return secrets.token_urlsafe(32)


def role_token(console_token: str, role: str) -> str:
    """The token of ``role`` (``"tablet"``, ``"pointer"``, ``"participant"``) derived from a
    console token that outlives a restart (``--token-file``, the environment): HMAC-SHA256 of
    the role under it, URL-safe. The same links then open the tablet, the pointer and the
    participant's page after serve restarts (a crash mid-session: the participant's screen
    reconnects by itself), and none of them tells the console's token."""
    digest = hmac.new(console_token.encode(), f"wand-teleop {role}".encode(), hashlib.sha256)
    return base64.urlsafe_b64encode(digest.digest()).rstrip(b"=").decode()


def is_loopback(host: str) -> bool:
    """Whether binding to ``host`` only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_names(bind: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """The names a client may use in ``Host`` for a server bound to ``bind``.

    Loopback: the loopback names. A wildcard (``0.0.0.0``, ``::``): the loopback names, this
    machine's host name and the addresses it resolves to. Any other address: that address.
    ``extra`` (``serve --server-name``) adds names such as a lab PC's DNS name.
    """
    names = {bind.lower()}
    if is_loopback(bind):
        names |= LOOPBACK_NAMES
    elif bind in ("0.0.0.0", "::", ""):
        names |= LOOPBACK_NAMES
        hostname = socket.gethostname()
        names |= {hostname.lower(), socket.getfqdn().lower()}
        with contextlib.suppress(OSError):
            names |= {str(info[4][0]) for info in socket.getaddrinfo(hostname, None)}
    names |= {n.lower() for n in extra}
    names.discard("")
    return frozenset(names)


def _url_host(name: str) -> str:
    return f"[{name}]" if ":" in name else name


@dataclass(frozen=True)
class Access:
    """What the console accepts.

    Attributes:
        hosts: host names (lower case, no port) that name this server.
        port: the port it listens on.
        console_token: the experimenter's token; None: no token needed (loopback default).
        tablet_token: the questionnaire tablet's token (only :data:`TABLET_ROUTES`); None
            when no token is needed.
        pointer_token: the phone or headset pointer's token (only :data:`POINTER_ROUTES`);
            None when no token is needed.
        scheme: ``"https"`` under ``serve --tls``, else ``"http"`` (the origins and links).
        participant_token: the participant page's token (only :data:`PARTICIPANT_ROUTES`: a
            screen or headset that shows the scene and can do nothing else); None when no
            token is needed.
    """

    hosts: frozenset[str]
    port: int
    console_token: str | None = None
    tablet_token: str | None = None
    pointer_token: str | None = None
    scheme: str = "http"
    participant_token: str | None = None
    origins: frozenset[str] = field(init=False)

    def __post_init__(self) -> None:
        if self.scheme not in ("http", "https"):
            raise ValueError(f"scheme must be http or https, got {self.scheme!r}")
        origins = {f"{self.scheme}://{_url_host(h)}:{self.port}" for h in self.hosts}
        if self.port == (443 if self.scheme == "https" else 80):
            origins |= {f"{self.scheme}://{_url_host(h)}" for h in self.hosts}
        object.__setattr__(self, "origins", frozenset(origins))

    @property
    def tokens_required(self) -> bool:
        return self.console_token is not None

    @property
    def console_cookie(self) -> str:
        # Cookies are shared by every port of a host: one name per console port.
        return f"wand_console_{self.port}"

    @property
    def tablet_cookie(self) -> str:
        return f"wand_tablet_{self.port}"

    @property
    def pointer_cookie(self) -> str:
        return f"wand_pointer_{self.port}"

    @property
    def participant_cookie(self) -> str:
        return f"wand_participant_{self.port}"

    def cookie_for(self, role: str) -> str:
        return {
            "tablet": self.tablet_cookie,
            "pointer": self.pointer_cookie,
            "participant": self.participant_cookie,
        }.get(role, self.console_cookie)

    def link(
        self,
        host: str,
        path: str = "/",
        tablet: bool = False,
        pointer: bool = False,
        participant: bool = False,
    ) -> str:
        """The URL to open (with its token when one is needed)."""
        url = f"{self.scheme}://{_url_host(host)}:{self.port}{path}"
        token = self.console_token
        if tablet:
            token = self.tablet_token
        elif pointer:
            token = self.pointer_token
        elif participant:
            token = self.participant_token
        return f"{url}?{urlencode({'token': token})}" if token else url

    def host_allowed(self, header: str | None) -> bool:
        if not header:
            return False
        name, port = _split_host(header)
        return name is not None and name in self.hosts and port == self.port

    def role(self, token: str | None) -> str | None:
        """``"console"``, ``"tablet"``, ``"pointer"``, ``"participant"`` or None for ``token``
        (constant-time comparisons)."""
        if not self.tokens_required:
            return "console"
        if not token:
            return None
        given = token.encode()
        if self.console_token and hmac.compare_digest(given, self.console_token.encode()):
            return "console"
        if self.tablet_token and hmac.compare_digest(given, self.tablet_token.encode()):
            return "tablet"
        if self.pointer_token and hmac.compare_digest(given, self.pointer_token.encode()):
            return "pointer"
        if self.participant_token and hmac.compare_digest(given, self.participant_token.encode()):
            return "participant"
        return None


def _split_host(header: str) -> tuple[str | None, int]:
    """(lower-case name, port) of a ``Host`` header value; port 80 when absent."""
    value = header.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None, 0
        name, rest = value[1:end], value[end + 1 :]
    else:
        name, _, port_text = value.partition(":")
        rest = f":{port_text}" if port_text else ""
    if not rest:
        return name, 80
    if not rest.startswith(":") or not rest[1:].isdigit():
        return None, 0
    return name, int(rest[1:])


def _headers(scope: Scope) -> dict[str, str]:
    """The request's headers by lower-case name; repeated ones joined (cookies with ``;``)."""
    out: dict[str, str] = {}
    for key, value in scope.get("headers", ()):
        name, text = key.decode("latin-1").lower(), value.decode("latin-1")
        if name in out:
            text = f"{out[name]}{'; ' if name == 'cookie' else ', '}{text}"
        out[name] = text
    return out


class SecurityMiddleware:
    """The checks of this module in front of ``app`` (HTTP and WebSocket)."""

    def __init__(self, app: ASGIApp, access: Access) -> None:
        self.app = app
        self.access = access

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        refusal = self._refusal(scope, headers)
        if refusal is not None:
            status, message, extra = refusal
            if scope["type"] == "websocket":
                await receive()  # the handshake's websocket.connect
                await _deny_websocket(scope, send, status, message)
            else:
                await _respond(send, status, message, extra, _navigation(scope, headers))
            return
        if scope["type"] == "http":
            link = self._link_redirect(scope)
            if link is not None:
                await _redirect(send, *link)
                return
            await self.app(scope, receive, _with_security_headers(send))
            return
        await self.app(scope, receive, send)

    def _refusal(
        self, scope: Scope, headers: dict[str, str]
    ) -> tuple[int, str, list[tuple[bytes, bytes]]] | None:
        access = self.access
        if not access.host_allowed(headers.get("host")):
            return 400, "unknown Host: this server answers only to its own names", []
        origin = headers.get("origin")
        if origin is not None and origin.lower().rstrip("/") not in access.origins:
            return 403, "cross-origin request refused", []
        site = headers.get("sec-fetch-site", "").lower()
        if site in ("cross-site", "same-site") and headers.get("sec-fetch-mode") != "navigate":
            return 403, "cross-site request refused", []
        token, source = self._token(scope, headers)
        role = access.role(token)
        if role is None:
            return 401, TOKEN_REFUSALS[source if token else ""], [(b"www-authenticate", b"Bearer")]
        method = "GET" if scope["type"] == "websocket" else scope["method"]
        if role == "tablet" and (method, scope["path"]) not in TABLET_ROUTES:
            return 403, "the questionnaire tablet's token opens only the questionnaire", []
        if role == "pointer" and (method, scope["path"]) not in POINTER_ROUTES:
            return 403, "the pointer's token opens only the pointer page and its pose stream", []
        if role == "participant" and (method, scope["path"]) not in PARTICIPANT_ROUTES:
            return 403, "the participant page's token opens only the participant page", []
        scope[ROLE_KEY] = role
        if scope["type"] == "http" and method in STATE_CHANGING:
            content_type = headers.get("content-type")
            if content_type is not None:
                media = content_type.split(";", 1)[0].strip().lower()
                if media != "application/json":
                    return 415, "this route takes application/json only", []
            elif headers.get("content-length", "0") not in ("", "0") or (
                "transfer-encoding" in headers
            ):
                return 415, "this route takes application/json only", []
        return None

    def _token(self, scope: Scope, headers: dict[str, str]) -> tuple[str | None, str]:
        """The token presented and where (a key of :data:`TOKEN_REFUSALS`): a valid one if
        any cookie holds one, else the first stale cookie's (an earlier run's)."""
        auth = headers.get("authorization", "")
        if auth[:7].lower() == "bearer ":
            return auth[7:].strip(), "header"
        query = dict(parse_qsl(scope.get("query_string", b"").decode("latin-1")))
        if "token" in query:
            role_page = scope.get("path") in ("/questionnaire", "/pointer", "/participant")
            return query["token"], "role link" if role_page else "link"
        if "cookie" in headers:
            cookie: SimpleCookie = SimpleCookie()
            try:
                cookie.load(headers["cookie"])
            except Exception:  # a malformed cookie header is no token
                return None, ""
            # The console's cookie wins over the others when a browser holds several.
            access = self.access
            names = (
                access.console_cookie,
                access.tablet_cookie,
                access.pointer_cookie,
                access.participant_cookie,
            )
            held = [cookie[name].value for name in names if name in cookie]
            valid = [value for value in held if access.role(value) is not None]
            if valid or held:
                return (valid or held)[0], "cookie"
        return None, ""

    def _link_redirect(self, scope: Scope) -> tuple[str, str, str] | None:
        """(location, cookie name, token) when a link's ``?token=`` should become a cookie."""
        if not self.access.tokens_required or scope["method"] != "GET":
            return None
        if scope["path"] not in LINK_PAGES:
            return None
        pairs = parse_qsl(scope.get("query_string", b"").decode("latin-1"))
        token = dict(pairs).get("token")
        role = self.access.role(token)
        if token is None or role is None:
            return None
        rest = urlencode([(k, v) for k, v in pairs if k != "token"])
        location = scope["path"] + (f"?{rest}" if rest else "")
        return location, self.access.cookie_for(role), token


def _with_security_headers(send: Send) -> Send:
    async def wrapped(message: Message) -> None:
        if message["type"] == "http.response.start":
            present = {k.lower() for k, _ in message.get("headers", ())}
            extra = [(k, v) for k, v in SECURITY_HEADERS if k not in present]
            message["headers"] = [*message.get("headers", ()), *extra]
        await send(message)

    return wrapped


async def _respond(
    send: Send,
    status: int,
    message: str,
    extra: list[tuple[bytes, bytes]] | None = None,
    page: bool = False,
) -> None:
    """The refusal ``message``: JSON ``{"detail": ...}``, or (``page``) a small HTML page with
    the same words, for a browser that opened a page."""
    if page:
        text = html.escape(message[:1].upper() + message[1:])
        body = (
            "<!doctype html><html lang=en><meta charset=utf-8>"
            '<meta name=viewport content="width=device-width,initial-scale=1">'
            f"<title>wand-teleop: {status}</title>"
            '<body style="font:18px/1.5 system-ui,sans-serif;max-width:40em;margin:3em auto;'
            'padding:0 1em;color:#222">'
            f'<h1 style="font-size:1.4em">wand-teleop cannot open this page</h1><p>{text}.</p>'
            "</body></html>"
        ).encode()
        kind = [(b"content-type", b"text/html; charset=utf-8"), (b"cache-control", b"no-store")]
    else:
        body = json.dumps({"detail": message}).encode()
        kind = [(b"content-type", b"application/json")]
    headers = [
        *kind,
        (b"content-length", str(len(body)).encode()),
        *SECURITY_HEADERS,
        *(extra or []),
    ]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _navigation(scope: Scope, headers: dict[str, str]) -> bool:
    """A browser opening a page (not a script or a page's fetch): it gets its refusal as a page
    to read instead of JSON."""
    if scope["method"] != "GET":
        return False
    mode = headers.get("sec-fetch-mode")
    if mode is not None:
        return mode == "navigate"
    return "text/html" in headers.get("accept", "")


async def _redirect(send: Send, location: str, cookie_name: str, token: str) -> None:
    cookie = f"{cookie_name}={token}; Path=/; HttpOnly; SameSite=Strict"
    headers = [
        (b"location", location.encode("latin-1")),
        (b"set-cookie", cookie.encode("latin-1")),
        (b"content-length", b"0"),
        (b"cache-control", b"no-store"),
        *SECURITY_HEADERS,
    ]
    await send({"type": "http.response.start", "status": 303, "headers": headers})
    await send({"type": "http.response.body", "body": b""})


async def _deny_websocket(scope: Scope, send: Send, status: int, message: str) -> None:
    """Refuse a handshake before it is accepted: ``status`` where the server can say it
    (the ASGI denial-response extension), otherwise a close, which servers answer with 403."""
    if "websocket.http.response" in scope.get("extensions", {}):
        body = json.dumps({"detail": message}).encode()
        await send(
            {
                "type": "websocket.http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "websocket.http.response.body", "body": body})
        return
    await send({"type": "websocket.close", "code": 1008})


__all__ = [
    "LOOPBACK_NAMES",
    "PARTICIPANT_ROUTES",
    "POINTER_ROUTES",
    "ROLE_KEY",
    "TABLET_ROUTES",
    "TOKEN_ENV",
    "Access",
    "SecurityMiddleware",
    "host_names",
    "is_loopback",
    "new_token",
]


def qr_pixels(text: str, scale: int = 5, border: int = 4) -> Any:
    """``text`` as a QR code: an RGB image (uint8, black on white) for the console to show,
    so the tablet opens its link by pointing its camera at the screen."""
    import numpy as np
    import segno

    modules = np.array(segno.make(text, error="m").matrix, dtype=bool)
    modules = np.pad(modules, border, constant_values=False)
    pixels = np.where(modules, 0, 255).astype(np.uint8)
    pixels = np.kron(pixels, np.ones((scale, scale), dtype=np.uint8))
    return np.repeat(pixels[:, :, None], 3, axis=2)
