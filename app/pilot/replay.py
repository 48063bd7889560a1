"""``wand-teleop replay``: a recorded hand stream re-run through a mapping on the simulated arm.

    wand-teleop replay --db study.sqlite --participant P01 [--trial N] [--mode MODE]
                       [--from-mode MODE] [--wand-length L] --out replay.sqlite

(MODE: direct, wand, scaled or velocity)

answers "what would this hand have done in the other mode, or with a 30 cm wand": every
protocol trial of the participant (or those numbered ``N``) is run again on the simulated arm,
the recorded hand fed to the session at each control tick of the recorded control period,
through the mapping asked for (by default the recorded one), and written as a study database
that ``report`` reads (one session per recorded session; a trial keeps its number and feedback
and takes the replayed mode). ``--from-mode`` replays only the trials recorded in that mode
(needed when ``--mode`` would turn a direct and a wand trial into the same trial).

Each trial starts where it started: the arm at the joint positions of the trial's first sample
and the session clock at its recorded start, the trial begun at that tick (a forced start), the
mapping anchored on the recorded first hand and that effector. The hand at each tick is the
latest recorded sample at or before it (one per tick when the recording's sample rate is the
control rate, as ``simulate`` records by default; ``serve`` records 100 Hz at 1 kHz, so its hand
is held for ten ticks). The trial ends when the session ends it (all targets reached) or when
the recorded hand ends (then stopped, not completed). Through the recorded mapping a
``simulate`` trial is reproduced: the desired poses to 1e-9 and the robot poses to 1e-6
(``tests/app/pilot/test_replay_study.py``). Practice trials (number 0) are not replayed. Each
output session stores the study design its recorded session ran (``sessions.design_text`` and
``design_sha256``, and the design's summary in ``config_json``), so ``report`` labels the
replayed conditions as the recording's. The hybrid mappings (scaled, velocity) take their gains
and deadbands from the recorded session's configuration (``MappingParams``' defaults when it has
none): a direct recording replayed through ``--mode velocity`` shows what that hand would have
commanded as a rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from app.data.storage import HAND_COLUMNS, Recorder, SessionRow, Store, Trial
from app.errors import NotFound, WandError
from app.experiment.frames import se3_from_position_wxyz
from app.experiment.layout import default_layout
from app.experiment.mapping import Mode, parse_mode
from app.experiment.protocol import Protocol, TrialSpec
from app.experiment.session import RUNNING_STATES, Session, SessionConfig, SessionState


class ReplayError(WandError):
    """A replay that cannot run (no such participant or trial, an output that exists)."""


def _session_config(row: SessionRow, wand_length_m: float | None) -> SessionConfig:
    names = {f.name for f in dataclasses.fields(SessionConfig)}
    recorded = {k: v for k, v in (row.config or {}).items() if k in names}
    config = SessionConfig(
        **{
            **recorded,
            "control_period_s": row.control_period_s,
            "sample_rate_hz": row.sample_rate_hz,
            "wand_length_m": row.wand_length_m,
        }
    )
    if wand_length_m is not None:
        config = dataclasses.replace(config, wand_length_m=wand_length_m)
    return config


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _hand_and_q(store: Store, trial_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, hand rows (N, 7), q of the first sample) of a recorded trial."""
    chunks = list(store.iter_samples([trial_id]))
    if not chunks:
        raise ReplayError(f"trial {trial_id} recorded no samples")
    t = np.concatenate([c["t"] for c in chunks])
    hand = np.concatenate([np.column_stack([c[k] for k in HAND_COLUMNS]) for c in chunks])
    return t, hand, np.asarray(chunks[0]["q"][0], dtype=np.float64)


def replay_trial(
    session: Session, arm: Any, trial: Trial, t: np.ndarray, hand: np.ndarray
) -> SessionState:
    """Run one recorded trial's hand through ``session`` (its next protocol step, which the
    caller set up) on ``arm``; returns the state the session ended it in."""
    dt = session.config.control_period_s
    k = round(trial.t_start / dt)
    session.start_trial(force=True)
    n = len(t)
    i = 0
    t_last = float(t[-1])
    while True:
        tk = 0.0 + k * dt  # the loop's own arithmetic (ControlLoop.step_n)
        if tk > t_last + 1e-9:
            break
        while i + 1 < n and t[i + 1] <= tk + 1e-9:
            i += 1
        row = hand[i]
        session.submit_hand_pose(se3_from_position_wxyz(row[:3].tolist(), row[3:].tolist()), tk)
        session.tick(tk)
        arm.step(dt)
        k += 1
        state = session.state
        if state not in RUNNING_STATES and state is not SessionState.WAITING_FOR_START:
            return state
    if session.state in RUNNING_STATES or session.state is SessionState.WAITING_FOR_START:
        session.stop_trial()  # the recorded hand ended first: kept, not completed
    return session.state


