"""The API answers as its OpenAPI schema says: a bounded schemathesis run against a real
``serve --token`` (every check, every phase; ``schemathesis.toml`` beside this file holds the
one documented exception), which must find no server error and no schema mismatch."""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

pytestmark = pytest.mark.e2e

CONFIG = Path(__file__).with_name("schemathesis.toml")
#: Examples per operation and phase: about 1500 requests over the 15 operations, ~10 s.
MAX_EXAMPLES = 80


def test_a_bounded_schemathesis_run_finds_no_server_error_and_no_mismatch(
    serve_factory: Callable[..., Any], tmp_path: Path
) -> None:
    serve = serve_factory("--token")
    command = [
        sys.executable,
        "-m",
        "schemathesis.cli",
        "--no-color",
        "--config-file",
        str(CONFIG),
        "run",
        f"{serve.api_url}/openapi.json",
        "--header",
        f"Authorization: Bearer {serve.token}",
        "--checks",
        "all",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        "12",
        "--continue-on-failure",
        "--report-dir",
        str(tmp_path / "report"),
    ]
    # In tmp_path: schemathesis keeps a cache in its working directory.
    run = subprocess.run(
        command, capture_output=True, text=True, timeout=540, check=False, cwd=tmp_path
    )
    output = run.stdout + run.stderr
    assert run.returncode == 0, output[-6000:]
    selected = re.search(r"Selected: (\d+)/(\d+)", output)
    tested = re.search(r"Tested: (\d+)", output)
    cases = re.search(r"(\d+) generated, (\d+) passed", output)
    assert selected and tested and cases, output[-3000:]
    # Every operation but the fault drill (disabled in schemathesis.toml) was tried.
    assert int(tested.group(1)) == int(selected.group(1)) == int(selected.group(2)) - 1 >= 15
    assert int(cases.group(1)) == int(cases.group(2)) >= 15 * 10, cases.group(0)
    # The run went through the checks as a client with the token, and left serve running.
    assert httpx.get(f"{serve.api_url}/api/state", headers=serve.auth).status_code == 200
    assert serve.process.poll() is None, serve.output()
