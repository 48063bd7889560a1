"""``serve`` under load: three pose streams, five views open and a client sending bad input.

One ``wand-teleop serve`` on loopback, two phases of a bounded time each, both during a running
trial:

1. baseline: one clean stream of hand poses at 500 Hz over ``/api/ws/pose``, alone;
2. load: three such streams at once (one hand source at a time: the first to send drives the
   hand, the other two are answered 409, and their answers are timed too), five viser clients
   receiving the scene (five browsers
   with the view open, without drawing), and one client sending bad input: malformed JSON,
   NaN, an unknown frame and a non-unit quaternion over the WebSocket and REST, and the largest
   refused batch (one pose more than ``POST /api/poses`` takes, read from the API's OpenAPI
   schema) once a second.

Each stream, each viewer group and the bad client runs in its own process, so the clients do
not share one interpreter. It prints the control loop's missed ticks in each phase, each
stream's acknowledgement p50/p99 as a ratio of the baseline stream's (same run, same machine),
what the bad client got back, and the samples the session recorded against those stored in
the database (from the file after serve stopped), per trial, with the largest gap between two
stored samples and which stream's poses the stored hand samples came from.

The two phases alternate ``--rounds`` times (default 3) and each percentile pools its rounds: on a
shared machine the latency drifts between two consecutive phases by more than the goal's margin
(a single baseline's p99 measured 0.26 to 0.59 ms on the same code within an hour), so a
baseline taken once, before the load, made the ratio a draw. Each round's own ratio is printed
too, to show that spread. After each load phase, a second baseline phase (the same single clean
stream) measures the machine alone once more: its p99 over the round's first baseline is
printed per round as the spread the machine makes with no load at all, to read the load's
ratio against (on this 2-CPU virtual machine on 2026-12-24: 0.83-1.03x per round, pooled
0.95x, in the run whose load measured 2.43-2.52x).
It is not part of the goal, which keeps the load over the first baselines (``--no-recheck``
skips it).

Goals: under 1 % missed ticks, every stream's p99 within 2x of the single stream's, no sample
lost (stored = recorded, no gap over 1.5 sample periods beyond those of the loop's own stalls).

    .venv/bin/python benchmarks/load.py [--rate 500] [--duration 10] [--viewers 5] [--rounds 3]
        [--no-recheck]
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import json
import math
import multiprocessing
import sqlite3
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import numpy as np
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ingest import (
    StreamResult,
    ViewerLoad,
    free_port,
    spawn_serve,
    stop,
    stream,
    wait_http,
    watch_view,
)

#: Stream k's hand is offset by k times this along x, so a stored sample says which stream it
#: came from (m).
STREAM_OFFSET_M = 0.0005
SAMPLE_RATE_HZ = 100.0


def stream_messages(start: dict[str, list[float]], n: int, rate: float, k: int) -> list[str]:
    """``n`` pose messages of stream ``k``: 2 cm back and forth around the start, offset."""
    p0 = np.array(start["position_m"]) + np.array([k * STREAM_OFFSET_M, 0.0, 0.0])
    out = []
    for i in range(n):
        p = p0 + np.array([0.0, 0.02 * math.sin(2 * math.pi * 0.5 * i / rate), 0.0])
        msg = {
            "seq": i,
            "t_s": i / rate,
            "frame": "world",
            "position_m": p.tolist(),
            "wxyz": start["wxyz"],
        }
        out.append(json.dumps(msg))
    return out


def _sleep_until(wall: float) -> None:
    delay = wall - time.time()
    if delay > 0:
        time.sleep(delay)


def stream_worker(url: str, messages: list[str], rate: float, start_wall: float) -> StreamResult:
    _sleep_until(start_wall)
    return asyncio.run(stream(url, messages, rate, time_refusals=True))


def viewers_worker(url: str, n: int, duration_s: float, start_wall: float) -> list[ViewerLoad]:
    async def run() -> list[ViewerLoad]:
        stop_event = asyncio.Event()
        tasks = [asyncio.create_task(watch_view(url, stop_event)) for _ in range(n)]
        await asyncio.sleep(max(0.0, start_wall - time.time()) + duration_s)
        stop_event.set()
        return list(await asyncio.gather(*tasks))

    return asyncio.run(run())


class BadResult(NamedTuple):
    sent: int
    statuses: dict[str, int]  # "422", "413", "ws 422", ... -> count
    accepted: int  # bad inputs that were acknowledged as ok (should be 0)
    largest_batch: int  # poses in the largest refused batch


def bad_worker(
    api: str,
    ws_url: str,
    start: dict[str, Any],
    batch: int,
    batch_every_s: float,
    duration_s: float,
    start_wall: float,
) -> BadResult:
    p = start["position_m"]
    q = start["wxyz"]
    ws_bad = [
        "{not json",
        json.dumps({"seq": 1, "t_s": 0.0, "frame": "world", "position_m": [p[0], "nan", p[2]]}),
        json.dumps({"seq": 2, "t_s": 0.0, "frame": "moon", "position_m": p, "wxyz": q}),
        json.dumps({"seq": 3, "t_s": 0.0, "frame": "world", "position_m": p, "wxyz": [2, 0, 0, 0]}),
        json.dumps({"seq": 4, "t_s": 0.0, "frame": "world", "position_m": [1e9, 0, 0], "wxyz": q}),
    ]
    rest_bad = {"t_s": 0.0, "frame": "world", "position_m": [p[0], p[1]], "wxyz": q}
    one = {"t_s": 0.0, "frame": "world", "position_m": p, "wxyz": [2.0, 0.0, 0.0, 0.0]}
    big = json.dumps({"poses": [one] * batch})

    async def run() -> BadResult:
        statuses: Counter[str] = Counter()
        sent = accepted = 0
        _sleep_until(start_wall)
        t_end = time.monotonic() + duration_s
        next_big = time.monotonic()
        async with (
            httpx.AsyncClient(base_url=api, timeout=30.0) as client,
            websockets.connect(ws_url, max_queue=None) as ws,
        ):
            i = 0
            while time.monotonic() < t_end:
                await ws.send(ws_bad[i % len(ws_bad)])
                ack = json.loads(await ws.recv())
                sent += 1
                statuses[f"ws {ack.get('status', 'ok')}"] += 1
                accepted += bool(ack.get("ok"))
                if i % 5 == 0:
                    r = await client.post("/api/pose", json=rest_bad)
                    sent += 1
                    statuses[str(r.status_code)] += 1
                    accepted += r.status_code < 400
                if batch_every_s > 0 and time.monotonic() >= next_big:
                    r = await client.post(
                        "/api/poses", content=big, headers={"content-type": "application/json"}
                    )
                    sent += 1
                    statuses[f"batch {r.status_code}"] += 1
                    accepted += r.status_code < 400
                    next_big += batch_every_s
                i += 1
                await asyncio.sleep(0.05)  # 20 bad messages a second
        return BadResult(sent, dict(statuses), accepted, batch)

    return asyncio.run(run())


def largest_refused_batch(api: str) -> int:
    """One pose more than the API's batch limit (its OpenAPI ``maxItems``)."""
    schema = httpx.get(f"{api}/openapi.json", timeout=10).json()
    poses = schema["components"]["schemas"]["PoseBatchIn"]["properties"]["poses"]
    return int(poses.get("maxItems", 10_000)) + 1