def replay_participant(
    db: Path,
    participant: str,
    out: Path,
    mode: str | None = None,
    trial_number: int | None = None,
    wand_length_m: float | None = None,
    from_mode: str | None = None,
) -> list[tuple[int, str, int, bool, str]]:
    """Replay ``participant``'s protocol trials from ``db`` into ``out`` (a new file).

    Returns one (source trial id, mode, number, feedback, end state) per replayed trial.

    Raises:
        ReplayError: no such participant or trial, ``out`` exists, or two recorded trials
            would become the same trial (choose ``from_mode``).
    """
    if out.exists():
        raise ReplayError(f"--out {out} exists; the replay writes a new study database")
    if not db.is_file():
        raise ReplayError(f"--db {db}: no such file")
    new_mode = None if mode is None else parse_mode(mode)
    source_mode = None if from_mode is None else parse_mode(from_mode).value
    done: list[tuple[int, str, int, bool, str]] = []
    with Store(db, read_only=True) as store:  # the recording is never changed
        try:
            person = store.participant(participant)
        except NotFound as exc:
            raise ReplayError(f"{db}: {exc}") from None
        jobs: list[tuple[SessionRow, list[Trial], list[TrialSpec]]] = []
        for row in store.sessions(person.id):
            trials = [
                tr
                for tr in store.trials(row.id)
                if tr.trial_number >= 1
                and (trial_number is None or tr.trial_number == trial_number)
                and (source_mode is None or tr.mode == source_mode)
            ]
            trials = [tr for tr in trials if store.sample_count([tr.id]) > 0]
            specs = [
                TrialSpec(new_mode or Mode(tr.mode), tr.trial_number, tr.feedback) for tr in trials
            ]
            if len(set(specs)) < len(specs):
                raise ReplayError(
                    f"session {row.id}: several recorded trials would become the same "
                    f"{specs[0].mode.value} trial; replay one recorded mode at a time "
                    "(--from-mode direct or --from-mode wand)"
                )
            if trials:
                jobs.append((row, trials, specs))
        if not jobs:
            which = "" if trial_number is None else f" numbered {trial_number}"
            raise ReplayError(f"{db}: {participant} has no recorded protocol trial{which}")
        try:
            _write(store, db, out, person, jobs, new_mode, wand_length_m, done)
        except BaseException:
            # Nothing half-written is left behind as if it were a study.
            for suffix in ("", "-wal", "-shm"):
                Path(f"{out}{suffix}").unlink(missing_ok=True)
            raise
    return done


def _write(
    store: Store,
    db: Path,
    out: Path,
    person: Any,
    jobs: list[tuple[SessionRow, list[Trial], list[TrialSpec]]],
    new_mode: Mode | None,
    wand_length_m: float | None,
    done: list[tuple[int, str, int, bool, str]],
) -> None:
    from robot.backends.sim import SimulatedArm
    from robot.model import load_robot

    with Recorder(out) as recorder:
        pid = recorder.ensure_participant(
            person.label,
            person.participant_index,
            simulated=person.simulated,
            params={"replay_of": str(db), **(person.params or {})},
        )
        for row, trials, specs in jobs:
            config = _session_config(row, wand_length_m)
            robot = load_robot(row.robot)
            layout = default_layout(row.robot, config.wand_length_m)
            sid = recorder.create_session(
                pid,
                row.robot,
                config.wand_length_m,
                config.control_period_s,
                config.sample_rate_hz,
                seed=row.seed,
                config={
                    **config.as_dict(),
                    # The recorded session's design summary (its conditions' labels), kept.
                    **{k: v for k, v in (row.config or {}).items() if k == "design"},
                    "source": "replay",
                    "replay": {
                        "db": str(db),
                        "session_id": row.id,
                        "mode": None if new_mode is None else new_mode.value,
                    },
                },
                # The design the recorded session ran (None before designs were stored).
                design=(
                    (row.design_text, row.design_sha256 or _sha256(row.design_text))
                    if row.design_text is not None
                    else None
                ),
            )
            protocol = Protocol(person.participant_index, tuple(specs))
            for i, tr in enumerate(trials):
                t, hand, q0 = _hand_and_q(store, tr.id)
                arm = SimulatedArm(robot, q0=q0, control_period_s=config.control_period_s)
                session = Session(
                    robot,
                    arm,
                    layout,
                    protocol,
                    config=config,
                    recorder=recorder,
                    session_id=sid,
                    participant_label=person.label,
                    participant_index=person.participant_index,
                    questionnaires_after={},
                    completed=specs[:i],
                )
                end = replay_trial(session, arm, tr, t, hand)
                spec = specs[i]
                done.append((tr.id, spec.mode.value, spec.number, spec.feedback, end.value))
            recorder.end_session(sid)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``replay`` subcommand's options."""
    parser.add_argument("--db", type=Path, required=True, help="the recorded study database")
    parser.add_argument("--participant", required=True, help="the participant's label")
    parser.add_argument(
        "--trial", type=int, default=None, help="only the trials with this number (1..7)"
    )
    modes = [m.value for m in Mode]
    parser.add_argument(
        "--mode", choices=modes, default=None, help="the mapping (default: recorded)"
    )
    parser.add_argument(
        "--from-mode",
        choices=modes,
        default=None,
        help="only the trials recorded in this mode (default: all)",
    )
    parser.add_argument(
        "--wand-length",
        type=_positive_length,
        default=None,
        help="wand length, m (default: recorded)",
    )
    parser.add_argument("--out", type=Path, required=True, help="the new study database")


def _positive_length(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"a length in metres above 0, got {text!r}")
    return value


#: How a replayed trial ended, in words (the session's state after it).
END_WORDS = {"idle": "not completed: the recorded hand ended before the last target"}


def _end_words(end: str) -> str:
    return END_WORDS.get(end, "completed: every target reached")


def run(args: argparse.Namespace) -> int:
    try:
        done = replay_participant(
            args.db,
            args.participant,
            args.out,
            args.mode,
            args.trial,
            args.wand_length,
            args.from_mode,
        )
    except WandError as exc:
        print(f"wand-teleop replay: {exc}", file=sys.stderr)
        return 2
    completed = sum(1 for *_, end in done if end not in END_WORDS)
    print(f"replayed {len(done)} trial(s) of {args.participant} into {args.out}")
    for source, mode, number, feedback, end in done:
        fb = "with feedback" if feedback else "without feedback"
        print(f"  recorded trial {source} as {mode} trial {number}, {fb}: {_end_words(end)}")
    print(f"{completed} of {len(done)} trial(s) completed by the replayed hand")
    return 0
