"""Benchmark: ``report`` against reading the same samples table with connectorx, same run, file.

Studies (cached under /tmp/wand_teleop_bench/): the 20-participant simulated study of
``benchmarks/fidelity.py`` (``simulate --participants 20 --seed 1``, 100 Hz; used when it exists,
or ``--db FILE``), a synthetic study of 20 participants x 14 trials x 30 targets at 100 Hz, and
a 1 kHz synthetic study of 2 participants (as many rows, ten times as dense: memory follows the
longest trial, not the study). Each phase runs in a fresh Python process so its peak resident
memory (``resource.getrusage`` maxrss) is its own:

* ``cx``: ``SELECT * FROM samples`` into an Arrow table with connectorx (the baseline);
* ``cx-cols``: the same for the columns the report reads, in one query;
* ``sqlite3``: every trial's samples through Python's ``sqlite3`` (the reader before connectorx);
* ``metrics``: :func:`app.analysis.report.analyse` (read + every metric + aggregation);
* ``report``: the same plus the figures, CSV and HTML (what ``wand-teleop report`` does).

``cx`` and ``report`` alternate ``--repeat`` times (best time and its peak kept), since the
machine may be shared. Goal: ``report`` within 2x of ``cx``. The table also gives the study
file's bytes per sample (file size / samples).
Usage: ``python benchmarks/report.py [--rebuild] [--repeat N] [--db FILE] [--only LABEL]``.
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
from urllib.parse import quote

CACHE = Path("/tmp/wand_teleop_bench")
PHASES = ("cx", "cx-cols", "sqlite3", "metrics", "report")
SIMULATED = "simulated, 20 participants"
STUDIES = {
    SIMULATED: ("fidelity_20p_30t_seed1.sqlite", 20, 100.0),
    "synthetic 100 Hz, 20 p.": ("study_100hz_20p.sqlite", 20, 100.0),
    "synthetic 1 kHz, 2 p.": ("study_1khz_2p.sqlite", 2, 1000.0),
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
    import connectorx

    from app.analysis.data import SAMPLE_COLUMNS, load_trials, open_study, read_trial_array
    from app.analysis.report import analyse, write_report

    conn = open_study(db)
    uri = "sqlite://" + quote(str(db.resolve()))
    start = time.perf_counter()
    rows = 0
    if name == "cx":
        rows = connectorx.read_sql(uri, "SELECT * FROM samples", return_type="arrow").num_rows
    elif name == "cx-cols":
        sql = f"SELECT {', '.join(SAMPLE_COLUMNS)} FROM samples"
        rows = connectorx.read_sql(uri, sql, return_type="arrow").num_rows
    elif name == "sqlite3":
        for trial in load_trials(conn):
            rows += len(read_trial_array(conn, trial.trial_id))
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
    parser.add_argument("--rebuild", action="store_true", help="rebuild the synthetic databases")
    parser.add_argument("--repeat", type=int, default=2, help="runs of cx and report (best kept)")
    parser.add_argument("--db", type=Path, help="the simulated 20-participant study to use")
    parser.add_argument("--only", help="run only the study whose label starts with this")
    parser.add_argument(
        "--skip-sqlite3", action="store_true", help="leave out the slow sqlite3 phase"
    )
    parser.add_argument("--phase", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.phase:
        print(json.dumps(phase(args.phase, args.db)))
        return 0
    header = (
        f"{'study':<27} {'phase':<8} {'rows':>10} {'B/sample':>8} {'time (s)':>9} "
        f"{'peak RSS (MiB)':>15} {'x cx':>6}"
    )
    lines = [header, "-" * len(header)]
    verdicts = []
    for label, (filename, participants, rate) in STUDIES.items():
        if args.only and not label.startswith(args.only):
            continue
        db = CACHE / filename
        if label == SIMULATED:
            db = args.db or db
            if not db.is_file():
                print(f"{label}: no study at {db} (run benchmarks/fidelity.py)", file=sys.stderr)
                continue
        elif args.rebuild or not db.is_file():
            build(db, participants, rate)
        per_sample = db.stat().st_size
        # The machine is shared: cx and report alternate ``--repeat`` times, best of each.
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in PHASES}
        for _ in range(args.repeat):
            for name in ("cx", "report"):
                runs[name].append(run_phase(name, db))
        for name in ("cx-cols", "metrics", *(() if args.skip_sqlite3 else ("sqlite3",))):
            runs[name].append(run_phase(name, db))
        results = {name: min(r, key=lambda x: x["seconds"]) for name, r in runs.items() if r}
        base = results["cx"]["seconds"]
        for name, r in results.items():
            lines.append(
                f"{label:<27} {name:<8} {int(r['rows']):>10} "
                f"{per_sample / max(r['rows'], 1):>8.0f} {r['seconds']:>9.2f} "
                f"{r['peak_mib']:>15.0f} {r['seconds'] / base:>6.2f}"
            )
        ratio = results["report"]["seconds"] / base
        verdicts.append(f"{label}: report / cx = {ratio:.2f} ({'ok' if ratio <= 2 else 'SLOW'})")
    print("\n".join(lines))
    print("goal: report within 2x of the connectorx read (cx) of the same file, same run")
    print("\n".join(verdicts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
