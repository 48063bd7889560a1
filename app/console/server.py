"""``wand-teleop serve``: the viser view, the FastAPI app and the control loop on one session.

One port, one origin: uvicorn serves the API, the questionnaire page and viser's client page,
and relays the view's WebSocket to viser, which listens only on a private Unix socket
(:mod:`app.console.relay`); :mod:`app.console.security` checks every request and handshake.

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
import errno
import gc
import math
import os
import signal
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from app.console import arms
from app.console.runtime import DEFAULT_DB, Runtime, RuntimeConfig
from app.console.security import (
    TOKEN_ENV,
    Access,
    host_names,
    is_loopback,
    new_token,
    role_token,
)
from app.data.text import check_label
from app.errors import InputError, InvalidLabel, say_failure
from app.experiment.mapping import MappingParams, Mode
from app.inputs import natnet, replay

if TYPE_CHECKING:
    from app.experiment.design import Design

#: Python thread switch interval under serve, s (see the measurement in run()).
SWITCH_INTERVAL_S = 0.0002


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


def raise_priority(nice: int) -> int | None:
    """Give this thread, and every thread it starts from now on, the CPU priority ``nice``
    (Linux's nice value, -20..19; lower runs first). Returns the nice value now in force, or
    None when the system refuses a higher priority (it needs CAP_SYS_NICE) or has none.

    Why: serve's threads share one CPU (:func:`pin_to_one_cpu`) with whatever else the OS
    places there: on the lab's PC the browser drawing the view, a tracker's software, or (in
    benchmarks/load.py) the streaming clients. At the default nice they take turns with those
    programs, so a pose arriving while another program runs on serve's CPU waits for its time
    slice, which is what made the tail of three streams' acknowledgements (the numbers are in
    _run()). The control thread asks for SCHED_FIFO on its own; this covers the event loop
    that answers the poses, the viewer and the recorder, which stay under the normal scheduler
    (so a flood of requests cannot starve the rest of the machine).
    """
    if not hasattr(os, "setpriority"):
        return None
    try:
        # 0: the calling thread (Linux's nice is per thread); threads started later inherit it.
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError:
        return None
    return os.getpriority(os.PRIO_PROCESS, 0)


#: The view's threads' nice value: the default one (``--nice`` raises the rest of serve's above
#: it). See :func:`lower_priority`.
VIEW_NICE = 0


#: The view's threads' name as the OS shows it (``top -H``, ``ps -L``; at most 15 bytes).
VIEW_THREAD_NAME = "wand-view"


def _name_os_thread(native_id: int, name: str) -> None:
    """Name a thread of this process for the OS's tools (Linux; elsewhere nothing)."""
    with contextlib.suppress(OSError):
        Path(f"/proc/self/task/{native_id}/comm").write_text(name[:15])


def lower_priority(threads: list[threading.Thread], nice: int) -> int | None:
    """Give ``threads`` (started; one by one, Linux's nice is per thread) the nice value
    ``nice`` where theirs is lower (a higher priority), never a higher priority than they have.
    Returns the lowest priority (highest nice) among them now, or None where the platform has no
    nice or no thread is alive.

    Why: the view's threads (the drawing thread, viser's event loops that serialise each frame
    for every client) work in bursts at the display rate, on the one CPU serve's threads share
    (:func:`pin_to_one_cpu`). At the priority of the event loop that answers poses, a pose that
    arrived during a burst waited for the scheduler to let the loop run; at the default
    priority the loop preempts them, and they still take turns with other programs as any
    program does. Lowering a priority needs no privilege. Measured with benchmarks/load.py
    (3 streams, 5 viewers, bad input; 3 interleaved rounds, pooled; the worst stream's p99 over
    the single stream's), after the console's fast lane was dropped, serve at nice -10: with
    the view at -10 too, 2.14-2.35x in two runs; at 0 (this), 1.57-2.52x in eleven runs, seven
    of them under 2x; at 5, 1.61-1.79x in two; at 10, 2.32-2.56x (the drawing thread, starved while
    it holds the interpreter's lock, made the others wait for it).
    """
    if not hasattr(os, "setpriority"):
        return None
    result: int | None = None
    for thread in threads:
        if thread.native_id is None or not thread.is_alive():
            continue
        # PRIO_PROCESS with a thread's id: that thread alone.
        now = os.getpriority(os.PRIO_PROCESS, thread.native_id)
        if now < nice:
            os.setpriority(os.PRIO_PROCESS, thread.native_id, nice)
        after = max(now, nice)
        result = after if result is None else max(result, after)
    return result


