"""serve's flags that are wrong before anything starts: one line, exit status 2, nothing
bound and no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main


@pytest.mark.parametrize("port", ["99999", "0", "-1", "http"])
def test_a_port_outside_1_to_65535_is_refused(
    port: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """99999 was bound as 34463 (modulo 65536) while serve printed :99999 in every URL."""
    db = tmp_path / "s.sqlite"
    with pytest.raises(SystemExit) as exit_:
        main(["serve", "--port", port, "--db", str(db)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert f"--port takes a number 1..65535, got {port}" in err and "Traceback" not in err
    assert not db.exists()


@pytest.mark.parametrize("content", [None, ""])
def test_a_missing_or_empty_token_file_is_one_line_and_exit_2(
    content: str | None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    token_file = tmp_path / "console.token"
    if content is not None:
        token_file.write_text(content)
    code = main(["serve", "--token-file", str(token_file), "--db", str(tmp_path / "s.sqlite")])
    assert code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    why = "cannot read the token file" if content is None else "is empty"
    assert len(lines) == 1 and lines[0].startswith("wand-teleop serve: ") and why in lines[0]
