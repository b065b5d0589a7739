"""The terminal: a one-line status redrawn in place, and NO_COLOR.

bevhil writes no colour. The only control sequence it writes is erase-to-end-of-line
(``ESC [ K``) after a redrawn status line; with ``NO_COLOR`` set (https://no-color.org) or
``TERM=dumb`` it writes none at all and pads the line with spaces instead.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TextIO


def plain_terminal(environ: Mapping[str, str] = os.environ) -> bool:
    """No escape sequences: NO_COLOR set to anything non-empty, or TERM=dumb."""
    return bool(environ.get("NO_COLOR")) or environ.get("TERM") == "dumb"


class StatusLine:
    """Redraws one line on ``stream`` (a terminal) with ``show(text)``; ``end()`` moves on."""

    def __init__(self, stream: TextIO, plain: bool | None = None):
        self.stream = stream
        self.plain = plain_terminal() if plain is None else plain
        self._width = 0

    def show(self, text: str) -> None:
        if self.plain:
            pad = " " * max(0, self._width - len(text))
            self._width = len(text)
            self.stream.write("\r" + text + pad)
        else:
            self.stream.write("\r" + text + "\x1b[K")
        self.stream.flush()

    def end(self) -> None:
        self.stream.write("\n")
        self.stream.flush()
