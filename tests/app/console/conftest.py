"""The console tests' shared runtime (a real Runtime on a SQLite file) and viewer (that runtime
drawn on a real viser server, as if a browser were connected)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import viser

from app.console.runtime import Runtime, RuntimeConfig, ViewState
from app.console.viewer import ConsoleViewer
from tests.conftest import free_port


@pytest.fixture
def runtime(tmp_path: Path) -> Iterator[Runtime]:
    """A real Runtime on a new SQLite file, participant P01, a few simulated ticks run (the
    loop is not started)."""
    rt = Runtime(RuntimeConfig(db_path=tmp_path / "study.sqlite", participant="P01"))
    rt.loop.step_n(5)
    try:
        yield rt
    finally:
        rt.close()


@pytest.fixture
def viewer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[ConsoleViewer]:
    runtime = Runtime(RuntimeConfig(db_path=tmp_path / "s.sqlite", participant="V01"))
    runtime.loop.step_n(3)  # simulated ticks: a robot state to draw
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    # As if a browser were connected: the viewer draws only for someone looking.
    monkeypatch.setattr(server, "get_clients", lambda: {0: object()})
    view = ConsoleViewer(server, runtime, questionnaire_url="http://10.1.2.3:8000/questionnaire")
    try:
        yield view
    finally:
        view.stop()
        runtime.close()
        server.stop()


def drawn(viewer: ConsoleViewer) -> ViewState:
    """One frame drawn from the runtime's current view state; that state."""
    view = viewer.runtime.view_state()
    assert view is not None
    viewer.draw(view)
    return view