def loop_delta(before: dict[str, float], after: dict[str, float]) -> tuple[float, float]:
    ticks = after["ticks"] - before["ticks"]
    missed = after["missed_ticks"] - before["missed_ticks"]
    return ticks, missed


class Round(NamedTuple):
    """One phase's results: its streams (the baseline's one, or the load's), the control
    loop's ticks and missed ticks, and under load the viewers and the bad client."""

    streams: Any  # StreamResult (baseline) or list[StreamResult] (load)
    loop: tuple[float, float]
    viewers: list[ViewerLoad] | None = None
    bad: BadResult | None = None


class TrialSamples(NamedTuple):
    duration_s: float
    stored: int
    max_gap_s: float
    per_stream: dict[int, int]


def stored_samples(db: Path, trial_id: int, start_x: float, streams: int) -> TrialSamples:
    conn = sqlite3.connect(db)
    try:
        t_start, t_end = conn.execute(
            "SELECT t_start, t_end FROM trials WHERE id = ?", (trial_id,)
        ).fetchone()
        rows = conn.execute(
            "SELECT t, hand_px FROM samples WHERE trial_id = ? ORDER BY t", (trial_id,)
        ).fetchall()
    finally:
        conn.close()
    t = np.array([r[0] for r in rows])
    x = np.array([r[1] for r in rows])
    k = np.rint((x - start_x) / STREAM_OFFSET_M).astype(int)
    per_stream = {s: int((k == s).sum()) for s in range(streams)}
    gap = float(np.diff(t).max()) if len(t) > 1 else math.nan
    return TrialSamples(float(t_end - t_start), len(rows), gap, per_stream)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=500.0, help="poses per second per stream")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of each phase")
    parser.add_argument("--streams", type=int, default=3, help="pose streams under load")
    parser.add_argument("--viewers", type=int, default=5, help="viser clients under load")
    parser.add_argument(
        "--batch-every",
        type=float,
        default=1.0,
        help="seconds between two largest refused batches (0: none, to see what they cost)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="baseline and load phases alternate this many times; the percentiles pool them",
    )
    parser.add_argument(
        "--no-recheck",
        dest="recheck",
        action="store_false",
        help="no second baseline phase after each load phase (the machine's own spread)",
    )
    parser.add_argument(
        "--serve-arg", action="append", default=[], help="an extra argument for serve"
    )
    args = parser.parse_args()
    if not 0 < args.duration <= 120:
        parser.error("--duration must be in (0, 120] s: the benchmark is bounded")
    if not 1 <= args.rounds <= 10:
        parser.error("--rounds must be in 1..10: the benchmark is bounded")

    n = int(args.rate * args.duration)
    api_port = free_port()
    api = f"http://127.0.0.1:{api_port}"
    ws_url = f"ws://127.0.0.1:{api_port}/api/ws/pose"
    view_url = f"ws://127.0.0.1:{api_port}/"  # viser's socket, relayed on the console's port
    context = multiprocessing.get_context("spawn")
    baselines: list[Round] = []
    loads: list[Round] = []
    rechecks: list[Round] = []
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "load.sqlite"
        serve = spawn_serve(api_port, db, *args.serve_arg)
        try:
            wait_http(f"{api}/api/state", serve)
            start = httpx.get(f"{api}/api/state").json()["start_hand"]
            batch = largest_refused_batch(api)
            workers = args.streams + 2
            with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:

                def submit_baseline(w: float) -> list[concurrent.futures.Future[Any]]:
                    messages = stream_messages(start, n, args.rate, 0)
                    return [pool.submit(stream_worker, ws_url, messages, args.rate, w)]

                def baseline_round() -> Round:
                    loop, base = run_phase(api, submit_baseline)
                    return Round(base[0].result(), loop_delta(*loop))

                def submit_load(w: float) -> list[concurrent.futures.Future[Any]]:
                    futures: list[concurrent.futures.Future[Any]] = [
                        pool.submit(
                            stream_worker,
                            ws_url,
                            stream_messages(start, n, args.rate, k),
                            args.rate,
                            w,
                        )
                        for k in range(args.streams)
                    ]
                    futures.append(
                        pool.submit(
                            viewers_worker, view_url, args.viewers, args.duration + 1, w - 1
                        )
                    )
                    futures.append(
                        pool.submit(
                            bad_worker,
                            api,
                            ws_url,
                            start,
                            batch,
                            args.batch_every,
                            args.duration,
                            w,
                        )
                    )
                    return futures

                # Baseline and load alternate, so that both sample the machine as it is
                # during the whole run (a shared machine's latency drifts by more than the
                # goal's margin between two consecutive 10 s phases).
                for k in range(args.rounds):
                    then = ", then baseline again" if args.recheck else ""
                    print(f"round {k + 1} of {args.rounds}: baseline, then load{then}", flush=True)
                    baselines.append(baseline_round())
                    loop, futures = run_phase(api, submit_load)
                    results = [f.result() for f in futures]
                    loads.append(
                        Round(
                            results[: args.streams],
                            loop_delta(*loop),
                            results[args.streams],
                            results[args.streams + 1],
                        )
                    )
                    if args.recheck:
                        rechecks.append(baseline_round())
            storage = httpx.get(f"{api}/api/state").json()["storage"]
        finally:
            stop(serve)
        conn = sqlite3.connect(db)
        trial_ids = [r[0] for r in conn.execute("SELECT id FROM trials ORDER BY id")]
        conn.close()
        # The trials alternate as the phases did: baseline, load, baseline, ...
        trials = [
            stored_samples(db, trial_id, start["position_m"][0], args.streams)
            for trial_id in trial_ids
        ]
    # The trials follow the phases: baseline, load (, baseline again), baseline, ...
    per_round = 3 if args.recheck else 2
    samples = {"baseline": trials[0::per_round], "load": trials[1::per_round]}
    if args.recheck:
        samples["baseline 2"] = trials[2::per_round]
    print_report(args, baselines, loads, samples, storage, rechecks)
    return 0


