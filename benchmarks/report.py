"""Benchmark: the report's metrics against merely reading the samples, same run, same file.

Builds (once, cached under /tmp/wand_teleop_bench/) a synthetic study of realistic size:
20 participants x 14 trials x 30 targets (about 5 s each) at 100 Hz, about 4 million samples;
and a 1 kHz study of 2 participants (the same number of rows, ten times as dense) to show that
memory follows the longest trial, not the study. Each phase runs in a fresh Python process so
its peak resident memory (``resource.getrusage`` maxrss) is its own:

* ``read``: every trial's samples read with the analysis's own query, into numpy arrays;
* ``scan``: ``SELECT * FROM samples`` over the whole table, rows fetched and dropped;
* ``metrics``: :func:`app.analysis.report.analyse` (read + every metric + aggregation);
* ``report``: the same plus the figures, CSV and HTML.

``read`` and ``metrics`` alternate ``--repeat`` times (best time and its peak kept), since the
machine may be shared. Goal: ``metrics`` within 3x of ``read``.
Usage: ``python benchmarks/report.py [--rebuild] [--repeat N]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CACHE = Path("/tmp/wand_teleop_bench")
PHASES = ("read", "scan", "metrics", "report")
STUDIES = {
    "100 Hz, 20 participants": ("study_100hz_20p.sqlite", 20, 100.0),
    "1 kHz, 2 participants": ("study_1khz_2p.sqlite", 2, 1000.0),
}


def build(path: Path, participants: int, rate_hz: float) -> None:
    from app.analysis.synthetic import write_synthetic_study

    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".partial")
    for suffix in ("", "-wal", "-shm"):
        Path(f"{partial}{suffix}").unlink(missing_ok=True)
    start = time.perf_counter()
    study = write_synthetic_study(
        partial,
        participants=participants,
        sample_rate_hz=rate_hz,
        seed=1,
        bulk_samples=True,
        progress=True,
    )
    with sqlite3.connect(partial) as conn:
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    partial.rename(path)
    for suffix in ("-wal", "-shm"):
        Path(f"{partial}{suffix}").unlink(missing_ok=True)
    print(
        f"built {path} ({study.n_samples} samples) in {time.perf_counter() - start:.0f} s",
        file=sys.stderr,
    )


def phase(name: str, db: Path) -> dict[str, float]:
    """Run one phase in this process; its wall time and this process's peak RSS."""
    from app.analysis.data import load_trials, open_study, read_trial_array
    from app.analysis.report import analyse, write_report

    conn = open_study(db)
    start = time.perf_counter()
    rows = 0
    if name == "read":
        for trial in load_trials(conn):
            rows += len(read_trial_array(conn, trial.trial_id))
    elif name == "scan":
        cursor = conn.execute("SELECT * FROM samples")
        while chunk := cursor.fetchmany(20000):
            rows += len(chunk)
    elif name == "metrics":
        rows = analyse(conn, db, progress=False).n_samples
    elif name == "report":
        analysis = analyse(conn, db, progress=False)
        rows = analysis.n_samples
        with tempfile.TemporaryDirectory() as out:
            write_report(analysis, Path(out))
    else:
        raise SystemExit(f"unknown phase {name}")
    seconds = time.perf_counter() - start
    conn.close()
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"seconds": seconds, "rows": rows, "peak_mib": peak_mib}


def run_phase(name: str, db: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--phase", name, "--db", str(db)],
        check=True,
        capture_output=True,
        text=True,
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rebuild", action="store_true", help="rebuild the cached databases")
    parser.add_argument(
        "--repeat", type=int, default=2, help="runs of read and metrics (best kept)"
    )
    parser.add_argument("--phase", help=argparse.SUPPRESS)
    parser.add_argument("--db", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.phase:
        print(json.dumps(phase(args.phase, args.db)))
        return 0
    header = (
        f"{'study':<24} {'phase':<8} {'rows':>10} {'time (s)':>9} {'peak RSS (MiB)':>15} "
        f"{'x read':>7}"
    )
    lines = [header, "-" * len(header)]
    verdicts = []
    for label, (filename, participants, rate) in STUDIES.items():
        db = CACHE / filename
        if args.rebuild or not db.is_file():
            build(db, participants, rate)
        # The machine is shared: read and metrics alternate ``--repeat`` times, best of each.
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in PHASES}
        for _ in range(args.repeat):
            for name in ("read", "metrics"):
                runs[name].append(run_phase(name, db))
        for name in ("scan", "report"):
            runs[name].append(run_phase(name, db))
        results = {name: min(runs[name], key=lambda r: r["seconds"]) for name in PHASES}
        base = results["read"]["seconds"]
        for name, r in results.items():
            lines.append(
                f"{label:<24} {name:<8} {int(r['rows']):>10} {r['seconds']:>9.2f} "
                f"{r['peak_mib']:>15.0f} {r['seconds'] / base:>7.2f}"
            )
        ratio = results["metrics"]["seconds"] / base
        verdicts.append(f"{label}: metrics / read = {ratio:.2f} ({'ok' if ratio <= 3 else 'SLOW'})")
    print("\n".join(lines))
    print("goal: metrics within 3x of read")
    print("\n".join(verdicts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
