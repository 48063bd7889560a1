"""``wand-teleop simulate``: the whole protocol with simulated participants, headless.

Each simulated participant (``app.experiment.participant``) drives its own session on a
simulated arm, through the same entry point as a real pose stream, in simulated time
(``ControlLoop.run_until``, as fast as the machine allows). Everything is recorded in the study
database as for a real participant, with ``participants.simulated = 1``.

Parallel runs (``--jobs N``): each participant is simulated in a worker process that writes a
temporary database of its own (the Recorder allocates ids in memory, so it must be the only
writer of a file); the main process then copies them into ``--db`` in participant order, adding
id offsets, in one transaction per participant. The result is the same file content as with
``--jobs 1`` except for the wall-clock columns.

Simulated questionnaires (so that the report has answers to analyse) follow a simple,
documented rule that reads nothing measured, see :data:`QUESTIONNAIRE_RULE`; the participant's
``params_json`` says so (``"questionnaires": "simulated"``). They are answered after the whole
session (the protocol's default timing, as in the paper).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import math
import multiprocessing
import os
import sqlite3
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.data.recording import TrialDeferredRecorder
from app.errors import NotFound, StorageError, WandError
from app.experiment.design import Design, load_design
from app.experiment.layout import default_layout
from app.experiment.mapping import Mode
from app.experiment.session import SessionConfig, SessionState, TargetResult, describe_step

#: ``simulate``'s control period (s). Coarser than ``serve``'s 1 ms because the results do not
#: depend on it: the servo's bandwidth is k = 0.5 1/s (a 2 s time constant, k * period = 0.005),
#: the dwell is measured on ticks (quantisation <= one period against 1 s), the watchdog (0.1 s)
#: is 10 periods and the samples (100 Hz) one per tick; benchmarks/study.py shows the median
#: time per target at 1 ms and at this period (within 0.6 %) and tests/app/test_simulate.py
#: checks a shortened run. 10 ms is the coarsest period that keeps the 100 Hz samples, and the
#: Gen3's own high-level interface takes commands at about 40 Hz. (Until the servo's singularity
#: slowdown acted on the motion towards the singularity only, a coarse step could land on its
#: hard threshold and stop the arm for good: robot/servo.py.)
DEFAULT_CONTROL_PERIOD_S = 0.01

#: Simulated seconds a trial may take before the run is declared stuck (30 targets).
MAX_TRIAL_S_PER_TARGET = 120.0

QUESTIONNAIRE_RULE = (
    "simulated, independent of anything measured: each participant has an attitude a drawn "
    "once from its seed (uniform integer in [0, 2]: generally positive, as the paper's "
    "answers); q1 = q2 = -a (effort, high is bad), q3..q6 = a; then each answer of each "
    "condition +-1 with probability 1/4 each, drawn from the participant's seed and the "
    "condition, clipped to [-3, 3]. No condition (mode, feedback) changes the rule: any "
    "difference between conditions in the report is noise, not an effect"
)


@dataclass(frozen=True)
class StudyConfig:
    """What ``simulate`` runs (from the command line)."""

    participants: int
    seed: int
    db: Path
    robot: str
    control_period_s: float
    sample_rate_hz: float
    n_targets: int | None
    jobs: int
    first_index: int = 0
    progress: bool = True
    #: The study design (None: the paper's, ``app/experiment/designs/paper.toml``); its target
    #: set's size is replaced by ``n_targets`` when that is given.
    design: Design | None = None
    #: Put before every participant label (a sweep's combination: ``c03-S01``).
    label_prefix: str = ""
    #: Extra values for the sessions' ``config_json`` (a sweep's varied parameters).
    extra: tuple[tuple[str, Any], ...] = ()

    @property
    def study_design(self) -> Design:
        design = self.design if self.design is not None else load_design()
        return design if self.n_targets is None else design.with_target_count(self.n_targets)

    @property
    def trials_per_participant(self) -> int:
        return len(self.study_design.protocol(0).trials)

    @property
    def targets_per_trial(self) -> int:
        return self.session_config().n_targets

    def session_config(self) -> SessionConfig:
        return self.study_design.session_config(
            control_period_s=self.control_period_s,
            sample_rate_hz=self.sample_rate_hz,
            seed=self.seed,
        )

    def label(self, index: int) -> str:
        return self.label_prefix + participant_label(index)


def targets_report(config: StudyConfig) -> str:
    """The study targets' reachability check, as lines for a person (same for every participant)."""
    from robot.model import load_robot

    cfg = config.session_config()
    design = config.study_design
    report = design.make_targets(
        load_robot(config.robot), default_layout(config.robot, cfg.wand_length_m), cfg.seed
    ).report
    return f"targets ({design.targets}) of seed {cfg.seed}: " + report.summary()


