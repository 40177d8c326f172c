"""Tables for the terminal and for Markdown: the one layout of every command's tables (``ffsm evaluate``,
``ffsm validate``, ``ffsm demo``)."""

from __future__ import annotations

from collections.abc import Sequence


def text_table(head: Sequence[str], rows: Sequence[Sequence[str]], right_from: int | None = None) -> str:
    """``head`` and ``rows`` in columns two spaces apart, a rule of dashes under the head; cells from
    column ``right_from`` on are right-aligned (``None``: every cell left-aligned)."""
    table = [tuple(head), *(tuple(r) for r in rows)]
    if any(len(r) != len(head) for r in table):
        raise ValueError(f"table: every row must have the head's {len(head)} cells, got "
                         f"{sorted({len(r) for r in table})}")
    widths = [max(len(r[i]) for r in table) for i in range(len(head))]

    def line(r: tuple[str, ...]) -> str:
        return "  ".join(c.rjust(w) if right_from is not None and i >= right_from else c.ljust(w)
                         for i, (c, w) in enumerate(zip(r, widths, strict=True)))

    return "\n".join([line(table[0]), "  ".join("-" * w for w in widths), *(line(r) for r in table[1:])])


def markdown_table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """``head`` and ``rows`` as a Markdown (GitHub) table."""
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
                      *("| " + " | ".join(r) + " |" for r in rows)])
