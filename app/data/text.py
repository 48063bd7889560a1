"""Text that people type, and where it goes: the label rule, markdown and spreadsheet cells.

One rule for participant labels, applied wherever a label enters (the API's models, the
console's participant box, ``serve --participant``): 1 to 64 characters, letters, digits,
``_``, ``.`` and ``-``, starting with a letter or a digit. Labels already stored by older
versions may break it, so everything that shows a label escapes it anyway:
:func:`markdown_literal` for the console's markdown (which renders raw HTML), and
:func:`neutralise_cell` / :func:`neutralise_frame` for CSV, Parquet and the report's tables,
where a cell starting with ``=``, ``+``, ``-`` or ``@`` would be a spreadsheet formula.
"""

from __future__ import annotations

import re
from typing import Any

import pandas as pd

from app.errors import InvalidLabel

LABEL_MAX_LENGTH = 64
#: The label rule as a regular expression (also the API schema's ``pattern``).
LABEL_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
_LABEL = re.compile(LABEL_PATTERN)


def check_label(label: str) -> str:
    """``label`` if it follows the label rule; raises :class:`InvalidLabel` otherwise."""
    if not isinstance(label, str) or _LABEL.fullmatch(label) is None:
        shown = label if isinstance(label, str) and len(label) <= 80 else repr(label)[:80]
        raise InvalidLabel(
            f"invalid participant label {shown!r}: use 1 to {LABEL_MAX_LENGTH} letters, digits, "
            "'_', '.' or '-', starting with a letter or a digit (e.g. P07)"
        )
    return label


_MARKDOWN_SPECIAL = re.compile(r"([\\`*_{}\[\]()#+\-.!|~])")
_HTML = {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;"}


def markdown_literal(text: str) -> str:
    """``text`` shown as itself in markdown that renders raw HTML (viser's markdown).

    HTML's special characters become entities and markdown's are backslash-escaped, so
    ``<iframe ...>`` or ``**x**`` display as typed; line breaks become spaces.
    """
    text = _MARKDOWN_SPECIAL.sub(r"\\\1", " ".join(str(text).splitlines()))
    return "".join(_HTML.get(c, c) for c in text)


#: First characters that make a spreadsheet cell a formula (OWASP's list adds tab and CR).
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")


def neutralise_cell(value: Any) -> Any:
    """A text cell that a spreadsheet would evaluate, prefixed with ``'``; anything else as is."""
    if isinstance(value, str) and value.startswith(FORMULA_STARTS):
        return "'" + value
    return value


def neutralise_frame(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` with every text cell neutralised (numbers untouched: ``-0.5`` stays a number).

    Column names are text too and are neutralised the same way. Returns a new frame when
    anything changed, ``frame`` itself otherwise.
    """
    out = frame
    for column in frame.columns:
        series = frame[column]
        if not (series.dtype == object or pd.api.types.is_string_dtype(series.dtype)):
            continue
        is_text = series.map(type).eq(str) if series.dtype == object else series.notna()
        if not bool(is_text.any()):
            continue
        text = series[is_text].astype(str)
        formula = text.str.startswith(FORMULA_STARTS)
        if bool(formula.any()):
            if out is frame:
                out = frame.copy()
            fixed = series.copy()
            fixed.loc[formula[formula].index] = "'" + text[formula]
            out[column] = fixed
    renamed = {c: neutralise_cell(c) for c in out.columns if isinstance(c, str)}
    if any(k != v for k, v in renamed.items()):
        out = out.rename(columns=renamed)
    return out