@dataclass(frozen=True)
class ParticipantRun:
    """One simulated participant's outcome."""

    index: int
    label: str
    seed: int
    targets_total: int
    results: tuple[TargetResult, ...]
    simulated_s: float
    wall_s: float

    @property
    def targets_reached(self) -> int:
        return len(self.results)


def participant_label(index: int) -> str:
    """``S01``, ``S02``, ...: simulated participants' labels (index 0-based)."""
    return f"S{index + 1:02d}"


def participant_seed(study_seed: int, index: int) -> int:
    """The seed of participant ``index``'s parameters and noise, derived from the study seed."""
    return int(np.random.SeedSequence([study_seed, index]).generate_state(1)[0])


def simulated_answers(mode: Mode, feedback: bool, seed: int) -> tuple[int, ...]:
    """The six Likert answers of a simulated participant for one condition (see
    :data:`QUESTIONNAIRE_RULE`): from its seed and the condition's noise only, never from its
    measured times (a rule that read them would build the feedback effect in)."""
    attitude = int(np.random.default_rng([seed, 7]).integers(0, 3))
    base = [-attitude, -attitude, attitude, attitude, attitude, attitude]
    # The condition is the mode and the feedback (Direct 0 and Wand 1, as the paper's design
    # always drew them; Scaled and Velocity drew Direct's noise, the same answers).
    rng = np.random.default_rng([seed, 7, list(Mode).index(mode), int(feedback)])
    noise = rng.choice([-1, 0, 0, 1], size=6)
    return tuple(int(np.clip(b + n, -3, 3)) for b, n in zip(base, noise, strict=True))


def _start_configuration(robot: Any, layout: Any) -> Any:
    """Joint positions with the effector at the layout's start pose (IK from ``q_home``)."""
    from app.experiment.targets import solve_ik

    ik = solve_ik(robot, layout.T_base_effector_start, robot.q_home)
    if not ik.converged:
        raise WandError(
            f"{robot.name} cannot reach the layout's effector start pose from q_home "
            f"({ik.position_error_m * 1e3:.1f} mm off): choose another robot or layout"
        )
    return ik.q


