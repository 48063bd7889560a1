"""The replay input: a recording written by the app's Recorder, played into a real HandInput."""

from __future__ import annotations

from pathlib import Path

import pinocchio as pin
import pytest

from app.data.storage import Recorder
from app.errors import InputError, SourceConflict
from app.experiment.registration import FrameRegistry
from app.inputs.hand import HandInput
from app.inputs.replay import MAX_TRIAL_GAP_S, ReplayConfig, ReplayHand, load_track

START = (0.3, 0.0, 0.2)


def _record(path: Path, trials: list[list[tuple[float, float]]], label: str = "P01") -> None:
    """One session; each trial a list of (t, x offset of the hand in m) at 100 Hz."""
    with Recorder(path) as rec:
        pid = rec.ensure_participant(label, 0 if label == "P01" else 1)
        sid = rec.create_session(pid, "gen3", 0.45, 0.001, 100.0)
        for trial in trials:
            tid = rec.start_trial(sid, "direct", 1, True, trial[0][0])
            for t, dx in trial:
                hand = [START[0] + dx, START[1], START[2], 1.0, 0.0, 0.0, 0.0]
                rec.sample(tid, t, 0, True, "direct", hand, hand, hand, [0.0] * 7)
            rec.end_trial(tid, trial[-1][0], True)


class _Sink:
    def __init__(self) -> None:
        self.poses: list[tuple[float, bool]] = []

    def __call__(self, T: pin.SE3, t: float, reanchor: bool) -> bool:
        self.poses.append((float(T.translation[0]), reanchor))
        return False


def _hand(sink: _Sink) -> HandInput:
    start = pin.SE3(pin.SE3.Identity().rotation, pin.utils.np.array(START))
    return HandInput(FrameRegistry(), sink, lambda: 0.0, T_world_start_hand=start)


def test_trial_gaps_are_shortened_and_timing_kept(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    _record(db, [[(0.0, 0.0), (0.01, 0.001)], [(60.0, 0.0), (60.02, 0.001)]])
    track = load_track(ReplayConfig(db))
    assert track.offset_s.tolist() == pytest.approx([0.0, 0.01, 0.01 + MAX_TRIAL_GAP_S, 1.03])
    assert load_track(ReplayConfig(db, trial_id=2)).offset_s.tolist() == pytest.approx([0, 0.02])


def test_a_recorded_jump_is_held_as_a_live_one_and_refusals_are_counted(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    # 1 cm steps, then a 20 cm jump for one sample, then back on the path.
    path = [(i * 0.01, 0.001 * i) for i in range(10)]
    path[5] = (0.05, 0.2)
    _record(db, [path])
    sink = _Sink()
    hand = _hand(sink)
    # Pacing on a clock that jumps ahead of every wait: the test does not wait in real time.
    clock = iter(range(10_000))
    player = ReplayHand(load_track(ReplayConfig(db)), hand, clock=lambda: float(next(clock)))
    player.play()
    assert player.finished and player.poses_sent == 10
    assert player.poses_held == 1 and player.poses_followed == 9
    assert 0.2 not in [x for x, _ in sink.poses]
    # A source already driving: every replayed pose is refused, counted, none reaches the sink.
    sink2 = _Sink()
    hand2 = _hand(sink2)
    hand2.set_active_source("tracker-1")
    player2 = ReplayHand(load_track(ReplayConfig(db)), hand2, clock=lambda: float(next(clock)))
    player2.play()
    assert player2.poses_refused == 10 and sink2.poses == []
    assert "tracker-1" in player2.last_refusal
    with pytest.raises(SourceConflict):
        hand2.submit_stream([("world", pin.SE3.Identity(), 0.0)], "replay")


def test_a_file_that_is_no_study_is_refused_in_one_line(tmp_path: Path) -> None:
    other = tmp_path / "notes.txt"
    other.write_text("not a database", encoding="utf-8")
    with pytest.raises(InputError, match="not a wand-teleop study database"):
        load_track(ReplayConfig(other))
    empty = tmp_path / "empty.sqlite"
    with Recorder(empty):
        pass
    with pytest.raises(InputError, match="no session in it recorded a hand"):
        load_track(ReplayConfig(empty))
    with pytest.raises(InputError, match="--speed must be between"):
        ReplayConfig(empty, speed=100.0)


def test_a_participant_chooses_their_last_session_and_an_unknown_one_is_named(
    tmp_path: Path,
) -> None:
    db = tmp_path / "r.sqlite"
    _record(db, [[(0.0, 0.0), (0.01, 0.001)]], label="P01")
    _record(db, [[(5.0, 0.0), (5.01, 0.002), (5.02, 0.003)]], label="P02")
    assert load_track(ReplayConfig(db)).session_id == 2  # the last session by default
    p01 = load_track(ReplayConfig(db, participant="P01"))
    assert p01.session_id == 1 and len(p01.offset_s) == 2
    with pytest.raises(InputError, match=r"participant 'P09' recorded no hand; .*P01, P02"):
        load_track(ReplayConfig(db, participant="P09"))
    with pytest.raises(InputError, match="session 2 has no recorded hand; sessions with one: 1"):
        load_track(ReplayConfig(db, session_id=2, participant="P01"))


def test_a_stored_row_that_is_no_pose_is_refused_and_the_replay_goes_on(tmp_path: Path) -> None:
    """A row with a zero quaternion (a file edited or damaged): that pose is refused and
    counted, as a refused live pose is, and the rest plays (it ended the replay in a fault)."""
    db = tmp_path / "r.sqlite"
    _record(db, [[(i * 0.01, 0.001 * i) for i in range(6)]])
    track = load_track(ReplayConfig(db))
    wxyz = track.wxyz.copy()
    wxyz[2] = 0.0
    sink = _Sink()
    clock = iter(range(10_000))
    player = ReplayHand(track._replace(wxyz=wxyz), _hand(sink), clock=lambda: float(next(clock)))
    player.play()
    assert player.finished and player.poses_sent == 6
    assert player.poses_refused == 1 and player.poses_followed == 5
    assert "quaternion" in player.last_refusal
