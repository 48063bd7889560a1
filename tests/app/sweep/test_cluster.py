"""``app.sweep.cluster``: the sweep's workers close without the traceback of their last
heartbeat, and still report a heartbeat that fails while they run.

A real scheduler and worker in this process, on loopback. The scheduler answers heartbeats
late, so one is still waiting when the worker closes: the race a loaded machine runs into at
the end of a sweep (dask/distributed#7105), made certain.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from distributed import Scheduler, Worker

from app.sweep.cluster import HEARTBEAT_FAILED, QuietClose

pytestmark = pytest.mark.timeout(120)


class Records(logging.Handler):
    """What reaches distributed.worker's handlers (its filters have run)."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[tuple[str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append((record.levelname, record.getMessage()))


async def _heartbeats(
    plugins: tuple[QuietClose, ...], answer: Callable[..., Awaitable[Any]]
) -> list[tuple[str, str]]:
    """A worker whose heartbeats ``answer`` handles: one while it runs, one still waiting when
    the worker closes. Returns distributed.worker's ERROR and WARNING records."""
    logger = logging.getLogger("distributed.worker")
    records = Records()
    logger.addHandler(records)
    try:
        async with Scheduler(
            host="127.0.0.1", port=0, dashboard=False, dashboard_address=None
        ) as s:
            worker = await Worker(s.address, host="127.0.0.1", dashboard=False, plugins=plugins)
            worker.periodic_callbacks["heartbeat"].stop()  # only the heartbeats sent here
            original = s.handlers["heartbeat_worker"]

            async def handler(*args: Any, **kwargs: Any) -> Any:
                await answer()
                return original(*args, **kwargs)

            s.handlers["heartbeat_worker"] = handler
            await worker.heartbeat()  # while running
            late = asyncio.create_task(worker.heartbeat())
            await asyncio.sleep(0.2)  # sent, its answer not yet back
            await worker.close()
            await late
    finally:
        logger.removeHandler(records)
        for plugin in plugins:
            if plugin.filter is not None:
                logger.removeFilter(plugin.filter)
    return [(level, m) for level, m in records.messages if level in ("ERROR", "WARNING")]


async def _late() -> None:
    await asyncio.sleep(1.0)


def test_a_heartbeat_waiting_when_the_worker_closes_is_not_reported() -> None:
    without = asyncio.run(_heartbeats((), _late))
    assert without == [("ERROR", HEARTBEAT_FAILED)], (
        "the race QuietClose is for no longer happens; distributed may have fixed it (#6543)"
    )
    assert asyncio.run(_heartbeats((QuietClose(),), _late)) == []


def test_a_heartbeat_that_fails_while_the_worker_runs_is_still_reported() -> None:
    calls = 0

    async def unreachable_once_then_late() -> None:
        nonlocal calls
        calls += 1
        if calls == 1:
            raise OSError("scheduler unreachable")
        await _late()

    messages = asyncio.run(_heartbeats((QuietClose(),), unreachable_once_then_late))
    assert messages == [("ERROR", HEARTBEAT_FAILED)]  # the running worker's, not the closing one's
