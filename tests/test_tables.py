"""``ffsm.tables``: the one layout of the commands' text and Markdown tables."""

from __future__ import annotations

import pytest

from ffsm.tables import markdown_table, text_table


def test_text_table_aligns_columns_under_a_rule() -> None:
    out = text_table(("name", "value"), [("a", "1.5"), ("longer", "22")], right_from=1).splitlines()
    assert out == ["name    value", "------  -----", "a         1.5", "longer     22"]
    assert text_table(("x", "y"), [("ab", "c")]).splitlines() == ["x   y", "--  -", "ab  c"]


def test_a_row_of_another_width_is_refused_naming_both() -> None:
    with pytest.raises(ValueError, match=r"the head's 2 cells, got \[2, 3\]"):
        text_table(("a", "b"), [("1", "2", "3")])


def test_markdown_table() -> None:
    assert markdown_table(("a", "b"), [("1", "2")]) == "| a | b |\n|---|---|\n| 1 | 2 |"
