"""Who can use a real ``serve``: every route of its OpenAPI schema and both WebSockets, tried
without a token, with a wrong one, with the tablet's, with a foreign Host, a foreign Origin and
a text/plain body; and every TCP port the process listens on, with a foreign Host.

The routes come from the schema, so a new route is covered without touching this file.
"""

from __future__ import annotations

import asyncio
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import viser
import websockets
import websockets.asyncio.client

from tests.conftest import ServeProcess

pytestmark = pytest.mark.e2e

FOREIGN_HOST = "evil.example"
FOREIGN_ORIGIN = "http://127.0.0.2:8123"
STATE_CHANGING = {"post", "put", "patch", "delete"}


@pytest.fixture(scope="module")
def guarded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    """``serve --token`` on loopback: every route needs the token."""
    from tests.conftest import start_serve

    process = start_serve(tmp_path_factory.mktemp("guarded"), "--token")
    try:
        yield process
    finally:
        process.stop()


def _operations(serve: ServeProcess) -> list[tuple[str, str, dict[str, Any]]]:
    schema = httpx.get(f"{serve.api_url}/openapi.json", headers=serve.auth).json()
    ops = [
        (method, path, op)
        for path, item in schema["paths"].items()
        for method, op in item.items()
        if method in {"get", "put", "post", "delete", "patch"}
    ]
    assert len(ops) >= 15, ops  # the schema is the list: it must not come back empty
    return ops


def _body(op: dict[str, Any]) -> bytes:
    # Any JSON object: the checks come before the body is even read.
    return b'{"force": true}' if "requestBody" in op else b""


def _observable(serve: ServeProcess) -> dict[str, Any]:
    """What an attack could change: the session's state and the stored questionnaires."""
    state = httpx.get(f"{serve.api_url}/api/state", headers=serve.auth).json()
    rows = httpx.get(f"{serve.api_url}/api/questionnaires", headers=serve.auth).json()
    keep = ("state", "mode", "feedback", "participant", "estopped", "trial_running", "desired")
    return {**{k: state[k] for k in keep}, "questionnaires": rows}


def _request(
    serve: ServeProcess, method: str, path: str, headers: dict[str, str], body: bytes = b""
) -> httpx.Response:
    base = {"Content-Type": "application/json"} if body else {}
    return httpx.request(
        method.upper(), f"{serve.api_url}{path}", headers={**base, **headers}, content=body
    )


def test_every_route_refuses_a_missing_or_wrong_token_and_changes_nothing(
    guarded: ServeProcess,
) -> None:
    assert guarded.token, guarded.output()
    before = _observable(guarded)
    for method, path, op in _operations(guarded):
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Cookie": "x=1"}):
            r = _request(guarded, method, path, headers, _body(op))
            assert r.status_code == 401, (method, path, headers, r.status_code, r.text)
            assert r.json()["detail"]
        wrong_query = _request(guarded, method, f"{path}?token=wrong", {}, _body(op))
        assert wrong_query.status_code == 401, (method, path)
    # The documentation, the view and the questionnaire page too.
    for path in ("/", "/docs", "/openapi.json", "/questionnaire"):
        assert httpx.get(f"{guarded.api_url}{path}").status_code == 401, path
    assert _observable(guarded) == before


def test_a_refused_token_says_where_it_was_wrong_and_a_browser_gets_a_page(
    guarded: ServeProcess,
) -> None:
    """No token, a wrong Bearer token, a wrong link and an earlier run's cookie each get their
    own reason (they all read "a token is required" before, the stale cookie the commonest
    after a restart); a browser opening a page reads it as a page, not as raw JSON, and a
    script or a page's fetch still gets JSON."""
    url = f"{guarded.api_url}/api/state"
    cookie = f"wand_console_{guarded.api_port}=from-an-earlier-run"
    reasons = {
        "required": httpx.get(url),
        "Bearer token is not this server's": httpx.get(url, headers={"Authorization": "Bearer x"}),
        "link's token is not this server's": httpx.get(url, params={"token": "x"}),
        "earlier start of serve": httpx.get(url, headers={"Cookie": cookie}),
    }
    for words, r in reasons.items():
        assert r.status_code == 401 and words in r.json()["detail"], (words, r.text)
    navigate = {"Sec-Fetch-Mode": "navigate", "Accept": "text/html,*/*", "Cookie": cookie}
    for path in ("/", "/participant", "/questionnaire"):
        page = httpx.get(f"{guarded.api_url}{path}", headers=navigate)
        assert page.status_code == 401, path
        assert page.headers["content-type"].startswith("text/html"), path
        assert "earlier start of serve" in page.text and "<title>wand-teleop" in page.text
        assert page.headers["x-frame-options"] == "DENY"
    fetch = httpx.get(url, headers={"Sec-Fetch-Mode": "cors", "Accept": "text/html,*/*"})
    assert fetch.status_code == 401 and fetch.json()["detail"]
    # An old tablet or participant link: where this start's links are (--token-file keeps the
    # console's token only when it is given; it said so for every link).
    for path in ("/participant", "/questionnaire"):
        r = httpx.get(f"{guarded.api_url}{path}", params={"token": "an-earlier-start"})
        assert r.status_code == 401 and "the link the console shows now" in r.json()["detail"]


