"""What hostile input costs the control loop: missed ticks of ``serve`` while it refuses it.

One ``wand-teleop serve`` on loopback; for a fixed window each, a client sends one kind of
input at ``--rate`` requests per second (20 by default, a tracker's worst case in the issue;
0: as fast as each is answered, a flood), bounded by the window and a count, and the loop's
tick and missed-deadline counters are read from ``/api/state`` before and after. The baseline
window sends good single poses over REST at the same pace, in the same run; the table gives
each window's missed fraction, its difference from the baseline's in percentage points, and
the missed ticks per request (the issue measured one 100 000-pose batch at 1 222). Each kind
runs ``--repeats`` windows, each right after a baseline window (the load of a shared machine
drifts); the medians are compared.
Goal (issue 11): every kind of bad input costs under 1 % missed ticks, and is refused (413 /
400 / 422 / an error ack).

    .venv/bin/python benchmarks/bad_input.py [--window 2] [--rate 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from tests.conftest import ServeProcess, start_serve  # noqa: E402 (after the path)


def raw_post(port: int, path: str, announced: int, send_bytes: int) -> str:
    """A POST announcing ``announced`` bytes that sends ``send_bytes``; the status line."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        head = (
            f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            f"Content-Length: {announced}\r\n\r\n"
        )
        sock.sendall(head.encode())
        with contextlib.suppress(OSError):
            sock.sendall(b"[" * send_bytes)
        return sock.recv(4096).decode(errors="replace").split("\r\n", 1)[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--window", type=float, default=2.0, help="seconds per window")
    parser.add_argument("--rate", type=float, default=20.0, help="requests/s (0: a flood)")
    parser.add_argument("--max-requests", type=int, default=2000, help="bound per window")
    parser.add_argument("--repeats", type=int, default=3, help="windows per kind")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        serve = start_serve(Path(tmp))
        try:
            return run(serve, args.window, args.rate, args.max_requests, args.repeats)
        finally:
            serve.stop()


def run(serve: ServeProcess, window: float, rate: float, max_requests: int, repeats: int) -> int:
    api = httpx.Client(base_url=serve.api_url, timeout=60.0)
    ws: ClientConnection = connect(serve.ws_url, max_size=2**22)
    s = api.get("/api/state").json()
    pose = {"t_s": 0.0, **s["start_hand"]}
    batch_100k = json.dumps({"poses": [pose] * 100_000}).encode()
    batch_1001 = json.dumps({"poses": [pose] * 1001}).encode()
    nested = b"[" * 500_000
    json_headers = {"content-type": "application/json"}

    def post(body: bytes, url: str = "/api/poses") -> int:
        return api.post(url, content=body, headers=json_headers).status_code

    def ws_ack(message: str | bytes) -> int:
        ws.send(message)
        ack = json.loads(ws.recv(timeout=30))
        return 200 if ack.get("ok") else int(ack["status"])

    def ws_once(message: str) -> int:
        """A new connection for one message: its ack's status, or the close code."""
        with connect(serve.ws_url, max_size=2**22) as other:
            other.send(message)
            try:
                ack = json.loads(other.recv(timeout=30))
            except ConnectionClosed as closed:
                return closed.rcvd.code if closed.rcvd is not None else 0
        return 200 if ack.get("ok") else int(ack["status"])

    kinds: list[tuple[str, Callable[[], Any]]] = [
        ("baseline: good pose (REST)", lambda: api.post("/api/pose", json=pose).status_code),
        ("100 000-pose batch, 4.9 MB", lambda: post(batch_100k)),
        ("1 001-pose batch", lambda: post(batch_1001)),
        ("100 MB body (announced)", lambda: raw_post(serve.api_port, "/api/poses", 10**8, 10**6)),
        ("500 kB nested JSON (REST)", lambda: post(nested, "/api/pose")),
        (
            "hand 100 m away (REST)",
            lambda: (
                api.post("/api/pose", json={**pose, "position_m": [100.0, 0.0, 0.0]}).status_code
            ),
        ),
        ("WS binary frame, 10 kB", lambda: ws_ack(b"\x00" * 10_000)),
        ("WS text message, 50 kB", lambda: ws_ack("[" * 50_000)),
        ("WS text message, 1 MB (1009)", lambda: ws_once("[" * 1_000_000)),
        ("(ref) WS connect, 1 good pose", lambda: ws_once(json.dumps(pose))),
        ("WS nested message", lambda: ws_ack("{" * 2000 + "}" * 2000)),
        ("WS good pose (after all)", lambda: ws_ack(json.dumps(pose))),
    ]

    def measure(send: Callable[[], Any]) -> tuple[int, float, float, float, list[str]]:
        before = api.get("/api/state").json()["loop"]
        t0 = time.monotonic()
        n = 0
        statuses: set[str] = set()
        while time.monotonic() - t0 < window and n < max_requests:
            answer = str(send())
            statuses.add(answer.split(" ")[1] if answer.startswith("HTTP") else answer)
            n += 1
            if rate > 0:
                delay = t0 + n / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        elapsed = time.monotonic() - t0
        after = api.get("/api/state").json()["loop"]
        ticks = after["ticks"] - before["ticks"]
        missed = after["missed_ticks"] - before["missed_ticks"]
        return n, elapsed, ticks, missed, sorted(statuses)

    # Each kind right after a baseline window of its own: the machine's load drifts (other
    # processes share its two CPUs), so each is compared with its neighbour in time.
    def fraction(m: tuple[int, float, float, float, list[str]]) -> float:
        return m[3] / max(1.0, m[2] + m[3])

    baseline = kinds[0][1]
    rows = []
    for name, send in kinds[1:]:
        bases, runs = [], []
        for _ in range(repeats):
            bases.append(fraction(measure(baseline)))
            runs.append(measure(send))
        n = sum(r[0] for r in runs)
        ticks = sum(r[2] for r in runs)
        missed = sum(r[3] for r in runs)
        statuses = sorted({st for r in runs for st in r[4]})
        median = float(np.median([fraction(r) for r in runs]))
        rows.append((name, n, ticks, missed, statuses, median, float(np.median(bases))))
    ws.close()
    final = api.get("/api/state").json()
    api.close()

    pace = f"{rate:.0f} requests/s" if rate > 0 else "as fast as answered (flood)"
    print(f"\nBad input against serve's 1 kHz loop, {window:.0f} s per kind at {pace}")
    print(
        f"({repeats} windows of each, each after a baseline window of good REST poses at the "
        "same pace; medians over the windows)\n"
    )
    header = (
        f"{'input':<30} {'sent':>5} {'ticks':>7} {'missed':>7} {'median %':>9} "
        f"{'base %':>7} {'pp vs base':>10} {'per req':>8}  answers"
    )
    print(header)
    print("-" * len(header))
    worst = 0.0
    for name, n, ticks, missed, statuses, median, base_median in rows:
        worst = max(worst, median - base_median)
        print(
            f"{name:<30} {n:>5} {ticks:>7.0f} {missed:>7.0f} {median * 100:>8.2f}% "
            f"{base_median * 100:>6.2f}% {(median - base_median) * 100:>+10.2f} "
            f"{missed / max(1, n):>8.3f}  {', '.join(statuses)}"
        )
    print(
        f"\nloop faulted ticks: {final['loop']['faulted_ticks']:.0f}, fault: {final['fault']}; "
        f"worst median excess over the baseline {worst * 100:+.2f} pp (goal < 1 %: "
        f"{'yes' if worst < 0.01 else 'NO'})"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
