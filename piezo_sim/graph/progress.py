"""The graph runner's progress bar (tqdm): a label, done of total, rate, time left, and a final
state (``done``, ``failed``, ``interrupted``).

On a terminal the bar is redrawn in place; into a file or a pipe (a log) the same line is
written as a plain line every :data:`LOG_INTERVAL_S` while the work is not complete, and the
final line, with the state, once by ``close()``.
"""

from __future__ import annotations

import sys
import time

from tqdm import tqdm

LOG_INTERVAL_S = 5.0   # not a terminal: one plain line this often


class Progress:
    """``update(n)`` sets the amount done (absolute), ``close(state)`` ends the bar."""

    def __init__(self, label: str, total: float, unit: str, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.label, self.total, self.unit = label, total, unit
        self.n = 0
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.monotonic()
        self._last_line = -float("inf")
        self.bar = (tqdm(total=total, desc=label, unit=unit, file=self.stream, leave=True,
                         dynamic_ncols=True, mininterval=0.2) if self.tty else None)

    def update(self, n: float) -> None:
        n = min(n, self.total)
        if self.bar is not None:
            self.bar.update(n - self.bar.n)
        elif n < self.total and time.monotonic() - self._last_line >= LOG_INTERVAL_S:
            self._line(n, "")   # the complete count is close()'s line, with its state
        self.n = n

    def _line(self, n: float, state: str) -> None:
        self._last_line = time.monotonic()
        text = tqdm.format_meter(n, self.total, self._last_line - self._t0, prefix=self.label,
                                 unit=self.unit, ncols=0, postfix=state or None)
        print(text, file=self.stream, flush=True)

    def close(self, state: str) -> None:
        """End with ``state`` shown after the counts."""
        if self.bar is not None:
            self.bar.set_postfix_str(state, refresh=False)
            self.bar.close()
        else:
            self._line(self.n, state)
