"""The one label rule, markdown that shows text as typed, and spreadsheet-safe cells."""

from __future__ import annotations

import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.data.text import (
    LABEL_PATTERN,
    check_label,
    markdown_literal,
    neutralise_cell,
    neutralise_frame,
)
from app.errors import InvalidLabel


@pytest.mark.parametrize("label", ["P01", "p.7", "A-b_c", "7", "x" * 64])
def test_ordinary_labels_pass(label: str) -> None:
    assert check_label(label) == label


@pytest.mark.parametrize(
    "label",
    [
        "",
        "x" * 65,
        "<iframe srcdoc='<script>alert(1)</script>'>",
        "<style>button{display:none!important}</style>",
        "=HYPERLINK(1)",
        "-P01",
        "+1",
        "@x",
        ".hidden",
        "P 01",
        "P01\n",
        "Pé",
    ],
)
def test_hostile_or_odd_labels_are_refused_with_a_message(label: str) -> None:
    with pytest.raises(InvalidLabel, match="letters, digits"):
        check_label(label)


def test_the_api_states_the_same_rule() -> None:
    from app.console.api import ParticipantIn, QuestionnaireIn

    for model, field in ((ParticipantIn, "label"), (QuestionnaireIn, "participant")):
        schema = model.model_json_schema()["properties"][field]
        assert schema["pattern"] == LABEL_PATTERN and schema["maxLength"] == 64


@given(st.text(max_size=200))
def test_markdown_literal_leaves_no_markup(text: str) -> None:
    shown = markdown_literal(text)
    assert "<" not in shown and ">" not in shown and "\n" not in shown
    # Every markdown character is escaped, so nothing can turn into a link, emphasis or code.
    for i, c in enumerate(shown):
        if c in "*_`[]()#!|~":
            assert i > 0 and shown[i - 1] == "\\", (text, shown)


def test_markdown_literal_of_the_issue_labels() -> None:
    assert markdown_literal('<iframe srcdoc="<script>x</script>">') == (
        "&lt;iframe srcdoc=&quot;&lt;script&gt;x&lt;/script&gt;&quot;&gt;"
    )
    assert markdown_literal("P_01 **bold**") == "P\\_01 \\*\\*bold\\*\\*"


def test_cells_and_frames_are_neutralised_but_numbers_are_not() -> None:
    assert neutralise_cell("=1+1") == "'=1+1"
    assert neutralise_cell("P01") == "P01"
    assert neutralise_cell(-0.5) == -0.5
    frame = pd.DataFrame({"label": ["=cmd|' /C calc'!A0", "P01", None], "x": [-1.0, 2.0, 3.0]})
    out = neutralise_frame(frame)
    assert out["label"].tolist()[:2] == ["'=cmd|' /C calc'!A0", "P01"]
    assert out["x"].tolist() == [-1.0, 2.0, 3.0]
    assert frame["label"][0].startswith("="), "the input frame is left as it was"
    assert neutralise_frame(pd.DataFrame({"x": [1]})).columns.tolist() == ["x"]