def run_phase(api: str, submit: Any) -> tuple[list[dict[str, float]], Any]:
    """Start a trial, run the clients ``submit(start_wall)`` returns, stop the trial; the loop
    counters before and after the streaming, and the futures."""
    r = httpx.post(f"{api}/api/trial/start", json={"force": True}, timeout=10)
    r.raise_for_status()
    deadline = time.monotonic() + 30
    while not httpx.get(f"{api}/api/state").json()["trial_running"]:
        if time.monotonic() > deadline:
            raise RuntimeError("the trial did not start")
        time.sleep(0.05)
    # Whoever sends next drives the hand (one source at a time): under load the first of the
    # streams, the others are refused (409), as a second tracker would be.
    httpx.put(f"{api}/api/hand-source", json={"source": None}, timeout=10).raise_for_status()
    start_wall = time.time() + 3.0  # the workers are spawned and connected by then
    futures = submit(start_wall)
    _sleep_until(start_wall)
    before = httpx.get(f"{api}/api/state").json()["loop"]
    concurrent.futures.wait(futures)
    after = httpx.get(f"{api}/api/state").json()["loop"]
    httpx.post(f"{api}/api/trial/stop", timeout=10)
    return [before, after], futures


def _p(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else math.nan


def _pooled(results: list[StreamResult]) -> StreamResult:
    """The streams of several phases as one: counts summed, latencies pooled."""
    return StreamResult(
        sum(r.sent for r in results),
        sum(r.acked for r in results),
        sum(r.errors for r in results),
        sum(r.duration_s for r in results),
        np.concatenate([r.latencies_s for r in results]),
    )


def print_report(
    args: argparse.Namespace,
    baselines: list[Round],
    loads: list[Round],
    samples: dict[str, list[TrialSamples]],
    storage: dict[str, Any],
    rechecks: list[Round] | None = None,
) -> None:
    base = _pooled([r.streams for r in baselines])
    streams = [_pooled([r.streams[k] for r in loads]) for k in range(args.streams)]
    b50, b99 = _p(base.latencies_s, 50), _p(base.latencies_s, 99)
    print(
        f"\nserve under load, loopback: {args.streams} streams x {args.rate:.0f} poses/s, "
        f"{args.viewers} viewers, 1 bad-input client; {args.rounds} rounds of a "
        f"{args.duration:g} s baseline phase and a {args.duration:g} s load phase, pooled\n"
    )
    header = (
        f"{'stream':<22} {'sent':>6} {'acked':>6} {'refused':>7} "
        f"{'p50 ms':>7} {'p99 ms':>7} {'p50 x':>6} {'p99 x':>6}"
    )
    print(header)
    print("-" * len(header))
    rows = [("baseline (alone)", base)] + [(f"load stream {k}", s) for k, s in enumerate(streams)]
    worst_p99 = 0.0
    for name, r in rows:
        p50, p99 = _p(r.latencies_s, 50), _p(r.latencies_s, 99)
        if name.startswith("load"):
            # A stream with no answer timed at all fails the goal (NaN would compare false).
            worst_p99 = max(worst_p99, p99 / b99 if math.isfinite(p99) else math.inf)
        print(
            f"{name:<22} {r.sent:>6} {r.acked:>6} {r.errors:>7} "
            f"{p50 * 1e3:>7.3f} {p99 * 1e3:>7.3f} {p50 / b50:>6.2f} {p99 / b99:>6.2f}"
        )
    # How much the ratio moves from one round to the next: the machine's noise, in the
    # same units as the goal.
    per_round = []
    for base_round, load_round in zip(baselines, loads, strict=True):
        rb99 = _p(base_round.streams.latencies_s, 99)
        per_round.append(
            max(_p(s.latencies_s, 99) for s in load_round.streams) / rb99 if rb99 else math.inf
        )
    print(
        "worst p99 x per round (that round's load over its baseline): "
        + ", ".join(f"{x:.2f}" for x in per_round)
    )
    if rechecks:
        # The same single stream again after the load: what the machine alone does to the
        # ratio (not part of the goal).
        spread = [
            _p(again.streams.latencies_s, 99) / _p(first.streams.latencies_s, 99)
            for first, again in zip(baselines, rechecks, strict=True)
        ]
        pooled = _p(_pooled([r.streams for r in rechecks]).latencies_s, 99) / b99
        print(
            "the machine alone: a second baseline after each load, p99 x over the round's "
            f"first: {', '.join(f'{x:.2f}' for x in spread)} (pooled {pooled:.2f}; not a goal)"
        )
    print()
    fractions = {}
    phase_groups = [("baseline", baselines), ("load", loads)]
    if rechecks:
        phase_groups.append(("baseline 2", rechecks))
    for name, phases in phase_groups:
        ticks = sum(r.loop[0] for r in phases)
        missed = sum(r.loop[1] for r in phases)
        fractions[name] = missed / max(1.0, ticks + missed)
        print(
            f"control loop, {name:<10}: {ticks:.0f} ticks, {missed:.0f} missed "
            f"({fractions[name] * 100:.2f} %)"
        )
    viewers = [v for r in loads for v in (r.viewers or [])]
    received = sum(v.messages for v in viewers)
    mb = sum(v.bytes for v in viewers) / 1e6
    print(
        f"viewers: {args.viewers} clients in each load phase received {received} messages, "
        f"{mb:.1f} MB"
    )
    bads = [r.bad for r in loads if r.bad is not None]
    statuses: Counter[str] = Counter()
    for b in bads:
        statuses.update(b.statuses)
    sent_bad = sum(b.sent for b in bads)
    accepted_bad = sum(b.accepted for b in bads)
    every = f"every {args.batch_every:g} s" if args.batch_every > 0 else "never sent"
    largest = bads[0].largest_batch if bads else 0
    print(
        f"bad input: {sent_bad} sent, {accepted_bad} accepted (should be 0); largest refused "
        f"batch {largest} poses ({every}); answers {dict(sorted(statuses.items()))}"
    )
    print()
    header = (
        f"{'trials':<10} {'s':>6} {'expected':>9} {'stored':>7} {'max gap ms':>10}  "
        "stored hand samples per stream"
    )
    print(header)
    print("-" * len(header))
    stored_total = 0
    for name, trials in samples.items():
        duration = sum(t.duration_s for t in trials)
        stored = sum(t.stored for t in trials)
        stored_total += stored
        gap = max(t.max_gap_s for t in trials)
        per = ", ".join(f"{k}: {sum(t.per_stream[k] for t in trials)}" for k in range(args.streams))
        print(
            f"{name:<10} {duration:>6.2f} {duration * SAMPLE_RATE_HZ:>9.0f} {stored:>7} "
            f"{gap * 1e3:>10.1f}  {per}"
        )
    recorded, dropped = storage["recorded_rows"], storage["dropped_rows"]
    print(
        f"samples recorded by the session {recorded}, stored {stored_total}, dropped {dropped}, "
        f"held at the end {storage['held_rows']}"
    )
    goals = [
        ("missed ticks < 1 %", fractions["load"] < 0.01),
        ("p99 <= 2x single stream", worst_p99 <= 2.0),
        ("no sample lost", stored_total == recorded and dropped == 0),
        ("no bad input accepted", accepted_bad == 0),
    ]
    print("goals: " + ", ".join(f"{g}: {'yes' if ok else 'NO'}" for g, ok in goals))


if __name__ == "__main__":
    sys.exit(main())
