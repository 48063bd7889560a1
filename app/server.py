"""``wand-teleop serve``: the viser view, the FastAPI app and the control loop on one session.

The control loop runs in its own thread (real-time paced, 1 kHz by default), the viewer redraws
from snapshots in another, viser serves its page from its own thread, and uvicorn runs in the
main thread; it turns Ctrl-C and SIGTERM into a graceful exit, after which the viewer, the
loop and the recorder are stopped in that order so the database is left consistent.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import signal
import sys
from pathlib import Path
from types import FrameType

from app.runtime import DEFAULT_DB, Runtime, RuntimeConfig

LOOPBACK_NAMES = {"localhost"}
#: Python thread switch interval under serve, s (see the measurement in run()).
SWITCH_INTERVAL_S = 0.001


def is_loopback(host: str) -> bool:
    """Whether ``host`` only accepts connections from this machine."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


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


def run(args: argparse.Namespace) -> int:
    """Run until Ctrl-C or SIGTERM; returns the exit status."""
    import uvicorn
    import viser

    from app.api import create_app
    from app.viewer import ConsoleViewer

    if not is_loopback(args.host):
        print(
            f"WARNING: binding to {args.host}: the API and the view are reachable from the "
            "network and have no access control yet. Use only on a trusted network.",
            file=sys.stderr,
            flush=True,
        )
    # The control thread must get the GIL back within its 1 ms period when it wakes, and the
    # pose stream must not be preempted too often. Measured with benchmarks/ingest.py (p50 / p99
    # of the WebSocket ack against a bare echo, missed ticks): 0.2 ms gave 1.61x / 2.37x,
    # 1 ms 1.32-1.45x / 1.73-1.87x with 0.01-0.06 % missed ticks, 5 ms (Python's default)
    # 1.66x / 2.14x.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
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
        )
        api_server = uvicorn.Server(config)
        print(f"viser view:  http://{shown_host}:{server.get_port()}", flush=True)
        print(f"API:         {api_url}  (docs at {api_url}/docs)", flush=True)
        print(
            f"participant {runtime.participant_label}, database {args.db}; Ctrl-C to stop",
            flush=True,
        )
        print(runtime.session.reachability.summary(), flush=True)
        if not runtime.realtime_scheduling:
            print(
                "note: no real-time priority for the control loop (needs CAP_SYS_NICE); "
                "it may miss deadlines on a busy machine",
                flush=True,
            )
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