def simulate_participant(
    config: StudyConfig,
    index: int,
    db: Path,
    on_target: Callable[[], None] | None = None,
) -> ParticipantRun:
    """Run participant ``index``'s whole protocol into ``db`` (a Recorder of its own)."""
    from app.data.storage import Recorder, Store
    from app.experiment.layout import default_layout
    from app.experiment.loop import ControlLoop
    from app.experiment.participant import ParticipantParams, SimulatedParticipant
    from app.experiment.session import Session
    from robot.backends.sim import SimulatedArm
    from robot.model import load_robot

    wall0 = time.perf_counter()
    robot = load_robot(config.robot)
    session_config = config.session_config()
    layout = default_layout(config.robot, session_config.wand_length_m)
    seed = participant_seed(config.seed, index)
    params = ParticipantParams.from_seed(seed)
    label = config.label(index)
    design = config.study_design
    arm = SimulatedArm(
        robot,
        q0=_start_configuration(robot, layout),
        control_period_s=config.control_period_s,
    )
    protocol = design.protocol(index)
    targets = design.make_targets(robot, layout, session_config.seed)
    with Recorder(db) as recorder:
        participant_id = recorder.ensure_participant(
            label,
            index,
            simulated=True,
            params={**params.as_dict(), "seed": seed, "questionnaires": "simulated"},
        )
        session_id = recorder.create_session(
            participant_id,
            config.robot,
            session_config.wand_length_m,
            config.control_period_s,
            config.sample_rate_hz,
            seed=config.seed,
            config={
                **session_config.as_dict(),
                "source": "simulate",
                "design": design.summary(),
                **dict(config.extra),
            },
            design=(design.text, design.sha256),
        )
        deferred = TrialDeferredRecorder(recorder)
        session = Session(
            robot,
            arm,
            layout,
            protocol,
            config=session_config,
            recorder=deferred,
            session_id=session_id,
            participant_label=label,
            participant_index=index,
            targets=targets,
        )
        person = SimulatedParticipant(session, params, seed)
        loop = ControlLoop(session, arm, config.control_period_s)
        on_tick = person.on_tick
        answers: list[tuple[Mode, bool]] = []
        reported = 0

        def trial_over() -> bool:
            return session.state in (
                SessionState.TRIAL_DONE,
                SessionState.QUESTIONNAIRE_DUE,
                SessionState.FINISHED,
            )

        try:
            while session.state is not SessionState.FINISHED:
                state = session.state
                if state is SessionState.QUESTIONNAIRE_DUE:
                    due = session.acknowledge_questionnaire()
                    answers.append((due.mode, due.feedback))
                    continue
                spec = session.start_trial()
                max_s = MAX_TRIAL_S_PER_TARGET * session_config.n_targets
                # Check for the end every 50 ms of simulated time (cheap; reports progress too).
                check = max(1, round(0.05 / config.control_period_s))
                t_trial = loop.t
                while not trial_over():
                    if loop.t - t_trial > max_s:
                        snap = session.snapshot()
                        trial = (
                            "a practice trial"
                            if spec is None
                            else describe_step(spec, design.per_condition)
                        )
                        raise WandError(
                            f"{label}: {trial}, did not finish in {max_s:.0f} simulated s (target "
                            f"{snap.target_index} of {snap.n_targets} still active): the "
                            "simulated participant did not reach it (the targets were checked "
                            "reachable; with the feedback removed a long wand can defeat the "
                            "model)"
                        )
                    loop.step_n(check, on_tick)
                    if on_target is not None:
                        while reported < session.targets_reached_total:
                            reported += 1
                            on_target()
                deferred.write()  # the trial's rows, while the loop waits
        finally:
            deferred.write()  # a failed trial's rows too: the file shows where it got stuck
        results = tuple(session.target_results())
        recorder.end_session(session_id)
        recorder.flush()
    with Store(db) as store:
        for mode, feedback in answers:
            store.add_questionnaire(
                participant_id, mode, feedback, simulated_answers(mode, feedback, seed)
            )
    return ParticipantRun(
        index,
        label,
        seed,
        session_config.n_targets * len(protocol.trials),
        results,
        loop.t,
        time.perf_counter() - wall0,
    )


def protocol_trials(
    control_period_s: float,
    trial_numbers: Sequence[int],
    n_targets: int,
    study_seed: int = 1,
    index: int = 0,
    robot_name: str = "gen3",
) -> list[TargetResult]:
    """Participant ``index``'s trials ``trial_numbers`` (1..7, with the protocol's feedback:
    none in 4 and 6) in both modes at ``control_period_s``, without a database.

    The same participant (parameters and seeds from ``study_seed``) and the same targets at any
    period, so two periods can be compared target by target (``benchmarks/study.py``).

    Raises:
        WandError: a trial did not finish in ``MAX_TRIAL_S_PER_TARGET`` per target.
    """
    from app.experiment.layout import default_layout
    from app.experiment.loop import ControlLoop
    from app.experiment.participant import ParticipantParams, SimulatedParticipant
    from app.experiment.protocol import Protocol
    from app.experiment.session import Session
    from robot.backends.sim import SimulatedArm
    from robot.model import load_robot

    robot = load_robot(robot_name)
    layout = default_layout(robot_name)
    seed = participant_seed(study_seed, index)
    arm = SimulatedArm(
        robot, q0=_start_configuration(robot, layout), control_period_s=control_period_s
    )
    config = SessionConfig(control_period_s=control_period_s, n_targets=n_targets, seed=study_seed)
    session = Session(robot, arm, layout, Protocol.for_participant(index), config)
    person = SimulatedParticipant(session, ParticipantParams.from_seed(seed), seed)
    loop = ControlLoop(session, arm, control_period_s)
    modes = [t.mode for t in Protocol.for_participant(index).trials]
    for mode in dict.fromkeys(modes):  # the participant's order of the modes
        for number in trial_numbers:
            feedback = number not in (4, 6)
            # The protocol's step when it is the next one, otherwise the same condition as a
            # practice trial (a subset of the trial numbers skips steps).
            nxt = session.snapshot().next_step
            step = nxt is not None and (nxt.mode, nxt.number, nxt.feedback) == (
                mode,
                number,
                feedback,
            )
            session.start_trial(mode=mode, feedback=feedback, practice=not step)
            done = loop.run_until(
                lambda: session.state is SessionState.TRIAL_DONE,
                MAX_TRIAL_S_PER_TARGET * n_targets,
                person.on_tick,
            )
            if not done:
                raise WandError(
                    f"{mode.value} trial {number} did not finish at {control_period_s} s"
                )
    return session.target_results()


