"""``wand-teleop sweep DESIGN --vary KEY=VALUES ... --participants N``: every combination of the
varied values, each run as a whole simulated study, on Dask.

A combination is the design with its values (:meth:`app.experiment.design.Design.with_overrides`:
``targets`` names a target set, any other key a session parameter, ``wand_length`` standing for
``wand_length_m``). VALUES is ``START:STOP:N`` (N evenly spaced numbers, both ends included) or
a comma-separated list. Combination k's participants are labelled ``cKK-S01``...: participant
``i`` has the same seed in every combination (the study seed and ``i``), so combinations are
compared on the same simulated people.

Each (combination, participant) is one task: a worker simulates it into a temporary database of
its own, builds its own robot model, and returns the database's image
(:func:`app.pilot.simulate.simulate_rows`); only this process writes ``--db``, appending the
images in (combination, participant) order whatever order they finish in, so the file holds the
same rows as a serial run (``--workers 0``) except for the wall-clock columns. A
``distributed.LocalCluster`` of ``--workers`` processes (one thread each, on 127.0.0.1, no
dashboard) by default; ``--scheduler tcp://HOST:PORT`` uses a running cluster instead (its
workers need wand-teleop installed). The sweep report (:mod:`app.sweep.report`) is written next
to the database.

A participant whose simulation fails (a trial that does not finish, :class:`app.errors.WandError`)
does not stop the sweep: its rows are left out, the others are written, and the command lists
each failure, puts them at the top of the report and exits 1.
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import WandError
from app.experiment.design import Design, load_design, resolve_parameter
from app.pilot.simulate import (
    DEFAULT_CONTROL_PERIOD_S,
    ParticipantRun,
    StudyConfig,
    merge_image,
    simulate_rows,
)

#: The ``sweep`` key of a session's ``config_json``: its combination and values.
SWEEP_KEY = "sweep"


class SweepError(WandError, ValueError):
    """A sweep that cannot run (a bad --vary, an existing database)."""


@dataclass(frozen=True)
class TaskFailed:
    """A task whose simulated participant failed (its rows are not written).

    Attributes:
        label: the participant's label in the sweep (``cKK-SNN``).
        message: the failure, as the simulation said it.
    """

    label: str
    message: str


TaskResult = tuple[ParticipantRun, bytes] | TaskFailed


@dataclass(frozen=True)
class Vary:
    """One varied key and its values, in order."""

    key: str
    values: tuple[Any, ...]


@dataclass(frozen=True)
class Combination:
    """One point of the sweep: its number and the value of every varied key."""

    number: int
    values: tuple[tuple[str, Any], ...]

    @property
    def prefix(self) -> str:
        return f"c{self.number:02d}-"

    def describe(self) -> str:
        return ", ".join(f"{k}={_fmt(v)}" for k, v in self.values)


def _fmt(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def parse_vary(text: str, design: Design) -> Vary:
    """``KEY=START:STOP:N`` or ``KEY=A,B,C`` checked against ``design``.

    Raises:
        SweepError: no ``=``, a bad range, an unknown key or a value the key refuses.
    """
    key, sep, spec = text.partition("=")
    key = key.strip()
    if not sep or not key or not spec.strip():
        raise SweepError(f"--vary {text!r}: expected KEY=START:STOP:N or KEY=A,B,...")
    values: list[Any]
    if ":" in spec:
        parts = spec.split(":")
        try:
            start, stop, n = float(parts[0]), float(parts[1]), int(parts[2])
        except (ValueError, IndexError) as exc:
            raise SweepError(f"--vary {text!r}: a range is START:STOP:N (N >= 1)") from exc
        if len(parts) != 3 or n < 1 or not (math.isfinite(start) and math.isfinite(stop)):
            raise SweepError(f"--vary {text!r}: a range is START:STOP:N (N >= 1)")
        values = [float(round(v, 12)) for v in np.linspace(start, stop, n)]
    else:
        values = [_value(v.strip()) for v in spec.split(",") if v.strip()]
    if not values or len(set(values)) != len(values):
        raise SweepError(f"--vary {text!r}: needs distinct values")
    if key != "targets":
        resolve_parameter(key, "--vary")
    for value in values:  # each value through the design's own checks, now
        design.with_overrides(**{key: value}).session_config()
    return Vary(key, tuple(values))


def _value(text: str) -> Any:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def combinations(varies: Sequence[Vary]) -> list[Combination]:
    """Every combination, the first key varying slowest."""
    keys = [v.key for v in varies]
    if len(set(keys)) != len(keys):
        raise SweepError(f"--vary: a key is given twice ({', '.join(keys)})")
    return [
        Combination(k, tuple(zip(keys, values, strict=True)))
        for k, values in enumerate(itertools.product(*(v.values for v in varies)), start=1)
    ]


@dataclass(frozen=True)
class SweepConfig:
    """What a sweep runs."""

    design: Design
    varies: tuple[Vary, ...]
    participants: int
    seed: int
    db: Path
    robot: str = "gen3"
    control_period_s: float = DEFAULT_CONTROL_PERIOD_S
    sample_rate_hz: float = 100.0
    n_targets: int | None = None
    workers: int = 2
    scheduler: str | None = None
    progress: bool = True

    def combinations(self) -> list[Combination]:
        return combinations(self.varies)

    def study(self, combination: Combination) -> StudyConfig:
        """The simulated study of one combination."""
        values = dict(combination.values)
        return StudyConfig(
            participants=self.participants,
            seed=self.seed,
            db=self.db,
            robot=self.robot,
            control_period_s=self.control_period_s,
            sample_rate_hz=self.sample_rate_hz,
            n_targets=self.n_targets,
            jobs=1,
            progress=False,
            design=self.design.with_overrides(**values),
            label_prefix=combination.prefix,
            extra=(
                (
                    SWEEP_KEY,
                    {
                        "combination": combination.number,
                        "values": values,
                        "varied": [v.key for v in self.varies],
                    },
                ),
            ),
        )

    def tasks(self) -> list[tuple[StudyConfig, int]]:
        """(study, participant index) in the order the database receives them."""
        return [
            (self.study(c), index)
            for c in self.combinations()
            for index in range(self.participants)
        ]


def _task(study: StudyConfig, index: int) -> TaskResult:
    """A worker's task: one participant of one combination (its own robot model and file); a
    simulation that fails is returned as :class:`TaskFailed` (anything else is raised)."""
    try:
        return simulate_rows(study, index)
    except WandError as exc:
        return TaskFailed(study.label(index), str(exc))


def _in_order(
    results: Iterator[tuple[int, TaskResult]], n: int
) -> Iterator[tuple[int, TaskResult]]:
    """``results`` (task number, result) in any order -> in task order, holding early ones."""
    held: dict[int, TaskResult] = {}
    next_task = 0
    for number, result in results:
        held[number] = result
        while next_task in held:
            yield next_task, held.pop(next_task)
            next_task += 1
    if next_task != n:
        raise SweepError(f"the sweep returned {next_task} of {n} tasks")


def run_sweep(
    config: SweepConfig,
    on_done: Callable[[int, ParticipantRun], None] | None = None,
    client: Any | None = None,
    failures: list[TaskFailed] | None = None,
) -> list[ParticipantRun]:
    """Run every task into ``config.db`` (created; it must not exist); the runs in task order.

    A participant whose simulation fails: with ``failures`` (a list), appended to it and left
    out, and the sweep goes on; without, raised (:class:`app.errors.WandError`) once the tasks
    before it are written.

    ``config.workers == 0`` with no scheduler: in this process, one task after the other (the
    serial reference). Otherwise on Dask: ``client`` (a ``distributed.Client`` already
    connected), else ``config.scheduler``, else a LocalCluster of ``config.workers``.
    """
    from tqdm import tqdm

    tasks = config.tasks()
    bar = tqdm(
        total=len(tasks),
        unit="participant",
        desc="sweep",
        file=sys.stderr,
        disable=not config.progress,
        dynamic_ncols=True,
    )
    runs: list[ParticipantRun] = []
    try:
        results = _results(config, tasks, bar.update, client)
        for _, result in _in_order(results, len(tasks)):
            if isinstance(result, TaskFailed):
                if failures is None:
                    raise WandError(result.message)
                failures.append(result)
                continue
            run, image = result
            merge_image(image, config.db)
            runs.append(run)
            if on_done is not None:
                on_done(len(runs), run)
    finally:
        bar.close()
    return runs


def _results(
    config: SweepConfig,
    tasks: list[tuple[StudyConfig, int]],
    tick: Callable[[], object],
    client: Any | None = None,
) -> Iterator[tuple[int, TaskResult]]:
    if client is not None:
        yield from _on(client, tasks, tick)
        return
    if config.workers == 0 and config.scheduler is None:
        for number, (study, index) in enumerate(tasks):
            result = _task(study, index)
            tick()
            yield number, result
        return
    from distributed import Client

    from app.sweep.cluster import local_cluster

    # A LocalCluster's workers keep their scratch files in a directory of this sweep's own
    # (distributed's default, /tmp/dask-scratch-space, is shared by every cluster on the
    # machine), removed when the cluster has closed.
    scratch = (
        None
        if config.scheduler is not None
        else tempfile.TemporaryDirectory(prefix="wand-sweep-dask-")
    )
    cluster = None if scratch is None else local_cluster(config.workers, Path(scratch.name))
    try:
        with Client(cluster if cluster is not None else config.scheduler) as own:
            yield from _on(own, tasks, tick)
    finally:
        if cluster is not None:
            cluster.close()
        if scratch is not None:
            scratch.cleanup()


def _on(
    client: Any, tasks: list[tuple[StudyConfig, int]], tick: Callable[[], object]
) -> Iterator[tuple[int, TaskResult]]:
    """Every task submitted to ``client``; (task number, result) as they finish."""
    from distributed import as_completed

    futures = {
        client.submit(_task, study, index, key=f"sweep-task-{number}", pure=False): number
        for number, (study, index) in enumerate(tasks)
    }
    for future in as_completed(futures):
        result = future.result()  # a worker's error is raised here
        number = futures.pop(future)
        future.release()
        tick()
        yield number, result


# ----------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sweep`` subcommand's options."""
    parser.add_argument("design", type=Path, help="study design file (TOML)")
    parser.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=VALUES",
        help=(
            "a varied key: targets=paper,translation or a session parameter such as "
            "wand_length=0.2:0.8:7 (START:STOP:N or A,B,...); repeat for more keys"
        ),
    )
    parser.add_argument("--participants", type=int, default=20, help="per combination")
    parser.add_argument("--seed", type=int, default=1, help="study seed")
    parser.add_argument(
        "--db", type=Path, default=Path("data/sweep.sqlite"), help="new study database (SQLite)"
    )
    parser.add_argument(
        "--scheduler", default=None, help="a running Dask scheduler, tcp://HOST:PORT"
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="LocalCluster worker processes (default: the CPUs; 0: no Dask, serially here)",
    )
    parser.add_argument("--robot", default="gen3", help="robot model (gen3, panda, ur5)")
    parser.add_argument("--control-period", type=float, default=DEFAULT_CONTROL_PERIOD_S, help="s")
    parser.add_argument(
        "--targets", type=int, default=None, help="targets per trial (default: the design's)"
    )
    parser.add_argument("--no-report", action="store_true", help="no sweep report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> SweepConfig:
    """Validated options; raises ValueError (DesignError, SweepError) with a message."""
    from robot.model import ROBOT_NAMES

    design = load_design(args.design)
    if not args.vary:
        raise SweepError("give at least one --vary KEY=VALUES")
    varies = tuple(parse_vary(v, design) for v in args.vary)
    if args.participants < 1:
        raise SweepError(f"--participants must be >= 1, got {args.participants}")
    if args.robot not in ROBOT_NAMES:
        raise SweepError(f"--robot must be one of {', '.join(ROBOT_NAMES)}, got {args.robot!r}")
    if not (math.isfinite(args.control_period) and 0 < args.control_period <= 0.02):
        raise SweepError(f"--control-period must be in (0, 0.02] s, got {args.control_period}")
    if args.targets is not None:
        design.with_target_count(args.targets)
    workers = (os.cpu_count() or 1) if args.workers is None else args.workers
    if workers < 0 or (workers == 0 and args.scheduler is not None):
        raise SweepError(f"--workers must be >= 1 (0: serially, without Dask), got {workers}")
    if args.scheduler is not None and not str(args.scheduler).startswith(("tcp://", "tls://")):
        raise SweepError(f"--scheduler must be tcp://HOST:PORT, got {args.scheduler!r}")
    db = Path(args.db)
    if db.exists():
        raise SweepError(f"--db {db} already exists; a sweep writes a new database")
    config = SweepConfig(
        design=design,
        varies=varies,
        participants=args.participants,
        seed=args.seed,
        db=db,
        robot=args.robot,
        control_period_s=args.control_period,
        n_targets=args.targets,
        workers=workers,
        scheduler=args.scheduler,
        progress=not args.no_progress,
    )
    for combination in config.combinations():  # every combination's configuration, now
        config.study(combination).session_config()
    return config


def run(args: argparse.Namespace) -> int:
    """Run the sweep, then its report. Exit 2 on bad arguments, 1 if a target was missed."""
    try:
        config = config_from_args(args)
        config.db.parent.mkdir(parents=True, exist_ok=True)
    except (ValueError, WandError) as exc:
        print(f"wand-teleop sweep: error: {exc}", file=sys.stderr)
        return 2
    combos = config.combinations()
    where = config.scheduler or (
        "this process" if config.workers == 0 else f"a LocalCluster of {config.workers} workers"
    )
    print(f"{len(combos)} combinations x {config.participants} participants on {where}", flush=True)
    started = time.perf_counter()
    failures: list[TaskFailed] = []
    try:
        runs = run_sweep(config, failures=failures)
    except WandError as exc:
        print(f"wand-teleop sweep: failed: {exc}", file=sys.stderr)
        return 1
    except _cluster_errors() as exc:
        # The cluster itself failed (a worker died on a task as often as distributed allows,
        # the scheduler went away, a disk filled): one line, not a traceback; what finished
        # is in the database.
        print(
            f"wand-teleop sweep: failed: {type(exc).__name__}: {exc}; the participants that "
            f"finished before it are in {config.db}",
            file=sys.stderr,
        )
        return 1
    for failed in failures:
        print(f"wand-teleop sweep: failed: {failed.message} (left out)", file=sys.stderr)
    if not runs:
        print(
            "wand-teleop sweep: no simulated participant finished: no database, no report",
            file=sys.stderr,
        )
        return 1
    reached = sum(r.targets_reached for r in runs)
    total = sum(r.targets_total for r in runs)
    print(
        f"targets reached: {reached}/{total}; wall time {time.perf_counter() - started:.1f} s; "
        f"database {config.db}"
    )
    if not args.no_report:
        from app.sweep.report import write_sweep_report

        out = write_sweep_report(
            config.db, progress=config.progress, failures=[f.message for f in failures]
        )
        print(f"sweep report {out}")
    if failures:
        print(
            f"{len(failures)} of {len(runs) + len(failures)} simulated participants failed and are "
            "left out (listed above and at the top of the report)",
            file=sys.stderr,
        )
    return 0 if reached == total and not failures else 1


def _cluster_errors() -> tuple[type[BaseException], ...]:
    """What a sweep's cluster raises when it, rather than a simulation, fails: distributed's
    ``KilledWorker`` (a task's worker died ``allowed-failures`` + 1 times) and ``OSError``
    (``CommClosedError``, a scheduler out of reach, ``TimeoutError``, a full disk)."""
    try:
        from distributed import KilledWorker
    except ImportError:  # no Dask: only a serial sweep ran
        return (OSError,)
    return (KilledWorker, OSError)
