"""The sweep's own Dask cluster: :func:`local_cluster`, and :class:`QuietClose`, which keeps a
normal shutdown of that cluster free of tracebacks.

Imported only when a sweep runs on Dask (``distributed`` is imported with this module).
"""

from __future__ import annotations

import logging
import weakref
from pathlib import Path
from typing import Any

import dask
from distributed import LocalCluster, WorkerPlugin

#: What distributed's worker logs, at ERROR with the traceback, when its heartbeat to the
#: scheduler fails (``distributed.worker.Worker.heartbeat``).
HEARTBEAT_FAILED = "Failed to communicate with scheduler during heartbeat."

#: ``distributed.core.Status`` names of a worker on its way out.
CLOSING = frozenset({"closing", "closing_gracefully", "closed"})


def local_cluster(workers: int, scratch: Path | None = None) -> LocalCluster:
    """A ``distributed.LocalCluster`` of ``workers`` processes of one thread, on 127.0.0.1,
    keeping their scratch files under ``scratch`` (None: distributed's default directory).

    No dashboard (and no bokeh). distributed's scheduler always runs an HTTP server; with no
    routes it serves nothing, on a free loopback port rather than 8787 (which another cluster
    on the machine may hold). Every worker carries :class:`QuietClose`. Close a client of it
    first, then the cluster (:func:`app.sweep.run.run_sweep` does): the cluster retires the
    workers, closes their nannies and then its scheduler.
    """
    with dask.config.set(
        {"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}
    ):
        return LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            scheduler_port=0,
            dashboard_address=None,
            worker_dashboard_address=None,
            silence_logs=logging.ERROR,
            scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
            plugins=(QuietClose(),),
            local_directory=None if scratch is None else str(scratch),
        )


class QuietClose(WorkerPlugin):
    """A worker that is closing does not log its last heartbeat's failure.

    ``Worker.close`` stops the heartbeat's timer, not a heartbeat already sent, then closes the
    worker's connections: a heartbeat still waiting for the scheduler's answer fails with
    ``CommClosedError`` and the worker logs :data:`HEARTBEAT_FAILED` with that traceback at
    ERROR, on a normal shutdown. The answer is late, and the window open, on a loaded machine
    (dask/distributed#7105; "Don't heartbeat while Worker is closing", #6543, is not merged).
    distributed does not act on a failed heartbeat (#7163: the scheduler's stream, not the
    heartbeat, tells a worker that its scheduler is gone), so that record says nothing about
    the sweep. This drops that one message, only while its worker is closing: a heartbeat that
    fails on a running worker, a task's error ("Compute Failed") and all else distributed logs
    are reported as before.
    """

    name = "wand-teleop-quiet-close"
    idempotent = True

    def __init__(self) -> None:
        self.filter: ClosingHeartbeatFilter | None = None

    def setup(self, worker: Any) -> None:
        # No teardown: Worker.close tears its plugins down before it closes the connections,
        # which is when the heartbeat fails. The filter leaves the logger with its worker.
        self.filter = ClosingHeartbeatFilter(worker)
        logging.getLogger("distributed.worker").addFilter(self.filter)


class ClosingHeartbeatFilter(logging.Filter):
    """Drops :data:`HEARTBEAT_FAILED` while ``worker`` (anything with distributed's ``status``)
    is closing; passes every other record.

    For a process of one worker, as :func:`local_cluster` runs them: the record does not say
    which worker logged it. A heartbeat holds its worker, so a worker that has been collected
    logged nothing; its filter then removes itself from the logger.
    """

    def __init__(self, worker: Any, logger: str = "distributed.worker") -> None:
        super().__init__()
        self._logger = logger
        self._worker = weakref.ref(worker, self._forget)

    def _forget(self, _: object) -> None:
        logging.getLogger(self._logger).removeFilter(self)

    def filter(self, record: logging.LogRecord) -> bool:
        if record.getMessage() != HEARTBEAT_FAILED:
            return True
        worker = self._worker()
        if worker is None:
            return True
        return getattr(worker.status, "name", str(worker.status)) not in CLOSING
