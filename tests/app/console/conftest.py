"""The console's panel tests' shared viewer: a real Runtime (SQLite file) drawn on a real viser
server, as if a browser were connected."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import viser

from app.console.runtime import Runtime, RuntimeConfig, ViewState
from app.console.viewer import ConsoleViewer
from tests.conftest import free_port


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
