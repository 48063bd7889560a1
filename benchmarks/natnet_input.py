"""The NatNet input against the simulated Motive on loopback: frames lost, parse cost, latency.

Table 1 (per rate, ``--seconds`` each): the simulated Motive (``app.inputs.motive_sim``) streams
NatNet 4.1 frames with ``--bodies`` rigid bodies at 240 Hz and 1000 Hz to a ``NatNetSource``
whose frames go, as under ``serve``, through ``HandInput`` (registration to W) into a real
``Session``: frames sent, received and applied, and the time from the datagram's arrival to the
session holding the pose (p50/p99). Goals: no frame lost on loopback; arrival-to-session p99
under 1 ms at 240 Hz.

Table 2: parse cost per frame of the same packets, interleaved: the baseline is the ``natnet``
package's bare ``DataFrame.read_from_buffer``; ours is ``NatNetSource.handle_datagram`` (header
check, that parse, the suffix fix, the rigid body's pose in the tracker frame, the record).
Goal: within 1.5x of the bare parse.

Run: ``.venv/bin/python benchmarks/natnet_input.py [--seconds 3] [--bodies 4]``
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import statistics
import tempfile
import time
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event
from pathlib import Path

import numpy as np
from natnet.data_frame import DataFrame
from natnet.packet_buffer import PacketBuffer
from natnet.version import Version

from app.console.runtime import Runtime, RuntimeConfig
from app.inputs import motive_sim as ms
from app.inputs.natnet import NatNetConfig, NatNetSource, TrackerFrame


def _frames(n: int, bodies: int) -> list[bytes]:
    out = []
    for k in range(n):
        angle = 0.2 * math.sin(k / 50.0)
        xyzw = (0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2))
        samples = [
            ms.RigidBodySample(i + 1, (0.1 * i + 0.001 * (k % 100), 1.0, -0.2), xyzw)
            for i in range(bodies)
        ]
        out.append(
            ms.frame_of_data(k + 1, samples, stamps=(k * 1000, k * 1000 + 300, k * 1000 + 900))
        )
    return out


def _motive_process(
    bodies: int, n: int, rate_hz: float, address: Queue, go: Event, done: Queue
) -> None:
    """The simulated Motive in a process of its own, as Motive is: its pacing loop does not
    compete with the client for the GIL."""
    models = [ms.RigidBodyModel(f"body{i + 1}", i + 1) for i in range(bodies)]
    with ms.MotiveSim(models) as sim:
        address.put(sim.address)
        packets = _frames(n, bodies)
        go.wait(10.0)
        done.put(sim.stream(packets, rate_hz))
        time.sleep(0.3)


def stream(rate_hz: float, seconds: float, bodies: int) -> dict[str, float]:
    n = int(rate_hz * seconds)
    ctx = multiprocessing.get_context("spawn")
    address: Queue = ctx.Queue()
    done: Queue = ctx.Queue()
    go = ctx.Event()
    motive = ctx.Process(target=_motive_process, args=(bodies, n, rate_hz, address, go, done))
    motive.start()
    with tempfile.TemporaryDirectory() as tmp:
        runtime = Runtime(RuntimeConfig(db_path=Path(tmp) / "bench.sqlite", realtime_priority=None))
        latencies: list[float] = []

        def to_session(frame: TrackerFrame) -> None:
            if frame.T_tracker_body is None:
                return
            runtime.hand.submit_stream(
                [("tracker", frame.T_tracker_body, frame.t_arrival_s)], source="natnet"
            )
            latencies.append(runtime.clock() - frame.t_arrival_s)

        host, port = address.get(timeout=30.0)
        cfg = NatNetConfig(
            server=host, command_port=port, local_address="127.0.0.1", rigid_body="body1"
        )
        source = NatNetSource(cfg, to_session, clock=runtime.clock)
        source.start()
        deadline = time.monotonic() + 2.0
        while source.status()["rigid_body_id"] is None and time.monotonic() < deadline:
            time.sleep(0.01)
        go.set()
        late_s = done.get(timeout=seconds + 30.0)
        time.sleep(0.2)
        status = source.status()
        source.close()
        runtime.close()
    motive.join(timeout=5.0)
    lat = np.array(latencies) * 1e3
    return {
        "rate": rate_hz,
        "sent": n,
        "received": status["frames_received"],
        "applied": status["frames_applied"],
        "late_ms": late_s * 1e3,
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else math.nan,
    }


def parse_cost(bodies: int, n: int) -> tuple[float, float]:
    packets = _frames(200, bodies)
    source = NatNetSource(NatNetConfig("127.0.0.1", "1"), lambda f: None)
    source.handle_datagram(ms.server_info(), 0.0)
    version = Version(4, 1)
    bare: list[float] = []
    ours: list[float] = []
    for k in range(n):
        data = packets[k % len(packets)]
        t = time.perf_counter_ns()
        buffer = PacketBuffer(data)
        buffer.pointer = 4
        DataFrame.read_from_buffer(buffer, version)
        t1 = time.perf_counter_ns()
        source.handle_datagram(data, 0.0)
        t2 = time.perf_counter_ns()
        bare.append((t1 - t) / 1e3)
        ours.append((t2 - t1) / 1e3)
    return statistics.median(bare), statistics.median(ours)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="streaming time per rate")
    parser.add_argument("--bodies", type=int, default=4, help="rigid bodies per frame")
    parser.add_argument("--parses", type=int, default=20000, help="frames parsed in table 2")
    args = parser.parse_args()

    print(
        f"Table 1: simulated Motive -> NatNetSource -> HandInput -> Session, loopback UDP, "
        f"{args.bodies} rigid bodies per frame, {args.seconds:g} s per rate"
    )
    print(
        "| rate Hz | sent  | received | applied | lost | sender late, worst ms | "
        "arrival->session p50 ms | p99 ms | goals"
    )
    print(
        "|---------|-------|----------|---------|------|-----------------------|"
        "-------------------------|--------|------"
    )
    for rate in (240.0, 1000.0):
        r = stream(rate, args.seconds, args.bodies)
        lost = r["sent"] - r["received"]
        goals = "no loss " + ("met" if lost == 0 else "NOT met")
        if rate == 240.0:
            goals += "; p99 < 1 ms " + ("met" if r["p99_ms"] < 1.0 else "NOT met")
        print(
            f"| {rate:>7.0f} | {r['sent']:>5} | {r['received']:>8} | {r['applied']:>7} | "
            f"{lost:>4} | {r['late_ms']:>21.2f} | {r['p50_ms']:>23.3f} | {r['p99_ms']:>6.3f} | "
            f"{goals}"
        )
    print()
    bare, ours = parse_cost(args.bodies, args.parses)
    ratio = ours / bare
    print(
        f"Table 2: parse cost per frame ({args.bodies} rigid bodies, {args.parses} frames, "
        "interleaved)"
    )
    print("| step                                      | median us | x base |")
    print("|-------------------------------------------|-----------|--------|")
    print(f"| baseline: natnet DataFrame.read_from_buffer | {bare:>9.1f} |   1.00 |")
    print(f"| NatNetSource.handle_datagram              | {ours:>9.1f} | {ratio:>6.2f} |")
    print(f"goal <= 1.5x: {'met' if ratio <= 1.5 else 'NOT met'}")


if __name__ == "__main__":
    main()
