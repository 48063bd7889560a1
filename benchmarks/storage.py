"""Sample-insert throughput of app.data.storage.Recorder against raw sqlite3, in the same run.

    .venv/bin/python benchmarks/storage.py [--rows N]

Baseline: the same rows, already as tuples, inserted with ``executemany`` into a fresh file with
the same schema and PRAGMAs, one transaction per 2000 rows. Recorder: ``Recorder.sample`` called
once per row with numpy arrays (as the control loop does), then ``flush``. The ``loop`` row is the
time the caller spends inside ``sample`` only (what the control loop pays). Reading:
``Store.iter_samples`` (numpy columns, q decoded) against iterating a raw cursor.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from app.data.storage import _INSERT_SAMPLE, Recorder, Store, _connect


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=300_000)
    args = parser.parse_args()
    n = args.rows
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(n, 3, 7))
    qs = rng.normal(size=(n, 7))
    t = np.arange(n) * 0.01

    with tempfile.TemporaryDirectory() as tmp:
        # Baseline: raw executemany of prepared tuples.
        rows = [
            (1, float(t[i]), 0, 1, "wand", *poses[i].ravel().tolist(), qs[i].tobytes())
            for i in range(n)
        ]
        conn = _connect(Path(tmp) / "raw.db")
        start = time.perf_counter()
        for i in range(0, n, 2000):
            conn.execute("BEGIN")
            conn.executemany(_INSERT_SAMPLE, rows[i : i + 2000])
            conn.execute("COMMIT")
        raw_s = time.perf_counter() - start
        conn.close()

        recorder = Recorder(Path(tmp) / "rec.db")
        pid = recorder.ensure_participant("bench", 0, simulated=True)
        sid = recorder.create_session(pid, "gen3", 0.45, 0.01, 100.0)
        trial = recorder.start_trial(sid, "wand", 1, True, 0.0)
        recorder.flush()
        start = time.perf_counter()
        for i in range(n):
            pose = poses[i]
            recorder.sample(trial, t[i], 0, True, "wand", pose[0], pose[1], pose[2], qs[i])
        loop_s = time.perf_counter() - start
        recorder.flush()
        rec_s = time.perf_counter() - start
        recorder.close()

        # Reading: iter_samples (decoded numpy columns) against a raw cursor over the rows.
        conn = _connect(Path(tmp) / "rec.db")
        start = time.perf_counter()
        count = sum(1 for _ in conn.execute("SELECT * FROM samples ORDER BY trial_id, t"))
        raw_read_s = time.perf_counter() - start
        conn.close()
        assert count == n
        with Store(Path(tmp) / "rec.db") as store:
            start = time.perf_counter()
            count = sum(len(chunk["t"]) for chunk in store.iter_samples(chunk_rows=100_000))
            read_s = time.perf_counter() - start
        assert count == n

    print(f"{'what':<40} {'rows':>9} {'seconds':>8} {'rows/s':>10} {'vs raw':>7}")
    for name, seconds, baseline in (
        ("write: raw sqlite3 executemany (base)", raw_s, raw_s),
        ("write: Recorder.sample + flush", rec_s, raw_s),
        ("write: Recorder.sample calls only", loop_s, raw_s),
        ("read: raw cursor iteration (base)", raw_read_s, raw_read_s),
        ("read: Store.iter_samples (numpy)", read_s, raw_read_s),
    ):
        print(f"{name:<40} {n:>9} {seconds:>8.3f} {n / seconds:>10.0f} {baseline / seconds:>7.2f}")


if __name__ == "__main__":
    main()