#: ``--cpu any``: do not pin the threads.
ANY_CPU = -1


def _cpu(text: str) -> int:
    if text == "any":
        return ANY_CPU
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"--cpu takes a CPU number or 'any', got {text}")
    return int(text)


#: serve's nice value by default (see :func:`raise_priority`).
DEFAULT_NICE = -10


def _nice(text: str) -> int | None:
    if text == "none":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--nice takes -20..19 or 'none', got {text}") from None
    if not -20 <= value <= 19:
        raise argparse.ArgumentTypeError(f"--nice takes -20..19 or 'none', got {text}")
    return value


def _port(text: str) -> int:
    """--port: a TCP port, 1..65535 (a larger number was bound modulo 65536, under other URLs
    than the ones printed)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--port takes a number 1..65535, got {text}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"--port takes a number 1..65535, got {text}")
    return value


class StartupError(Exception):
    """serve cannot start; the message is the one line it prints before exiting with 2."""


#: serve's exit status when it cannot start (a port in use, the database read-only or served
#: by another process).
EXIT_CANNOT_START = 2


def _bind(host: str, port: int, flag: str) -> socket.socket:
    """A listening TCP socket on ``host:port``; StartupError naming the port if it is taken.

    SO_REUSEADDR as uvicorn and asyncio set it: a port left in TIME_WAIT is free, one that
    another program listens on is not.
    """
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as exc:
        raise StartupError(f"cannot resolve --host {host}: {exc}") from None
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(2048)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise StartupError(
                f"port {port} ({flag}) on {host} is already in use by another program; "
                f"stop it or choose another port with {flag}"
            ) from None
        raise StartupError(f"cannot listen on {host}:{port} ({flag}): {exc.strerror}") from None
    return sock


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


def _positive_mm(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(
            f"the threshold must be a positive number of mm, got {text}"
        )
    return value


def _label(text: str) -> str:
    try:
        return check_label(text)
    except InvalidLabel as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def access_for(args: argparse.Namespace) -> Access:
    """Host names and tokens for ``args``: tokens whenever serve binds beyond loopback or
    ``--token``/``--token-file`` asks for them (the console token from ``--token-file``, the
    environment's ``WAND_TELEOP_TOKEN`` or a fresh one; the tablet's, the pointer's and the
    participant page's derived from a given one, so that their links survive a restart, else
    fresh)."""
    given = os.environ.get(TOKEN_ENV) or None
    if args.token_file is not None:
        try:
            given = args.token_file.read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise StartupError(f"cannot read the token file {args.token_file}: {exc}") from None
        if not given:
            raise StartupError(f"the token file {args.token_file} is empty")
    required = args.token or args.token_file is not None or not is_loopback(args.host)
    console = (given or new_token()) if required else None

    def for_role(role: str) -> str | None:
        # A console token that outlives a restart gives the other links one too (role_token).
        if not required:
            return None
        return role_token(given, role) if given else new_token()

    tablet, pointer, participant = (for_role(r) for r in ("tablet", "pointer", "participant"))
    scheme = "https" if getattr(args, "tls", False) else "http"
    hosts = host_names(args.host, args.server_name)
    return Access(
        hosts,
        args.port,
        console,
        tablet,
        pointer_token=pointer,
        scheme=scheme,
        participant_token=participant,
    )


def tablet_host(bind: str, server_names: list[str] | tuple[str, ...] = ()) -> str:
    """The host name the tablet's link uses: another device must reach it. A name given with
    ``--server-name`` (the lab PC's DNS name) first; else the bound address, or on a wildcard
    bind this machine's name; a loopback bind stays loopback (no tablet can reach it, and the
    console's panel says so)."""
    if server_names and not is_loopback(bind):
        return server_names[0]
    if bind in ("0.0.0.0", "::", ""):
        return socket.gethostname()
    return bind


def console_app(
    runtime: Runtime, access: Access, view_socket: Path, participant_socket: Path | None = None
) -> Any:
    """The one ASGI application serve runs: the API, the questionnaire page, viser's page and
    relayed WebSocket (to ``view_socket``), the participant's page at ``/participant``
    (relayed one way to ``participant_socket``), all behind the security middleware."""
    from app.console.api import create_app
    from app.console.participant_view import PARTICIPANT_HEAD, PARTICIPANT_PATH
    from app.console.relay import ViserRelay
    from app.console.security import SecurityMiddleware

    app = create_app(runtime)
    ViserRelay(view_socket).install(app)
    if participant_socket is not None:
        ViserRelay(
            participant_socket, PARTICIPANT_PATH, head_extra=PARTICIPANT_HEAD, read_only=True
        ).install(app)
    return SecurityMiddleware(app, access)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``serve`` flags; every one has a default, so ``wand-teleop serve`` alone works."""
    from robot.model import ROBOT_NAMES

    parser.add_argument("--host", default="127.0.0.1", help="address the console binds to")
    parser.add_argument(
        "--port",
        "--api-port",
        dest="port",
        type=_port,
        default=8000,
        help="port of the console: the view, the API and the questionnaire page",
    )
    parser.add_argument(
        "--token",
        action="store_true",
        help="require the access token on loopback too (always required on other addresses)",
    )
    parser.add_argument(
        "--token-file",
        type=Path,
        default=None,
        help=f"read the console's access token from this file (implies --token; default: "
        f"${TOKEN_ENV}, else a new one per run)",
    )
    parser.add_argument(
        "--server-name",
        action="append",
        default=[],
        help="another name the console is reached by, e.g. lab-pc.local (repeatable)",
    )
    parser.add_argument(
        "--tls",
        action="store_true",
        help="serve HTTPS with a self-signed certificate made at start (a phone's or "
        "headset's browser gives the pointer page the device's orientation only on a secure "
        "origin)",
    )
    parser.add_argument("--db", type=Path, default=DEFAULT_DB, help="SQLite study database")
    parser.add_argument("--robot", choices=ROBOT_NAMES, default="gen3", help="simulated arm")
    parser.add_argument(
        "--mode",
        choices=[m.value for m in Mode],
        default="direct",
        help="mapping before the first trial (protocol trials follow the participant's order; "
        "scaled and velocity are for practice and free runs)",
    )
    hybrid = parser.add_argument_group(
        "hybrid mappings", "parameters of the modes beyond the paper (defaults in brackets)"
    )
    defaults = MappingParams()
    for name, unit in _MAPPING_FLAGS.items():
        hybrid.add_argument(
            f"--{name.replace('_', '-')}",
            type=float,
            default=getattr(defaults, name),
            metavar=unit,
            help=f"[{getattr(defaults, name)}]",
        )
    parser.add_argument(
        "--wand-length",
        type=_positive_length,
        default=None,
        help="wand length, metres (default: the design's, 0.45 in the paper's)",
    )
    parser.add_argument(
        "--design",
        type=Path,
        default=None,
        help="study design file (TOML; default: the paper's, app/experiment/designs/paper.toml)",
    )
    parser.add_argument(
        "--participant",
        type=_label,
        default=None,
        help="participant label (created if new; default: next P<n>)",
    )
    parser.add_argument(
        "--input",
        choices=("api", "natnet", "replay"),
        default="api",
        help="the hand's source: the API's stream and the view's gizmo (default), OptiTrack "
        "Motive over NatNet, or the replay of a recorded session",
    )
    parser.add_argument(
        "--registration-threshold-mm",
        type=_positive_mm,
        default=5.0,
        help="a registration whose worst residual is larger is flagged, and trials are refused "
        "until it is redone or accepted anyway (mm; default 5)",
    )
    natnet.add_arguments(parser)
    replay.add_arguments(parser)
    arms.add_arguments(parser)
    parser.add_argument(
        "--nice",
        type=_nice,
        default=DEFAULT_NICE,
        help=f"CPU priority of serve's threads other than the control loop (Linux nice value, "
        f"default {DEFAULT_NICE}; needs CAP_SYS_NICE, else the default priority stays; 'none': "
        "never ask)",
    )
    parser.add_argument(
        "--cpu",
        type=_cpu,
        default=None,
        help="CPU that all of serve's threads share (default: the last one available; "
        "'any': let the OS spread them)",
    )


def _read_input_options(args: argparse.Namespace) -> None:
    """``--input natnet``'s options (``args.natnet_config``), or ``--input replay``'s and the
    replayed track (``args.replay_config``, ``args.replay_track``), read before the database is
    opened: a wrong option is one line and exit 2, and no default database is created for it.

    Raises:
        InputError: what is wrong with them.
    """
    if args.input == "natnet":
        args.natnet_config = natnet.config_from_args(args)
    elif args.input == "replay":
        args.replay_config = replay.config_from_args(args)
        args.replay_track = replay.load_track(args.replay_config)


def _study_design(args: argparse.Namespace) -> Design:
    """``--design``'s study design; without it the replayed session's under ``--input replay``
    (read with its track by :func:`_read_input_options`), else the paper's.

    Raises:
        DesignError: a design file (or the replayed session's stored design) that is invalid.
    """
    from app.experiment.design import load_design, parse_design

    path = getattr(args, "design", None)
    track = getattr(args, "replay_track", None)
    if path is None and track is not None and track.design_text is not None:
        return parse_design(
            track.design_text, f"{args.replay}: session {track.session_id}'s design"
        )
    return load_design(path)


def run(args: argparse.Namespace) -> int:
    """Run until Ctrl-C or SIGTERM; returns the exit status (2: could not start, one line on
    stderr saying why)."""
    from app.errors import StorageError
    from app.experiment.design import DesignError
    from robot.errors import BackendUnavailable, InvalidServoConfig

    try:
        _read_input_options(args)  # before anything starts, the database included
        args.study_design = _study_design(args)
        return _run(args)
    except (
        InputError,
        StartupError,
        StorageError,
        BackendUnavailable,
        InvalidServoConfig,
        DesignError,
    ) as exc:
        print(f"wand-teleop serve: {exc}".replace("\n", " "), file=sys.stderr, flush=True)
        return EXIT_CANNOT_START


def _run(args: argparse.Namespace) -> int:
    import uvicorn

    from app.console.limits import WS_MAX_MESSAGE_BYTES
    from app.console.participant_view import PARTICIPANT_PATH, ParticipantView
    from app.console.registration_panel import RegistrationPanel
    from app.console.relay import PrivateViser
    from app.console.tls import TlsFiles, self_signed
    from app.console.viewer import ConsoleViewer

    access = access_for(args)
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
    # The same moment, for the same reason: the threads started later inherit the priority.
    # Measured with benchmarks/load.py (3 streams, 5 viewers, bad input; 8 s phases) while
    # other engineers' test suites kept the 2-CPU machine at load average 13-32: at the default
    # priority 13-16 % missed ticks with one stream and 39-65 % under load (p99 17-114x the
    # single stream's), and two of four runs could not read /api/state within 5 s; at nice -10
    # 1.8-3.5 % and 8-11 % (p99 3.0-17x), every run completed.
    nice = None if args.nice is None else raise_priority(args.nice)
    # The console's port before anything else: the socket is the one uvicorn serves on (no
    # race), and a port in use is one line, not a traceback (viser itself has no TCP port).
    api_socket = _bind(args.host, args.port, "--port")
    signal.signal(signal.SIGTERM, _terminate)
    try:
        runtime = _runtime(args)
    except BaseException:
        api_socket.close()
        raise
    view: PrivateViser | None = None
    participant_view: PrivateViser | None = None
    viewer: ConsoleViewer | None = None
    tracker: natnet.NatNetHand | replay.ReplayHand | None = None
    tls: TlsFiles | None = None
    try:
        if args.input == "natnet":
            tracker = natnet.NatNetHand(
                args.natnet_config,
                runtime.hand,
                runtime.clock,
                log=lambda frame: runtime.log_tracker_frame("natnet", frame),
                on_error=lambda exc: runtime.input_fault("natnet", exc),
            )
            tracker.start()  # its socket: InputError, one line and exit 2 (run)
            runtime.add_input_status("natnet", tracker.status)
        elif args.input == "replay":
            tracker = replay.ReplayHand(
                args.replay_track,
                runtime.hand,
                args.replay_config.speed,
                on_error=lambda exc: runtime.input_fault("replay", exc),
            )
            runtime.add_input_status("replay", tracker.status)
        view = PrivateViser()
        # The participant's page: a viser server of its own (the scene, no GUI to click).
        participant_view = PrivateViser()
        here = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
        # The tablet is another device: an address it can reach (see tablet_host).
        there = tablet_host(args.host, args.server_name)
        console_url = access.link(here, "/")
        tablet_url = access.link(there, "/questionnaire", tablet=True)
        pointer_url = access.link(there, "/pointer", pointer=True)
        participant_url = access.link(there, PARTICIPANT_PATH, participant=True)
        if args.tls:
            tls = self_signed(access.hosts)
        viewer = ConsoleViewer(
            view.server,
            runtime,
            questionnaire_url=tablet_url,
            participant=ParticipantView(participant_view.server, runtime.robot, runtime.layout),
            participant_url=participant_url,
        )
        viewer.start()
        view_threads = [*view.threads, *participant_view.threads]
        if viewer.thread is not None:
            view_threads.append(viewer.thread)
        for thread in view_threads:
            if thread.native_id is not None:  # so that top -H tells them apart
                _name_os_thread(thread.native_id, VIEW_THREAD_NAME)
        view_nice = lower_priority(view_threads, VIEW_NICE)
        # Refreshed by its commands (its own refresh thread is not started: see the module).
        # Its folder's buttons refresh it (viser keeps the callbacks, and with them the panel).
        RegistrationPanel(view.server, runtime.registration)
        config = uvicorn.Config(
            console_app(runtime, access, view.socket_path, participant_view.socket_path),
            host=args.host,
            port=args.port,
            log_level="warning",
            server_header=False,
            proxy_headers=False,
            # viser's scene updates are sent as they are, as viser itself does (compressing
            # them costs the interpreter the control loop shares).
            ws_per_message_deflate=False,
            ws_max_size=WS_MAX_MESSAGE_BYTES,  # larger: closed (1009) before it is read
            ssl_certfile=None if tls is None else str(tls.cert_path),
            ssl_keyfile=None if tls is None else str(tls.key_path),
        )
        api_server = uvicorn.Server(config)
        print(f"console:     {console_url}", flush=True)
        print(f"tablet:      {tablet_url}  (the questionnaire only)", flush=True)
        print(f"pointer:     {pointer_url}  (a phone or headset as the hand)", flush=True)
        print(f"participant: {participant_url}  (the scene only, drives nothing)", flush=True)
        if tls is not None:
            print(f"TLS certificate (self-signed) SHA-256 {tls.fingerprint_sha256}", flush=True)
        api_url = f"{access.scheme}://{here}:{args.port}"
        print(f"API:         {api_url}/api  (docs at {api_url}/docs)", flush=True)
        if access.tokens_required:
            print(
                "access token required: the console link carries it; programs send "
                "'Authorization: Bearer <token>' (the token is the link's token= value)",
                flush=True,
            )
        print(
            f"participant {runtime.participant_label}, database {args.db}"
            f"{' (a new file)' if runtime.new_database else ''}; Ctrl-C to stop",
            flush=True,
        )
        interrupted = runtime.recorder.interrupted
        if interrupted.trials or interrupted.sessions:
            print(
                f"closed as interrupted (left open by a serve that was killed): "
                f"{len(interrupted.trials)} trial(s), {len(interrupted.sessions)} session(s)",
                flush=True,
            )
        print(runtime.session.reachability.summary(), flush=True)
        for line in runtime.registration.startup_lines():
            print(line, flush=True)
        if cpu is not None:
            print(f"threads on CPU {cpu} (--cpu any to spread them)", flush=True)
        if nice is not None and view_nice is not None and view_nice > nice:
            print(
                f"priorities: control loop and API at nice {nice}, the view's threads at "
                f"{view_nice}",
                flush=True,
            )
        if args.nice is not None and nice is None:
            print(
                f"note: serve keeps the default CPU priority (--nice {args.nice} needs "
                "CAP_SYS_NICE); other programs on its CPU may delay its answers",
                flush=True,
            )
        # Everything built so far (the modules, the model, viser's scene, the app) lives as long
        # as serve: frozen out of the cyclic collector, whose full collections then scan only
        # what came later instead of pausing every thread for the whole heap.
        gc.collect()
        gc.freeze()
        # The control loop last, once the start-up's computing (the view's scene, the collection
        # above) is done: while it ran the loop's ticks were late and a real arm's backend went
        # without its joint states for over 0.2 s (the ROS backend's fault). Nothing can
        # command before: the API answers from the next line on.
        runtime.start()
        if isinstance(tracker, replay.ReplayHand):
            tracker.start()  # after the loop: the first poses meet a running session
        if not runtime.realtime_scheduling:
            print(
                "note: no real-time priority for the control loop (needs CAP_SYS_NICE); "
                "it may miss deadlines on a busy machine",
                flush=True,
            )
        # uvicorn handles Ctrl-C / SIGTERM, then re-raises the signal it caught.
        with contextlib.suppress(KeyboardInterrupt):
            api_server.run(sockets=[api_socket])
        return 0 if api_server.started else 1
    except KeyboardInterrupt:  # a signal while starting up
        return 0
    finally:
        close_all(
            api_socket.close,
            viewer.stop if viewer is not None else None,
            tracker.close if tracker is not None else None,
            runtime.close,  # the arm stopped, the database closed
            view.stop if view is not None else None,
            tls.remove if tls is not None else None,
            participant_view.stop if participant_view is not None else None,
        )
        print("stopped; database closed", flush=True)


def close_all(*steps: Callable[[], object] | None) -> None:
    """Run every step of serve's shutdown in order, whatever the earlier ones raised: a view
    or a tracker that fails to stop must not leave the arm unstopped and the database open
    (``runtime.close`` was skipped). The first failure is raised after all have run, the
    others are said."""
    first: BaseException | None = None
    for step in steps:
        if step is None:
            continue
        try:
            step()
        except BaseException as exc:
            if first is None:
                first = exc
            else:
                say_failure(f"shutting down: {getattr(step, '__qualname__', step)} failed", exc)
    if first is not None:
        raise first


#: serve's flags for the hybrid mappings' parameters (MappingParams' fields) and their units.
_MAPPING_FLAGS = {
    "scaled_gain": "GAIN",
    "scaled_rotation_gain": "GAIN",
    "velocity_gain": "1/S",
    "velocity_rotation_gain": "1/S",
    "velocity_deadband_m": "M",
    "velocity_deadband_deg": "DEG",
    "wand_length_rate_m_s": "M/S",
}


def _mapping_params(args: argparse.Namespace) -> MappingParams:
    try:
        return MappingParams(**{name: getattr(args, name) for name in _MAPPING_FLAGS})
    except ValueError as exc:
        raise SystemExit(f"serve: {exc}") from None


def _runtime(args: argparse.Namespace) -> Runtime:
    return Runtime(
        RuntimeConfig(
            db_path=args.db,
            robot=args.robot,
            mode=args.mode,
            wand_length_m=args.wand_length,
            mapping_params=_mapping_params(args),
            participant=args.participant,
            registration_threshold_m=args.registration_threshold_mm / 1000.0,
            backend_factory=arms.backend_factory(args),
            servo_config=arms.servo_config(args),
            design=getattr(args, "study_design", None),
        )
    )
