"""``wand-teleop serve``: the viser view, the FastAPI app and the control loop on one session.

The control loop runs in its own thread (real-time paced, 1 kHz by default), the viewer redraws
from snapshots in another, viser serves its page from its own thread, and uvicorn runs in the
main thread; it turns Ctrl-C and SIGTERM into a graceful exit, after which the viewer, the
loop and the recorder are stopped in that order so the database is left consistent.

All these threads share the GIL, so only one of them runs Python at a time; ``serve`` keeps them
on one CPU (``--cpu``) so that handing the GIL over is a switch on that CPU rather than a wake-up
of a thread on another one (see :func:`pin_to_one_cpu`).
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import ipaddress
import os
import signal
import sys
from pathlib import Path
from types import FrameType

from app.console.runtime import DEFAULT_DB, Runtime, RuntimeConfig

LOOPBACK_NAMES = {"localhost"}
#: Python thread switch interval under serve, s (see the measurement in run()).
SWITCH_INTERVAL_S = 0.0002


def is_loopback(host: str) -> bool:
    """Whether ``host`` only accepts connections from this machine."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def pin_to_one_cpu(cpu: int | None) -> int | None:
    """Restrict this thread, and every thread it starts from now on, to one CPU.

    ``cpu`` None: the last CPU this process may run on. Returns the CPU, or None when there is
    nothing to choose (one CPU allowed, or no ``sched_setaffinity`` on this platform).

    Why: the control thread wakes every millisecond and needs the GIL, which the event loop
    thread often holds while it answers a pose. On separate CPUs each such hand-over puts the
    waiting thread to sleep and wakes it on another CPU later, which is what made the tail of the
    WebSocket acknowledgement (benchmarks/ingest.py; the numbers are in run()). On one CPU it is
    a context switch, and the real-time control thread still preempts everything else there.
    The threads lose no parallelism they had: they run Python one at a time anyway.

    Raises:
        ValueError: ``cpu`` is not one this process may run on.
    """
    if not hasattr(os, "sched_setaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    if cpu is None:
        if len(allowed) < 2:
            return None
        cpu = allowed[-1]
    if cpu not in allowed:
        raise ValueError(f"CPU {cpu} is not available to this process (allowed: {allowed})")
    os.sched_setaffinity(0, {cpu})  # 0: the calling thread; threads started later inherit it
    return cpu


#: ``--cpu any``: do not pin the threads.
ANY_CPU = -1


def _cpu(text: str) -> int:
    if text == "any":
        return ANY_CPU
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"--cpu takes a CPU number or 'any', got {text}")
    return int(text)


def _terminate(signum: int, frame: FrameType | None) -> None:
    # SIGTERM behaves like Ctrl-C: uvicorn shuts down gracefully, re-raises the signal it caught
    # after restoring this handler, and run() then closes the rest.
    raise KeyboardInterrupt


