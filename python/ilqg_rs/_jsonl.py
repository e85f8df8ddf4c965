"""JSON-lines files that a process may have died while writing: their lines, the last one
marked, so that a reader can tell a torn last line (the write that was cut short) from damage
anywhere else. The run log and the study's results file read through it."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

__all__ = ["Line", "lines"]


@dataclasses.dataclass(frozen=True)
class Line:
    """One line of a JSON-lines file.

    Attributes:
        number: from 1.
        offset: the byte offset of its start.
        text: its bytes, without the newline (a torn last line: what was written of it).
        last: the file's last line: after its final newline (then empty), or a line cut short.
    """

    number: int
    offset: int
    text: bytes
    last: bool

    @property
    def end(self) -> int:
        """The offset after the line and its newline (the last line has none)."""
        return self.offset + len(self.text) + (0 if self.last else 1)

    @property
    def blank(self) -> bool:
        return not self.text.strip()


def lines(data: bytes) -> Iterator[Line]:
    """The lines of ``data``, in order; the last is the text after the final newline (empty
    when the file ends with one)."""
    offset = 0
    parts = data.split(b"\n")
    for number, text in enumerate(parts, start=1):
        yield Line(number, offset, text, number == len(parts))
        offset += len(text) + 1
