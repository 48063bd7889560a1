"""robot.native: the compiled build runs only when it is fresh, and gives the source's results."""

from __future__ import annotations

import importlib.machinery
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from robot import native

REPO = Path(__file__).resolve().parent.parent.parent
EXT = importlib.machinery.EXTENSION_SUFFIXES[0]


def _tree(tmp_path: Path, source_age_s: float | None) -> Path:
    """robot/servo.py, and (unless ``source_age_s`` is None) its extension and the group library
    built ``source_age_s`` seconds after the source was written (negative: before)."""
    (tmp_path / "robot").mkdir()
    src = tmp_path / "robot" / "servo.py"
    src.write_text("x = 1\n")
    os.utime(src, (1_000_000.0, 1_000_000.0))
    if source_age_s is not None:
        for built in (tmp_path / "robot" / f"servo{EXT}", tmp_path / f"{native.GROUP}__mypyc{EXT}"):
            built.write_bytes(b"")
            os.utime(built, (1_000_000.0 + source_age_s, 1_000_000.0 + source_age_s))
    return tmp_path


@pytest.mark.parametrize(
    ("source_age_s", "state"),
    [
        (None, "not compiled"),
        (60.0, "compiled"),  # built after the source
        (-1.0, "compiled"),  # a wheel unpacked the source a moment after its extension
        (-60.0, "stale"),  # edited (or checked out) after the build
    ],
)
def test_the_build_state_follows_the_files(
    tmp_path: Path, source_age_s: float | None, state: str
) -> None:
    root = _tree(tmp_path, source_age_s)
    got, stale = native.build_state(("robot.servo",), root)
    assert got == state
    assert stale == (["robot.servo"] if state == "stale" else [])


def test_the_source_finder_takes_the_py_file_over_the_extension(tmp_path: Path) -> None:
    root = _tree(tmp_path, 60.0)
    spec = native._SourceFinder(["robot.servo"]).find_spec("robot.servo", [str(root / "robot")])
    assert spec is not None and spec.origin == str(root / "robot" / "servo.py")
    assert native._SourceFinder(["robot.servo"]).find_spec("robot.sim", [str(root)]) is None


def _run(code: str, pure: bool) -> str:
    env = {**os.environ, native.PURE_ENV: "1" if pure else "0"}
    out = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    return out.stdout.strip().splitlines()[-1]


WHICH = """
    import app.session, robot.servo, robot.native as n
    print(n.running(), robot.servo.__file__, app.session.__file__, sep="|")
"""


def test_the_environment_variable_runs_the_sources() -> None:
    mode, servo, session = _run(WHICH, pure=True).split("|")
    assert mode.startswith("source") and servo.endswith("servo.py")
    assert session.endswith("session.py")


def test_ci_runs_the_compiled_build() -> None:
    # What a user runs after `make`: checked under CI, where the build must not be missing.
    state, stale = native.build_state()
    if os.environ.get("CI") != "true" and state != "compiled":
        pytest.skip(f"this checkout is {state} ({stale}); `make build` compiles it")
    mode, servo, session = _run(WHICH, pure=False).split("|")
    assert mode == "compiled", mode
    assert servo.endswith(EXT) and session.endswith(EXT)


STUDY = """
    import json, tempfile
    from pathlib import Path
    from app.simulate import StudyConfig, simulate_participant
    with tempfile.TemporaryDirectory() as tmp:
        config = StudyConfig(participants=1, seed=1, db=Path(tmp) / "s.sqlite", robot="gen3",
                             control_period_s=0.01, sample_rate_hz=100.0, n_targets=4, jobs=1,
                             progress=False)
        run = simulate_participant(config, 0, config.db)
    print(json.dumps([[r.mode.value, r.trial_number, r.target_index, r.time_s]
                      for r in run.results]))
"""


def test_the_build_and_the_sources_run_the_same_study() -> None:
    if native.build_state()[0] != "compiled":
        pytest.skip("nothing compiled to compare with")  # CI fails in the test above instead
    compiled = json.loads(_run(STUDY, pure=False))
    source = json.loads(_run(STUDY, pure=True))
    assert len(compiled) == len(source) == 4 * 14
    for a, b in zip(compiled, source, strict=True):
        assert a[:3] == b[:3]
        # The kernel rounds differently from LAPACK in the last bits; the time to a target may
        # move by a control tick at most.
        assert a[3] == pytest.approx(b[3], abs=0.0101)
