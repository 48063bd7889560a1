"""Pose ingestion over the WebSocket: ``serve`` against a bare FastAPI echo, in the same run.

One client on loopback streams hand poses at a fixed rate for a bounded time, first to a bare
FastAPI WebSocket endpoint that parses the JSON and acknowledges it (the baseline: the cost of
uvicorn, the WebSocket and JSON alone), then to ``wand-teleop serve``'s ``/api/ws/pose`` during
a running trial (the pose is validated, converted to the world frame and handed to the session,
which maps it to the desired effector, before the acknowledgement; the control loop servoes
towards it at its next tick). Latency is send -> acknowledgement, per sequence number.

Goal: 1000 poses/s sustained, p50 and p99 within 1.5x of the echo's, under 1 % missed control
ticks while streaming. ``--viewer`` keeps a viser client connected to the view meanwhile (the
headset view open in a browser, so serve also sends its scene updates at the display rate).

    .venv/bin/python benchmarks/ingest.py [--rate 1000] [--duration 10] [--viewer]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import numpy as np
import websockets

# At module level: FastAPI resolves the (string) annotations of the echo route from here.
from fastapi import FastAPI, WebSocket, WebSocketDisconnect

REPO = Path(__file__).resolve().parent.parent
# The checkout's tests/ (not installed) for its viser client; after the installed packages.
sys.path.append(str(REPO))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_echo_server(port: int) -> None:
    """The baseline: a bare FastAPI app whose WebSocket parses each message and acks it."""
    import uvicorn

    app = FastAPI()

    @app.websocket("/ws/echo")
    async def echo(ws: WebSocket) -> None:
        await ws.accept()
        try:
            while True:
                msg = json.loads(await ws.receive_text())
                await ws.send_text(json.dumps({"seq": msg.get("seq"), "ok": True}))
        except WebSocketDisconnect:
            return

    @app.get("/health")
    def health() -> dict[str, bool]:
        return {"ok": True}

    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning")


class StreamResult(NamedTuple):
    sent: int
    acked: int
    errors: int
    duration_s: float
    latencies_s: np.ndarray


def pose_messages(start: dict[str, list[float]] | None, n: int, rate: float) -> list[str]:
    """``n`` JSON pose messages: the hand moving 2 cm back and forth around ``start``."""
    p0 = np.array(start["position_m"]) if start else np.array([0.9, 0.0, 0.4])
    q0 = start["wxyz"] if start else [1.0, 0.0, 0.0, 0.0]
    out = []
    for k in range(n):
        p = p0 + np.array([0.0, 0.02 * math.sin(2 * math.pi * 0.5 * k / rate), 0.0])
        msg = {"seq": k, "t_s": k / rate, "frame": "world", "position_m": p.tolist(), "wxyz": q0}
        out.append(json.dumps(msg))
    return out


class ViewerLoad(NamedTuple):
    messages: int
    bytes: int


async def watch_view(url: str, stop: asyncio.Event) -> ViewerLoad:
    """A viser client (the headset view in a browser, without the drawing): receives every
    scene update ``serve`` sends until ``stop`` is set."""
    from tests.viser_client import viewer

    n = size = 0
    # serve draws for it from its first camera message, as a browser sends when the page opens
    async with viewer(url) as ws:
        while not stop.is_set():
            try:
                message = await asyncio.wait_for(ws.recv(), 0.1)
            except TimeoutError:
                continue
            n += 1
            size += len(message)
    return ViewerLoad(n, size)


async def stream_watched(
    url: str, messages: list[str], rate: float, view_url: str | None
) -> tuple[StreamResult, ViewerLoad | None]:
    """:func:`stream`, with a viser client connected meanwhile when ``view_url`` is given."""
    if view_url is None:
        return await stream(url, messages, rate), None
    stop = asyncio.Event()
    watcher = asyncio.create_task(watch_view(view_url, stop))
    await asyncio.sleep(1.0)  # connected and sent the initial scene before the stream starts
    result = await stream(url, messages, rate)
    stop.set()
    return result, await watcher


async def stream(
    url: str, messages: list[str], rate: float, time_refusals: bool = False
) -> StreamResult:
    """Send ``messages`` at ``rate`` per second (paced on a schedule), timing each ack (the
    refusals' too with ``time_refusals``: a stream that is not the hand source is answered
    409, and how fast matters as much); ``errors`` counts the acks that were not ok."""
    n = len(messages)
    sent_at = np.full(n, np.nan)
    acked_at = np.full(n, np.nan)
    errors = 0
    async with websockets.connect(url, max_queue=None) as ws:

        async def receive() -> None:
            nonlocal errors
            for _ in range(n):
                ack = json.loads(await ws.recv())
                t = time.perf_counter()
                ok = bool(ack.get("ok"))
                if not ok:
                    errors += 1
                if (ok or time_refusals) and ack.get("seq") is not None:
                    acked_at[ack["seq"]] = t

        receiver = asyncio.create_task(receive())
        t0 = time.perf_counter()
        for k, text in enumerate(messages):
            delay = t0 + k / rate - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            sent_at[k] = time.perf_counter()
            await ws.send(text)
        try:
            await asyncio.wait_for(receiver, timeout=30.0)
        except TimeoutError:
            receiver.cancel()
        duration = float(np.nanmax(acked_at) - t0) if np.isfinite(acked_at).any() else math.nan
    ok = np.isfinite(acked_at)
    return StreamResult(n, int(ok.sum()), errors, duration, acked_at[ok] - sent_at[ok])


def wait_http(url: str, process: subprocess.Popen[bytes], timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{process.args!r} exited with {process.returncode}")
        try:
            if httpx.get(url, timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{url} did not answer within {timeout_s} s")


def spawn_serve(port: int, db: Path, *extra: str) -> subprocess.Popen[bytes]:
    """``wand-teleop serve`` of this checkout on ``port`` into ``db`` (plus ``extra``
    arguments), its output discarded: wait for it with :func:`wait_http`, end it with
    :func:`stop`."""
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--db", str(db), *extra],
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.DEVNULL,
    )


def stop(process: subprocess.Popen[bytes]) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="poses per second")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of streaming")
    parser.add_argument(
        "--viewer",
        action="store_true",
        help="keep a viser client connected to serve's view while streaming (the headset view "
        "open in a browser: serve then sends its scene updates too)",
    )
    parser.add_argument(
        "--serve-arg",
        action="append",
        default=[],
        help="an extra argument for serve (repeatable), e.g. --serve-arg=--cpu --serve-arg=any",
    )
    parser.add_argument("--echo-server", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo_server is not None:
        run_echo_server(args.echo_server)
        return 0

    n = int(args.rate * args.duration)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    echo_port, api_port = free_port(), free_port()
    results: dict[str, StreamResult] = {}
    loop: dict[str, float] = {}
    viewer: ViewerLoad | None = None
    with tempfile.TemporaryDirectory() as tmp:
        echo = subprocess.Popen(
            [sys.executable, __file__, "--echo-server", str(echo_port)],
            env=env,
            stdout=subprocess.DEVNULL,
        )
        serve = spawn_serve(api_port, Path(tmp) / "bench.sqlite", *args.serve_arg)
        try:
            wait_http(f"http://127.0.0.1:{echo_port}/health", echo)
            api = f"http://127.0.0.1:{api_port}"
            wait_http(f"{api}/api/state", serve)
            start = httpx.get(f"{api}/api/state").json()["start_hand"]
            messages = pose_messages(start, n, args.rate)
            results["bare FastAPI echo"] = asyncio.run(
                stream(f"ws://127.0.0.1:{echo_port}/ws/echo", messages, args.rate)
            )
            # A running trial, so the servo works on every tick while poses stream in.
            r = httpx.post(f"{api}/api/trial/start", json={"force": True})
            r.raise_for_status()
            time.sleep(0.5)
            before = httpx.get(f"{api}/api/state").json()["loop"]
            # The view is relayed through serve's one port (app.console.relay).
            view_url = f"ws://127.0.0.1:{api_port}/" if args.viewer else None
            results["serve /api/ws/pose"], viewer = asyncio.run(
                stream_watched(
                    f"ws://127.0.0.1:{api_port}/api/ws/pose", messages, args.rate, view_url
                )
            )
            after = httpx.get(f"{api}/api/state").json()
            if after["state"] not in ("target_active", "in_tolerance"):
                print(f"note: the trial is no longer running ({after['state']})")
            ticks = after["loop"]["ticks"] - before["ticks"]
            missed = after["loop"]["missed_ticks"] - before["missed_ticks"]
            loop = {"ticks": ticks, "missed": missed, "fraction": missed / max(1.0, ticks + missed)}
        finally:
            stop(serve)
            stop(echo)
    print_table(results, loop, args.rate, args.duration)
    if viewer is not None:
        print(
            f"viser client connected meanwhile: {viewer.messages} messages, "
            f"{viewer.bytes / 1e6:.1f} MB of scene updates"
        )
    else:
        print("no viser client connected (--viewer: with the headset view open)")
    return 0


def print_table(
    results: dict[str, StreamResult], loop: dict[str, Any], rate: float, duration: float
) -> None:
    base = results["bare FastAPI echo"]
    b50, b99 = (float(np.percentile(base.latencies_s, p)) for p in (50, 99))
    print(f"\nWebSocket pose ingestion, {rate:.0f} poses/s for {duration:.0f} s, loopback\n")
    header = (
        f"{'endpoint':<20} {'sent':>6} {'acked':>6} {'err':>4} {'rate/s':>8} "
        f"{'p50 ms':>7} {'p99 ms':>7} {'p50 x':>6} {'p99 x':>6}"
    )
    print(header)
    print("-" * len(header))
    for name, r in results.items():
        p50, p99 = (float(np.percentile(r.latencies_s, p)) for p in (50, 99))
        sustained = r.acked / r.duration_s if r.duration_s > 0 else math.nan
        print(
            f"{name:<20} {r.sent:>6} {r.acked:>6} {r.errors:>4} {sustained:>8.0f} "
            f"{p50 * 1e3:>7.3f} {p99 * 1e3:>7.3f} {p50 / b50:>6.2f} {p99 / b99:>6.2f}"
        )
    fraction = loop.get("fraction", math.nan)
    print(
        f"\ncontrol loop while streaming: {loop.get('ticks', 0):.0f} ticks, "
        f"{loop.get('missed', 0):.0f} missed deadlines ({fraction * 100:.2f} %)"
    )
    serve = results["serve /api/ws/pose"]
    s50, s99 = (float(np.percentile(serve.latencies_s, p)) for p in (50, 99))
    sustained = serve.acked / serve.duration_s
    goals = [
        (f"sustained >= {0.99 * rate:.0f}/s", sustained >= 0.99 * rate),
        ("p50 <= 1.5x echo", s50 <= 1.5 * b50),
        ("p99 <= 1.5x echo", s99 <= 1.5 * b99),
        ("missed ticks < 1 %", fraction < 0.01),
    ]
    print("goals: " + ", ".join(f"{g}: {'yes' if ok else 'NO'}" for g, ok in goals))


if __name__ == "__main__":
    sys.exit(main())
