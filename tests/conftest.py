"""Shared fixtures: a real ``wand-teleop serve`` subprocess on free loopback ports."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from hypothesis import settings

REPO = Path(__file__).resolve().parent.parent

# Hypothesis explores new examples on every local run (and keeps the failures it finds in
# .hypothesis/ to replay them first); under CI=true it draws the same examples every run, so
# a landing passes or fails on the code, not on the draw, and prints the example to replay.
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI", "").lower() == "true":
    settings.load_profile("ci")
STARTUP_TIMEOUT_S = 90.0


def require(available: bool, message: str) -> None:
    """Skip the test when ``available`` is false, except under ``CI=true``, where a missing
    requirement (Chromium, root for a tmpfs) fails it: CI never passes a test it did not run."""
    if available:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{message}; required under CI")
    pytest.skip(message)


def wait_for(predicate: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passes; its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def record_completed_trials(rec: Any, label: str, index: int, trials: Sequence[Any]) -> int:
    """Participant ``label`` (index ``index``, created if new) with ``trials`` (the protocol's
    ``TrialSpec``s) completed, in order, in one ended session of ``rec`` (a Recorder); the
    participant's id."""
    pid = int(rec.ensure_participant(label, index))
    sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
    for i, spec in enumerate(trials):
        trial = rec.start_trial(sid, spec.mode, spec.number, spec.feedback, float(i))
        rec.end_trial(trial, i + 0.5, True)
    rec.end_session(sid)
    return pid


def owing_every_questionnaire(
    runtime: Any, label: str, select: bool = True
) -> list[dict[str, Any]]:
    """Participant ``label`` (new, the next index) with every protocol trial completed in an
    earlier session of ``runtime``'s database, selected unless ``select`` is false: their
    questionnaires are due. Their conditions as API bodies ({mode, feedback}), in due order."""
    index = len(runtime.store.participants())
    protocol = runtime.design.protocol(index)
    record_completed_trials(runtime.recorder, label, index, protocol.trials)
    if select:
        runtime.set_participant(label)
    return [
        {"mode": d.condition.mode.value, "feedback": d.condition.feedback}
        for d in protocol.questionnaires_due
    ]


def seed_participant(db: Path, label: str, index: int, steps: int, questionnaires: int = 0) -> None:
    """Participant ``label`` (index ``index``) in database ``db`` with the first ``steps``
    protocol trials completed in one ended session and the first ``questionnaires`` of their
    protocol's questionnaires answered (all zeros), as a serve before this one left it."""
    from app.data.storage import Recorder, Store
    from app.experiment.protocol import Protocol

    protocol = Protocol.for_participant(index)
    with Recorder(db) as rec:
        pid = record_completed_trials(rec, label, index, protocol.trials[:steps])
    with Store(db) as store:
        for due in protocol.questionnaires_due[:questionnaires]:
            store.add_questionnaire(pid, due.condition.mode, due.condition.feedback, [0] * 6)


@dataclass
class ServeProcess:
    """A running ``serve``: its URLs, database and process (output in ``log_path``)."""

    process: subprocess.Popen[bytes]
    api_port: int
    db_path: Path
    log_path: Path
    #: The URLs serve printed: the console's (with its token when one is needed), the tablet's.
    console_url: str = ""
    tablet_url: str = ""
    participant_url: str = ""

    @property
    def token(self) -> str | None:
        """The console's access token (None when serve needs none)."""
        found = re.search(r"[?&]token=([^&\s]+)", self.console_url)
        return found.group(1) if found else None

    @property
    def auth(self) -> dict[str, str]:
        """Headers that carry the console's token (none when serve needs none)."""
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    @property
    def tls(self) -> bool:
        """Whether serve runs with ``--tls`` (its URLs are https)."""
        return self.console_url.startswith("https:")

    @property
    def api_url(self) -> str:
        return f"{'https' if self.tls else 'http'}://127.0.0.1:{self.api_port}"

    @property
    def ws_url(self) -> str:
        return f"{'wss' if self.tls else 'ws'}://127.0.0.1:{self.api_port}/api/ws/pose"

    @property
    def viser_url(self) -> str:
        """The view: viser's page, served and relayed on the console's one port."""
        return f"{self.api_url}/"

    def output(self) -> str:
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        """Send ``sig`` (Ctrl-C by default) and wait for the exit status."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
                raise AssertionError(f"serve did not stop on {sig!r}:\n{self.output()}") from None
        return int(self.process.returncode)


def start_serve(tmp_dir: Path, *extra: str, api_port: int | None = None) -> ServeProcess:
    """Start ``wand-teleop serve`` on free ports (``api_port``: on that one, as a restart
    does) with a database in ``tmp_dir``; wait for it."""
    api_port = free_port() if api_port is None else api_port
    db_path = tmp_dir / "study.sqlite"
    log_path = tmp_dir / "serve.log"
    cmd = [
        sys.executable,
        "-m",
        "app.cli",
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(api_port),
        "--db",
        str(db_path),
        *extra,
    ]
    log = log_path.open("wb")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
    serve = ServeProcess(process, api_port, db_path, log_path)
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise AssertionError(f"serve exited with {process.returncode}:\n{serve.output()}")
        output = serve.output()
        console = re.search(r"^console:\s+(\S+)", output, re.MULTILINE)
        tablet = re.search(r"^tablet:\s+(\S+)", output, re.MULTILINE)
        participant = re.search(r"^participant:\s+(\S+)", output, re.MULTILINE)
        if console and tablet and participant and _port_open(api_port):
            serve.console_url, serve.tablet_url = console.group(1), tablet.group(1)
            serve.participant_url = participant.group(1)
            try:
                # --tls: a self-signed certificate made at start (its tests check it).
                state = httpx.get(
                    f"{serve.api_url}/api/state", headers=serve.auth, timeout=2.0, verify=False
                )
                if state.status_code == 200:
                    return serve
            except httpx.HTTPError:
                pass
        time.sleep(0.2)
    serve.stop(signal.SIGKILL)
    raise AssertionError(f"serve did not come up in {STARTUP_TIMEOUT_S} s:\n{serve.output()}")


@pytest.fixture
def serve_factory(tmp_path: Path) -> Iterator[Callable[..., ServeProcess]]:
    """Start extra ``serve`` processes (with extra flags) in this test; stopped at the end."""
    started: list[ServeProcess] = []

    def factory(*extra: str) -> ServeProcess:
        directory = tmp_path / f"serve{len(started)}"
        directory.mkdir()
        started.append(start_serve(directory, *extra))
        return started[-1]

    yield factory
    for process in started:
        process.stop()


@pytest.fixture(scope="module")
def serve(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    """One ``serve`` per test module (tests in a module share its session)."""
    process = start_serve(tmp_path_factory.mktemp("serve"))
    try:
        yield process
    finally:
        process.stop()


@contextlib.contextmanager
def mounted_tmpfs(parent: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` (mount's syntax, e.g. "1m") mounted in ``parent``, unmounted after:
    a small disk that a test can fill (needs root, as CI runs)."""
    mount_point = parent / "mnt"
    mount_point.mkdir()
    result = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mount_point)],
        capture_output=True,
        text=True,
    )
    require(result.returncode == 0, f"cannot mount a tmpfs (needs root): {result.stderr.strip()}")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)