def simulate_rows(config: StudyConfig, index: int) -> tuple[ParticipantRun, bytes]:
    """Participant ``index`` simulated into a temporary database of this process, returned as
    the database's serialized image (``sqlite3.Connection.serialize``): what a worker of
    another machine sends back to the driver, which alone writes the study database
    (:func:`merge_image`). The temporary file is removed."""
    with tempfile.TemporaryDirectory(prefix="wand-participant-") as tmp:
        db = Path(tmp, f"p{index}.sqlite")
        run = simulate_participant(config, index, db)
        conn = sqlite3.connect(db)
        try:
            image = conn.serialize()
        finally:
            conn.close()
    return run, image


def merge_image(image: bytes, target: Path) -> None:
    """Append the rows of a serialized study database (:func:`simulate_rows`) to ``target``."""
    with tempfile.TemporaryDirectory(prefix="wand-merge-", dir=target.parent) as tmp:
        source = Path(tmp, "part.sqlite")
        source.write_bytes(image)  # an image is a database file's content
        merge_database(source, target)


# ----------------------------------------------------------------------------- merging


#: For each table, the columns that hold an id of a table whose rows get an offset.
_ID_COLUMNS: dict[str, dict[str, str]] = {
    "participants": {"id": "participants"},
    "sessions": {"id": "sessions", "participant_id": "participants"},
    "registrations": {"id": "registrations", "session_id": "sessions"},
    "trials": {"id": "trials", "session_id": "sessions"},
    "targets": {"id": "targets", "trial_id": "trials"},
    "events": {"id": "events", "session_id": "sessions", "trial_id": "trials"},
    "samples": {"trial_id": "trials"},
    "tracker_frames": {"session_id": "sessions"},
    "questionnaires": {"id": "questionnaires", "participant_id": "participants"},
}
_WITH_ID = [t for t, cols in _ID_COLUMNS.items() if "id" in cols]


def merge_database(source: Path, target: Path) -> None:
    """Append every row of study database ``source`` to ``target`` (both of the current schema
    version), shifting ids past ``target``'s so that nothing collides; one transaction."""
    from app.data.storage import Store

    Store(target).close()  # creates the schema if the file is new, checks it otherwise
    conn = sqlite3.connect(target, isolation_level=None, timeout=60.0)
    try:
        conn.execute("ATTACH DATABASE ? AS src", (str(source),))
        tables = {
            r[0]
            for r in conn.execute(
                "SELECT name FROM src.sqlite_master WHERE type = 'table' "
                "AND name NOT LIKE 'sqlite%'"
            )
        }
        unknown = tables - set(_ID_COLUMNS) - {"schema_version"}
        if unknown:  # a schema change this merge does not know: refuse rather than drop rows
            raise StorageError(
                f"cannot merge {source}: tables {', '.join(sorted(unknown))} are not known to "
                "app.pilot.simulate.merge_database; update its _ID_COLUMNS"
            )
        conn.execute("BEGIN IMMEDIATE")
        offsets = {
            t: int(conn.execute(f"SELECT coalesce(max(id), 0) FROM main.{t}").fetchone()[0])
            for t in _WITH_ID
        }
        for table, id_cols in _ID_COLUMNS.items():
            columns = [r[1] for r in conn.execute(f"PRAGMA src.table_info({table})")]
            select = ", ".join(
                f"{c} + {offsets[id_cols[c]]}" if c in id_cols else c for c in columns
            )
            names = ", ".join(columns)
            conn.execute(f"INSERT INTO main.{table}({names}) SELECT {select} FROM src.{table}")
        conn.execute("COMMIT")
    except BaseException:
        if conn.in_transaction:
            conn.execute("ROLLBACK")
        raise
    finally:
        conn.close()


