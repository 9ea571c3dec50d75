"""CSV cells a spreadsheet will not run as formulas: every CSV the product writes passes its
text cells through `safe_cell`.

A spreadsheet opening a CSV runs a cell that starts with `=`, `+`, `-` or `@` as a formula,
and some also one that starts with a tab or a carriage return: a participant's comment or a
recruiting id such as `=HYPERLINK(...)` would run on the experimenter's machine. OWASP's rule
(CSV injection) is applied: such a cell gets a leading single quote, which spreadsheets show as
text. A plain number (`-0.25`, `-1e-05`) is not a formula and is left as it is, so a negative
number written as text stays a number.
"""

from __future__ import annotations

import re
from typing import TypeVar

FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
PLAIN_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")

Cell = TypeVar("Cell")


def safe_cell(value: Cell) -> Cell | str:
    """`value`, or, for a string a spreadsheet would run as a formula, the string behind a
    single quote; anything but a string (numbers included) is returned unchanged."""
    if (
        isinstance(value, str)
        and value.startswith(FORMULA_STARTS)
        and not PLAIN_NUMBER.fullmatch(value)
    ):
        return "'" + value
    return value