def test_the_tablet_token_opens_the_questionnaire_and_nothing_else(
    guarded: ServeProcess,
) -> None:
    tablet = re.search(r"token=([^&\s]+)", guarded.tablet_url)
    assert tablet and tablet.group(1) != guarded.token
    headers = {"Authorization": f"Bearer {tablet.group(1)}"}
    before = _observable(guarded)
    allowed = {("get", "/api/questionnaires/due"), ("post", "/api/questionnaires")}
    for method, path, op in _operations(guarded):
        if (method, path) in allowed:
            continue
        r = _request(guarded, method, path, headers, _body(op))
        assert r.status_code == 403, (method, path, r.status_code)
    due = httpx.get(f"{guarded.api_url}/api/questionnaires/due", headers=headers)
    assert due.status_code == 200 and due.json()["participant"] == before["participant"]
    # The tablet's link opens the page: its token moves into a cookie, out of the address.
    with httpx.Client(base_url=guarded.api_url) as browser:
        first = browser.get(guarded.tablet_url.split(str(guarded.api_port), 1)[1])
        assert first.status_code == 303 and first.headers["location"] == "/questionnaire"
        assert "HttpOnly" in first.headers["set-cookie"]
        assert "SameSite=Strict" in first.headers["set-cookie"]
        page = browser.get("/questionnaire")
        assert page.status_code == 200 and "<form" in page.text
        assert browser.get("/api/state").status_code == 403
    assert _observable(guarded) == before


def test_the_console_link_opens_the_view_and_the_api(guarded: ServeProcess) -> None:
    path = guarded.console_url.split(str(guarded.api_port), 1)[1]
    with httpx.Client(base_url=guarded.api_url) as browser:
        first = browser.get(path)
        assert first.status_code == 303 and first.headers["location"] == "/"
        view = browser.get("/")
        assert view.status_code == 200 and '<div id="root">' in view.text
        assert view.headers["x-frame-options"] == "DENY"
        assert browser.get("/api/state").status_code == 200


@pytest.mark.parametrize("which", ["open", "guarded"])
def test_every_route_refuses_a_foreign_host_origin_or_non_json_body(
    which: str, serve: ServeProcess, guarded: ServeProcess
) -> None:
    target = serve if which == "open" else guarded
    before = _observable(target)
    for method, path, op in _operations(target):
        body = _body(op)
        r = _request(target, method, path, {**target.auth, "Host": FOREIGN_HOST}, body)
        assert r.status_code == 400, (method, path, r.status_code)
        assert r.content == b'{"detail": "unknown Host: this server answers only to its own names"}'
        r = _request(
            target, method, path, {**target.auth, "Host": f"127.0.0.1:{target.api_port + 1}"}
        )
        assert r.status_code == 400, (method, path, "port")
        r = _request(target, method, path, {**target.auth, "Origin": FOREIGN_ORIGIN}, body)
        assert r.status_code == 403, (method, path, r.status_code)
        # Another port of the same host is another origin (and "same-site" for the browser).
        other = f"http://127.0.0.1:{target.api_port + 1}"
        r = _request(target, method, path, {**target.auth, "Origin": other}, body)
        assert r.status_code == 403, (method, path, "other port")
        r = _request(target, method, path, {**target.auth, "Sec-Fetch-Site": "cross-site"}, body)
        assert r.status_code == 403, (method, path, "sec-fetch-site")
        if method in STATE_CHANGING:
            for content_type in (
                "text/plain",
                "application/x-www-form-urlencoded",
                "multipart/form-data; boundary=x",
            ):
                r = _request(
                    target, method, path, {**target.auth, "Content-Type": content_type}, b"{}"
                )
                assert r.status_code == 415, (method, path, content_type, r.status_code)
    assert _observable(target) == before


def _handshake(url: str, headers: dict[str, str], subprotocols: list[str] | None = None) -> int:
    """The HTTP status of a WebSocket handshake (101 when it opened)."""

    async def attempt() -> int:
        try:
            async with websockets.asyncio.client.connect(
                url,
                additional_headers=headers,
                subprotocols=[websockets.Subprotocol(p) for p in subprotocols or []] or None,
                open_timeout=20,
            ):
                return 101
        except websockets.exceptions.InvalidStatus as exc:
            return int(exc.response.status_code)

    return asyncio.run(attempt())


