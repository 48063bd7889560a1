"""serve's process setup: the one-CPU pinning of its threads and their CPU priority (in a child
process, so that the test process itself is neither pinned nor reprioritised)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import textwrap

import pytest

from app.console.server import ANY_CPU, _cpu, _nice, close_all, tablet_host
from tests.conftest import require


@pytest.fixture(autouse=True)
def _two_cpus() -> None:
    """Pinning and priorities need CPUs to choose from: skipped without, failed under CI (it
    was a plain skip, which CI passed)."""
    require(
        hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2,
        "needs sched_setaffinity and at least two CPUs to choose from",
    )


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_pinning_puts_this_thread_and_later_threads_on_the_last_cpu() -> None:
    allowed = sorted(os.sched_getaffinity(0))
    out = _run(
        """
        import os, threading
        from app.console.server import pin_to_one_cpu
        cpu = pin_to_one_cpu(None)
        seen = []
        t = threading.Thread(target=lambda: seen.append(sorted(os.sched_getaffinity(0))))
        t.start(); t.join()
        print(cpu, sorted(os.sched_getaffinity(0)), seen[0])
        """
    )
    assert out.returncode == 0, out.stderr
    last = allowed[-1]
    assert out.stdout.split(maxsplit=1) == [str(last), f"[{last}] [{last}]\n"]


def test_a_cpu_the_process_may_not_use_is_refused() -> None:
    out = _run(
        """
        from app.console.server import pin_to_one_cpu
        pin_to_one_cpu(10_000)
        """
    )
    assert out.returncode != 0 and "CPU 10000 is not available" in out.stderr


def test_cpu_flag_parses_numbers_and_any() -> None:
    assert _cpu("any") == ANY_CPU and _cpu("1") == 1
    with pytest.raises(argparse.ArgumentTypeError, match=r"CPU number or 'any'"):
        _cpu("last")


def test_priority_is_raised_for_this_thread_and_later_threads_or_left_alone() -> None:
    # Raising the priority needs CAP_SYS_NICE: with it, the thread and those it starts later
    # run at the new nice value; without it, the call says so (None) and nothing changes.
    out = _run(
        """
        import os, threading
        from app.console.server import raise_priority
        before = os.getpriority(os.PRIO_PROCESS, 0)
        got = raise_priority(-5)
        seen = []
        t = threading.Thread(target=lambda: seen.append(os.getpriority(os.PRIO_PROCESS, 0)))
        t.start(); t.join()
        print(before, got, os.getpriority(os.PRIO_PROCESS, 0), seen[0])
        """
    )
    assert out.returncode == 0, out.stderr
    before, got, now, thread = out.stdout.split()
    if got == "None":
        assert now == thread == before
    else:
        assert got == now == thread == "-5"


def test_nice_flag_parses_the_range_and_none() -> None:
    assert _nice("none") is None and _nice("-10") == -10 and _nice("19") == 19
    for bad in ("-21", "20", "high"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"-20\.\.19 or 'none'"):
            _nice(bad)


def test_the_tablet_link_names_an_address_another_device_can_reach() -> None:
    import socket

    assert tablet_host("192.168.1.20") == "192.168.1.20"
    assert tablet_host("0.0.0.0") == socket.gethostname()
    assert tablet_host("0.0.0.0", ["lab-pc.local"]) == "lab-pc.local"
    assert tablet_host("192.168.1.20", ["lab-pc.local"]) == "lab-pc.local"
    # On loopback no tablet can reach it (the panel says so): no other name is invented.
    assert tablet_host("127.0.0.1", ["lab-pc.local"]) == "127.0.0.1"


def test_lowering_a_threads_priority_touches_that_thread_alone_and_never_raises_one() -> None:
    out = _run(
        """
        import os, threading
        from app.console.server import lower_priority
        base = os.getpriority(os.PRIO_PROCESS, 0)
        go = threading.Event()
        seen = {}
        def work(name):
            go.wait()
            seen[name] = os.getpriority(os.PRIO_PROCESS, 0)
        threads = [threading.Thread(target=work, args=(n,)) for n in ("a", "b", "c")]
        for t in threads:
            t.start()
        os.setpriority(os.PRIO_PROCESS, threads[2].native_id, base + 9)  # already lower
        got = lower_priority(threads, base + 5)
        go.set()
        for t in threads:
            t.join()
        print(base, got, os.getpriority(os.PRIO_PROCESS, 0), seen["a"], seen["b"], seen["c"])
        """
    )
    assert out.returncode == 0, out.stderr
    base, got, caller, a, b, c = (int(x) for x in out.stdout.split())
    assert caller == base, "the calling thread keeps its priority"
    assert a == b == base + 5
    assert c == base + 9, "a thread already below is not raised"
    assert got == base + 9


def test_the_view_threads_are_the_ones_viser_started() -> None:
    out = _run(
        """
        import threading
        from app.console.relay import PrivateViser
        before = set(threading.enumerate())
        view = PrivateViser()
        print("threads", len(view.threads),
              all(t.is_alive() and t not in before for t in view.threads),
              threading.main_thread() in view.threads)
        view.stop()
        """
    )
    assert out.returncode == 0, out.stderr
    (line,) = [x for x in out.stdout.splitlines() if x.startswith("threads ")]
    count, new_and_alive, has_main = line.split()[1:]
    assert int(count) >= 1 and new_and_alive == "True" and has_main == "False"


def test_shutdown_runs_every_step_whatever_an_earlier_one_raised(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """A view that fails to stop must not leave the arm unstopped and the database open: every
    step runs, the first failure is raised after them, the others are said."""
    done: list[str] = []

    def view_stop() -> None:
        done.append("view")
        raise RuntimeError("viser would not stop")

    def tracker_close() -> None:
        done.append("tracker")
        raise OSError("socket already closed")

    with pytest.raises(RuntimeError, match="viser would not stop"):
        close_all(view_stop, None, tracker_close, lambda: done.append("runtime (the arm)"))
    assert done == ["view", "tracker", "runtime (the arm)"]
    assert "socket already closed" in capsys.readouterr().err
