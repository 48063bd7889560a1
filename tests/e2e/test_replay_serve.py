"""``serve --input replay``: a study database written by ``simulate`` replayed into a real serve."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.data.storage import Store
from app.inputs.replay import REPLAY_SOURCE
from tests.conftest import REPO, free_port, wait_for

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-participant study recorded by the app (2 targets a trial, 14 trials)."""
    db = tmp_path_factory.mktemp("recording") / "recorded.sqlite"
    cmd = [
        sys.executable, "-m", "app.cli", "simulate", "--participants", "1", "--seed", "3",
        "--targets", "2", "--db", str(db), "--no-progress",
    ]  # fmt: skip
    subprocess.run(cmd, cwd=REPO, check=True, capture_output=True, timeout=120)
    return db


def _recorded_hand(db: Path, trial_id: int) -> np.ndarray:
    with Store(db) as store:
        chunks = list(store.iter_samples([trial_id]))
    cols = ("hand_px", "hand_py", "hand_pz", "hand_qw", "hand_qx", "hand_qy", "hand_qz")
    return np.concatenate([np.column_stack([c[k] for k in cols]) for c in chunks])


def _recorded_span_s(db: Path, trial_id: int) -> float:
    """First to last sample of the recorded trial, s of the session clock."""
    with Store(db) as store:
        t = np.concatenate([c["t"] for c in store.iter_samples([trial_id])])
    return float(t[-1] - t[0])


def _nearest(rows: np.ndarray, row: np.ndarray) -> float:
    return float(np.min(np.max(np.abs(rows - row), axis=1)))


def test_a_recorded_trial_drives_the_live_session(
    recording: Path, serve_factory: Callable[..., Any]
) -> None:
    recorded = _recorded_hand(recording, 1)
    serve = serve_factory(
        "--input", "replay", "--replay", str(recording), "--session", "1", "--trial", "1",
        "--speed", "1",
    )  # fmt: skip
    api = serve.api_url
    r = httpx.post(f"{api}/api/trial/start", json={"mode": "direct", "force": True}, timeout=5)
    assert r.status_code == 200, r.text
    assert wait_for(lambda: httpx.get(f"{api}/api/state").json()["hand_source"] == REPLAY_SOURCE)
    state = httpx.get(f"{api}/api/state").json()
    status = state["inputs"]["replay"]
    assert status["trials"] == [1] and status["poses"] == len(recorded)
    # The recorded trial's span played at 1x (its length comes from the simulated participant).
    # The replay starts with serve, not with the trial: at 4x its 4.3 s were over before a slow
    # machine had serve up and the trial started, and the trial never saw the hand move.
    assert status["duration_s"] == pytest.approx(_recorded_span_s(recording, 1), abs=0.1)
    # The live hand is one of the recorded poses, exactly (W in, W out).
    hand = np.array(state["hand"]["position_m"] + state["hand"]["wxyz"])
    assert _nearest(recorded, hand) < 1e-9
    # One source at a time: while the replay drives, another stream is refused.
    pose = {"t_s": 0.0, "frame": "world", "position_m": hand[:3].tolist(), "wxyz": [1, 0, 0, 0]}
    refused = httpx.post(f"{api}/api/pose", json=pose, timeout=5)
    assert refused.status_code == 409 and "replay" in refused.json()["detail"]
    # The trial runs on the replayed hand: the desired effector moves.
    desired0 = state["desired"]["position_m"]
    assert wait_for(
        lambda: (
            np.linalg.norm(
                np.subtract(httpx.get(f"{api}/api/state").json()["desired"]["position_m"], desired0)
            )
            > 0.01
        ),
        timeout_s=10,
    )
    # At the end of the recording the stream is stale: lost input, the arm rests.
    assert wait_for(lambda: httpx.get(f"{api}/api/state").json()["inputs"]["replay"]["finished"])
    assert wait_for(lambda: httpx.get(f"{api}/api/state").json()["input_lost"], timeout_s=5)
    state = httpx.get(f"{api}/api/state").json()
    status = state["inputs"]["replay"]
    assert status["poses_sent"] == len(recorded)
    assert status["poses_refused"] == 0 and status["error"] == ""
    assert status["poses_followed"] + status["poses_held"] == len(recorded)
    assert state["watchdog_tripped"] is True
    serve.stop()
    # What the live session recorded as the hand is the recorded hand, pose for pose.
    with Store(serve.db_path) as store:
        (trial,) = store.trials()
        events = {e.kind for e in store.events()}
    replayed = _recorded_hand(serve.db_path, trial.id)
    assert len(replayed) > 100
    assert max(_nearest(recorded, row) for row in replayed[::10]) < 1e-9
    assert "input_lost" in events


def test_bad_replay_flags_are_one_line_and_exit_2(recording: Path, tmp_path: Path) -> None:
    def serve(*extra: str) -> subprocess.CompletedProcess[str]:
        cmd = [
            sys.executable, "-m", "app.cli", "serve", "--port", str(free_port()),
            "--db", str(tmp_path / "s.sqlite"), "--input", "replay", *extra,
        ]  # fmt: skip
        return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)

    cases = {
        (): "--input replay needs --replay FILE",
        ("--replay", str(tmp_path / "missing.sqlite")): "no such file",
        ("--replay", str(recording), "--session", "9"): "session 9 has no recorded hand; "
        "sessions with one: 1",
        ("--replay", str(recording), "--trial", "99"): "session 1 has no trial 99",
        ("--replay", str(recording), "--speed", "0"): "--speed must be between",
    }
    for flags, message in cases.items():
        out = serve(*flags)
        assert out.returncode == 2, (flags, out.stdout, out.stderr)
        assert message in out.stderr, (flags, out.stderr)
        assert "Traceback" not in out.stderr
        # serve's one line (it began "error:"), read before the database is opened.
        assert out.stderr.startswith("wand-teleop serve: --"), out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert not (tmp_path / "s.sqlite").exists(), flags
    # The recording is never written by a replay.
    assert not (tmp_path / "missing.sqlite").exists()