def test_both_websockets_refuse_foreign_hosts_origins_and_missing_tokens(
    serve: ServeProcess, guarded: ServeProcess
) -> None:
    viser_protocol = [f"viser-v{viser.__version__}"]
    for target in (serve, guarded):
        ws = target.api_url.replace("http://", "ws://")
        for path, protocols in (("/api/ws/pose", None), ("/", viser_protocol)):
            url = f"{ws}{path}"
            assert _handshake(url, target.auth, protocols) == 101, url
            assert _handshake(url, {**target.auth, "Origin": FOREIGN_ORIGIN}, protocols) == 403
            assert _handshake(url, {**target.auth, "Host": FOREIGN_HOST}, protocols) == 400
            if target is guarded:
                assert _handshake(url, {}, protocols) == 401
                assert _handshake(url, {"Authorization": "Bearer wrong"}, protocols) == 401
            own_origin = f"http://127.0.0.1:{target.api_port}"
            assert _handshake(url, {**target.auth, "Origin": own_origin}, protocols) == 101


def _listening_tcp_ports(pid: int) -> set[int]:
    """The TCP ports process ``pid`` listens on (from /proc: its sockets' inodes)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        found = re.fullmatch(r"socket:\[(\d+)\]", target)
        if found:
            inodes.add(found.group(1))
    ports = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # 0A: LISTEN
                ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def _unix_sockets(pid: int) -> list[str]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        found = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(fd))
        if found:
            inodes.add(found.group(1))
    paths = []
    for line in Path(f"/proc/{pid}/net/unix").read_text().splitlines()[1:]:
        fields = line.split()
        if len(fields) >= 8 and fields[6] in inodes:
            paths.append(fields[7])
    return paths


def test_serve_opens_one_port_and_a_foreign_host_gets_nothing_on_it(
    serve: ServeProcess, guarded: ServeProcess
) -> None:
    for target in (serve, guarded):
        ports = _listening_tcp_ports(target.process.pid)
        # viser listens on a private Unix socket only: the console's port is the one TCP port.
        assert ports == {target.api_port}, ports
        # Two private viser servers: the console's view and the participant's.
        views = [p for p in _unix_sockets(target.process.pid) if p.endswith("viser.sock")]
        assert len(views) == 2, views
        for view in views:
            directory = Path(view).parent
            assert directory.stat().st_mode & 0o077 == 0, oct(directory.stat().st_mode)
        for port in ports:
            for path in ("/", "/participant", "/pointer", "/docs", "/questionnaire", "/api/state"):
                r = httpx.get(
                    f"http://127.0.0.1:{port}{path}", headers={**target.auth, "Host": FOREIGN_HOST}
                )
                assert r.status_code == 400, (port, path)
                assert b"viser" not in r.content.lower() and len(r.content) < 200


def test_tokens_follow_the_bind_address_and_come_from_the_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from app.cli import build_parser
    from app.console.server import access_for

    def access(*argv: str) -> Any:
        return access_for(build_parser("serve").parse_args(["serve", *argv]))

    monkeypatch.delenv("WAND_TELEOP_TOKEN", raising=False)
    assert access().console_token is None, "loopback without --token: no token"
    lan = access("--host", "0.0.0.0")
    assert lan.console_token and lan.tablet_token and lan.console_token != lan.tablet_token
    assert access("--host", "0.0.0.0").console_token != lan.console_token, "one per run"
    assert access("--host", "192.0.2.7").console_token
    assert access("--token").console_token
    monkeypatch.setenv("WAND_TELEOP_TOKEN", "from-the-environment")
    assert access("--token").console_token == "from-the-environment"
    assert access("--host", "0.0.0.0").console_token == "from-the-environment"
    assert access().console_token is None, "a token in the environment alone changes nothing"
    (tmp_path / "token").write_text("from-a-file\n")
    first = access("--token-file", str(tmp_path / "token"))
    assert first.console_token == "from-a-file"
    # The other links survive a restart with the same console token (the participant's
    # screen and the tablet reconnect), each its own and none the console's.
    again = access("--token-file", str(tmp_path / "token"))
    roles = (first.tablet_token, first.pointer_token, first.participant_token)
    assert roles == (again.tablet_token, again.pointer_token, again.participant_token)
    assert len({first.console_token, *roles}) == 4
    assert all(t and "from-a-file" not in t for t in roles)
    assert access("--host", "0.0.0.0").tablet_token != lan.tablet_token, "fresh without a file"
    assert "lab-pc.local" in access("--host", "0.0.0.0", "--server-name", "lab-pc.local").hosts
    assert access("--host", "192.0.2.7").hosts == frozenset({"192.0.2.7"})


def test_participant_flag_follows_the_label_rule() -> None:
    from app.cli import build_parser

    parser = build_parser("serve")
    with pytest.raises(SystemExit):
        parser.parse_args(["serve", "--participant", "=HYPERLINK(1)"])
    assert parser.parse_args(["serve", "--participant", "P07"]).participant == "P07"