# ----------------------------------------------------------------------------- workers


def _quiet_worker() -> None:
    """A worker's start: Ctrl-C is the parent's to handle (it stops the workers), not a
    traceback from each of them."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _worker(config: StudyConfig, index: int, db: str, progress: Any) -> ParticipantRun:
    """Process-pool entry point: one participant into its own temporary database."""

    def tick() -> None:
        progress.put(1)

    return simulate_participant(config, index, Path(db), on_target=tick)


def run_study(config: StudyConfig) -> list[ParticipantRun]:
    """Simulate every participant into ``config.db``; returns their outcomes in index order."""
    from tqdm import tqdm

    indices = range(config.first_index, config.first_index + config.participants)
    total = config.participants * config.trials_per_participant * config.targets_per_trial
    bar = tqdm(
        total=total,
        unit="target",
        desc="simulate",
        file=sys.stderr,
        disable=not config.progress,
        dynamic_ncols=True,
    )
    runs: list[ParticipantRun] = []
    try:
        if config.jobs <= 1:
            for index in indices:
                runs.append(simulate_participant(config, index, config.db, lambda: bar.update()))
            return runs
        with tempfile.TemporaryDirectory(prefix="wand-simulate-", dir=config.db.parent) as tmp:
            context = multiprocessing.get_context("spawn")
            with context.Manager() as manager:
                progress = manager.Queue()
                pool = concurrent.futures.ProcessPoolExecutor(
                    max_workers=config.jobs, mp_context=context, initializer=_quiet_worker
                )
                try:
                    futures = {
                        index: pool.submit(
                            _worker, config, index, os.path.join(tmp, f"p{index}.sqlite"), progress
                        )
                        for index in indices
                    }
                    order = list(indices)
                    pending = set(futures.values())
                    while pending or len(runs) < len(order):
                        done, pending = concurrent.futures.wait(pending, timeout=0.2)
                        while not progress.empty():
                            bar.update(progress.get())
                        for future in done:
                            future.result()  # raise a worker's error now
                        # Each participant into the study as soon as those before it are in
                        # (ids follow the participants' order): an interrupted run keeps them.
                        while len(runs) < len(order) and futures[order[len(runs)]].done():
                            index = order[len(runs)]
                            merge_database(Path(tmp, f"p{index}.sqlite"), config.db)
                            runs.append(futures[index].result())
                except BaseException:
                    # Ctrl-C or a worker's error: the participants still running are stopped
                    # now, not waited for.
                    pool.shutdown(wait=False, cancel_futures=True)
                    for child in multiprocessing.active_children():
                        child.terminate()
                    raise
                pool.shutdown()
        return runs
    finally:
        bar.close()


# ----------------------------------------------------------------------------- summary


def summary_table(runs: Sequence[ParticipantRun]) -> str:
    """Targets reached, and the median time per target (s) per mode and trial number."""
    reached = sum(r.targets_reached for r in runs)
    total = sum(r.targets_total for r in runs)
    lines = [f"targets reached: {reached}/{total}"]
    results = [res for r in runs for res in r.results]
    lines.append("median time per target (s); * = without feedback")
    modes = list(dict.fromkeys(sorted((x.mode for x in results), key=list(Mode).index)))
    lines.append(f"{'trial':>5} | " + " | ".join(f"{m.value:>8}" for m in modes))
    numbers = sorted({res.trial_number for res in results})
    for n in numbers:
        cells = []
        for mode in modes:
            times = [x.time_s for x in results if x.mode is mode and x.trial_number == n]
            fb = {x.feedback for x in results if x.mode is mode and x.trial_number == n}
            mark = "*" if fb == {False} else " "
            cells.append(f"{statistics.median(times):7.2f}{mark}" if times else f"{'-':>8}")
        lines.append(f"{n:>5} | " + " | ".join(cells))
    sim = sum(r.simulated_s for r in runs)
    wall = sum(r.wall_s for r in runs)
    lines.append(
        f"simulated {sim:.0f} s in {wall:.1f} s of worker wall time "
        f"({sim / wall if wall else math.inf:.0f}x real time per process)"
    )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``simulate`` subcommand's options."""
    parser.add_argument("--participants", type=int, default=20, help="simulated participants")
    parser.add_argument("--seed", type=int, default=1, help="study seed (targets, participants)")
    parser.add_argument(
        "--db", type=Path, default=Path("data/study.sqlite"), help="study database (SQLite)"
    )
    parser.add_argument("--robot", default="gen3", help="robot model (gen3, panda, ur5)")
    parser.add_argument(
        "--control-period",
        type=float,
        default=DEFAULT_CONTROL_PERIOD_S,
        help=(
            f"control period in s (default {DEFAULT_CONTROL_PERIOD_S}; serve uses 0.001: the "
            "time per target differs by < 2 %% on average and target by target, see "
            "benchmarks/study.py)"
        ),
    )
    parser.add_argument("--sample-rate", type=float, default=100.0, help="samples per s")
    parser.add_argument(
        "--targets",
        type=int,
        default=None,
        help="targets per trial (even; default: the design's, 30 in the paper's)",
    )
    parser.add_argument(
        "--design",
        type=Path,
        default=None,
        help="study design file (TOML; default: the paper's, app/experiment/designs/paper.toml)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="parallel worker processes")
    parser.add_argument(
        "--first-index", type=int, default=0, help="index of the first participant (0-based)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _config_from_args(args: argparse.Namespace) -> StudyConfig:
    """Validated options; raises ValueError with a message for the user."""
    from robot.model import ROBOT_NAMES

    if args.participants < 1:
        raise ValueError(f"--participants must be >= 1, got {args.participants}")
    if args.robot not in ROBOT_NAMES:
        raise ValueError(f"--robot must be one of {', '.join(ROBOT_NAMES)}, got {args.robot!r}")
    if not (math.isfinite(args.control_period) and 0 < args.control_period <= 0.02):
        raise ValueError(f"--control-period must be in (0, 0.02] s, got {args.control_period}")
    if not (math.isfinite(args.sample_rate) and 0 < args.sample_rate <= 1.0 / args.control_period):
        raise ValueError(
            f"--sample-rate must be > 0 and at most one sample per control period "
            f"({1.0 / args.control_period:.0f} Hz), got {args.sample_rate}"
        )
    if args.targets is not None and (args.targets < 2 or args.targets % 2):
        raise ValueError(f"--targets must be an even number >= 2, got {args.targets}")
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    if args.first_index < 0:
        raise ValueError(f"--first-index must be >= 0, got {args.first_index}")
    db = Path(args.db)
    if db.is_dir():
        raise ValueError(f"--db {db} is a directory; give a file path")
    return StudyConfig(
        participants=args.participants,
        seed=args.seed,
        db=db,
        robot=args.robot,
        control_period_s=args.control_period,
        sample_rate_hz=args.sample_rate,
        n_targets=args.targets,
        jobs=args.jobs,
        first_index=args.first_index,
        progress=not args.no_progress,
        design=load_design(args.design),
    )


def _check_existing(config: StudyConfig) -> str | None:
    """An existing ``config.db``, read once: refuses this run's labels when the file has them
    (ValueError), and returns a note when its participants ran another targets' seed or another
    number of targets per trial (the report would pool them and name them as Mixed settings).
    None: no such note, or a new file."""
    if not config.db.exists():
        return None
    from app.data.storage import Store

    with Store(config.db) as store:
        taken = {p.label for p in store.participants()}
        rows = store.connection.execute(
            "SELECT DISTINCT seed, json_extract(config_json, '$.n_targets') FROM sessions"
        ).fetchall()
    labels = [
        config.label(i) for i in range(config.first_index, config.first_index + config.participants)
    ]
    clash = [label for label in labels if label in taken]
    if clash:
        raise ValueError(
            f"{config.db} already has participants {', '.join(clash)}; use a new --db or "
            f"--first-index {config.first_index + len(taken)}"
        )
    theirs = {(r[0], r[1]) for r in rows} - {(config.seed, config.targets_per_trial)}
    if not theirs:
        return None
    held = "; ".join(
        f"{'no seed' if seed is None else f'seed {seed}'}, {n} targets per trial"
        for seed, n in sorted(theirs, key=str)
    )
    return (
        f"note: {config.db} holds participants run with other settings ({held}); this run: "
        f"seed {config.seed}, {config.targets_per_trial} targets per trial. The report will "
        "pool them (and name them as Mixed settings): use a new --db for a separate study"
    )


def interrupted_words(config: StudyConfig) -> str:
    """After Ctrl-C: what ``config.db`` keeps of this run, with the trial and session that the
    participant being simulated left open closed as interrupted (the report leaves its
    unfinished trials out), and how to go on."""
    from app.data.storage import Recorder, Store

    try:
        with Recorder(config.db) as recorder:  # its writer's open closes what was left open
            closed = recorder.interrupted
    except StorageError:  # Ctrl-C inside a Recorder's opening: its lock is still held here
        closed = None  # the next writer of the file closes what was left open
    labels = [
        config.label(i) for i in range(config.first_index, config.first_index + config.participants)
    ]
    trials: dict[str, int] = {}  # protocol trials completed, of this run's participants in it
    with Store(config.db, read_only=True) as store:
        for label in labels:
            try:
                trials[label] = len(store.progress(store.participant(label).id).completed)
            except NotFound:
                continue
    whole = [label for label in labels if trials.get(label, 0) >= config.trials_per_participant]
    partial = [label for label in labels if label in trials and label not in whole]
    words = [
        f"wand-teleop simulate: interrupted; {config.db} keeps {len(whole)} of this run's "
        f"{len(labels)} participant(s) complete ({', '.join(whole) or 'none'})"
    ]
    for label in partial:
        words.append(
            f"{label} has {trials[label]} of {config.trials_per_participant} trials"
            + (
                " (what it left open closed as interrupted)"
                if closed is not None and label in closed.participants
                else ""
            )
        )
    if config.jobs > 1:
        words.append("participants still running in the workers were not kept")
    nxt = config.first_index + len(whole) + len(partial)
    words.append(f"to add the rest: --first-index {nxt}, or start again with a new --db")
    return "; ".join(words)


def run(args: argparse.Namespace) -> int:
    """Run the study; prints the summary. Exit code 2 on bad arguments or an unusable file."""
    try:
        config = _config_from_args(args)
        try:
            config.db.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--db {config.db}: cannot make its folder ({exc})") from exc
        note = _check_existing(config)
        config.session_config()  # the design with the command line's values
        report = targets_report(config)  # a list of poses out of reach is refused here
        if not config.db.exists():
            from app.data.storage import Store

            Store(config.db).close()  # a file that cannot be a study: said now, before a run
    except (ValueError, WandError) as exc:
        print(f"wand-teleop simulate: error: {exc}", file=sys.stderr)
        return 2
    print(report, flush=True)
    if note is not None:
        print(note, file=sys.stderr, flush=True)
    started = time.perf_counter()
    try:
        runs = run_study(config)
    except WandError as exc:  # a participant stuck on a target: say which, no traceback
        print(f"wand-teleop simulate: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(interrupted_words(config), file=sys.stderr, flush=True)
        return 130
    print(summary_table(runs))
    print(f"wall time {time.perf_counter() - started:.1f} s; database {config.db}")
    reached = sum(r.targets_reached for r in runs)
    return 0 if reached == sum(r.targets_total for r in runs) else 1