def _positive_length(text: str) -> float:
    value = float(text)
    if not value > 0.0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(
            f"the wand length must be a positive number of metres, got {text}"
        )
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``serve`` flags; every one has a default, so ``wand-teleop serve`` alone works."""
    from robot.model import ROBOT_NAMES

    parser.add_argument("--host", default="127.0.0.1", help="address both servers bind to")
    parser.add_argument("--viser-port", type=int, default=8080, help="port of the 3-D view")
    parser.add_argument("--api-port", type=int, default=8000, help="port of the HTTP API")
    parser.add_argument("--db", type=Path, default=DEFAULT_DB, help="SQLite study database")
    parser.add_argument("--robot", choices=ROBOT_NAMES, default="gen3", help="simulated arm")
    parser.add_argument(
        "--mode",
        choices=("direct", "wand"),
        default="direct",
        help="mapping before the first trial (protocol trials follow the participant's order)",
    )
    parser.add_argument(
        "--wand-length", type=_positive_length, default=0.45, help="wand length, metres"
    )
    parser.add_argument(
        "--participant", default=None, help="participant label (created if new; default: next P<n>)"
    )
    parser.add_argument(
        "--cpu",
        type=_cpu,
        default=None,
        help="CPU that all of serve's threads share (default: the last one available; "
        "'any': let the OS spread them)",
    )


def run(args: argparse.Namespace) -> int:
    """Run until Ctrl-C or SIGTERM; returns the exit status."""
    import uvicorn
    import viser

    from app.console.api import create_app
    from app.console.limits import WS_MAX_MESSAGE_BYTES
    from app.console.viewer import ConsoleViewer

    if not is_loopback(args.host):
        print(
            f"WARNING: binding to {args.host}: the API and the view are reachable from the "
            "network and have no access control yet. Use only on a trusted network.",
            file=sys.stderr,
            flush=True,
        )
    # The control thread must get the GIL back within its 1 ms period when it wakes: a thread
    # that waits for the GIL asks the holder to drop it only after the switch interval, so with
    # 1 ms every collision with the viewer's drawing (or viser's sending) cost a deadline.
    # Measured with benchmarks/ingest.py (p50 / p99 of the WebSocket ack against a bare echo,
    # missed ticks), all threads on one CPU: with a viser client connected (--viewer), 1 ms gave
    # p99 2.6-2.9x and 3.5-4.1 % missed ticks, 0.2 ms p99 1.7-2.0x and 0.01-0.02 % (0.1 ms: no
    # better); without a client, 0.2 ms gave p50 1.06-1.39x, p99 1.17-1.26x, <= 0.02 % missed
    # in 5 runs (1 ms: 1.09-1.59x / 1.17-1.56x). Earlier, over the OS's thread placement: 0.2 ms
    # 1.61x / 2.37x, 1 ms 1.32-1.45x / 1.73-1.87x, 5 ms (Python's default) 1.66x / 2.14x.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # Before any thread starts (the recorder's starts in Runtime()), so that all inherit it. On
    # the 2-CPU benchmark machine the ack p99 went from 1.24-2.44x of the echo over the OS's
    # placement to 1.11-1.46x on one CPU (p50 1.13-1.47x), missed ticks <= 0.07 %, in 7 of 8
    # runs; in one, while other benchmarks ran on the machine, 5.2x and 1.7 % missed ticks
    # (threads that cannot move away share their CPU with whatever lands on it: --cpu any).
    cpu = None if args.cpu == ANY_CPU else pin_to_one_cpu(args.cpu)
    signal.signal(signal.SIGTERM, _terminate)
    runtime = Runtime(
        RuntimeConfig(
            db_path=args.db,
            robot=args.robot,
            mode=args.mode,
            wand_length_m=args.wand_length,
            participant=args.participant,
        )
    )
    server: viser.ViserServer | None = None
    viewer: ConsoleViewer | None = None
    try:
        runtime.start()
        server = viser.ViserServer(host=args.host, port=args.viser_port, verbose=False)
        shown_host = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
        api_url = f"http://{shown_host}:{args.api_port}"
        viewer = ConsoleViewer(server, runtime, questionnaire_url=f"{api_url}/questionnaire")
        viewer.start()
        app = create_app(runtime)
        config = uvicorn.Config(
            app,
            host=args.host,
            port=args.api_port,
            log_level="warning",
            ws_max_size=WS_MAX_MESSAGE_BYTES,  # larger: closed (1009) before it is read
        )
        api_server = uvicorn.Server(config)
        print(f"viser view:  http://{shown_host}:{server.get_port()}", flush=True)
        print(f"API:         {api_url}  (docs at {api_url}/docs)", flush=True)
        print(
            f"participant {runtime.participant_label}, database {args.db}; Ctrl-C to stop",
            flush=True,
        )
        print(runtime.session.reachability.summary(), flush=True)
        if cpu is not None:
            print(f"threads on CPU {cpu} (--cpu any to spread them)", flush=True)
        if not runtime.realtime_scheduling:
            print(
                "note: no real-time priority for the control loop (needs CAP_SYS_NICE); "
                "it may miss deadlines on a busy machine",
                flush=True,
            )
        # Everything built so far (the modules, the model, viser's scene, the app) lives as long
        # as serve: frozen out of the cyclic collector, whose full collections then scan only
        # what came later instead of pausing every thread for the whole heap.
        gc.collect()
        gc.freeze()
        # uvicorn handles Ctrl-C / SIGTERM, then re-raises the signal it caught.
        with contextlib.suppress(KeyboardInterrupt):
            api_server.run()
        return 0 if api_server.started else 1
    except KeyboardInterrupt:  # a signal while starting up
        return 0
    finally:
        if viewer is not None:
            viewer.stop()
        runtime.close()
        if server is not None:
            server.stop()
        print("stopped; database closed", flush=True)
