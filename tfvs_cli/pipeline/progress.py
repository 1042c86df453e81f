"""Progress bars that behave in a terminal and in a log file.

On a terminal (stderr is a TTY) a tqdm bar; elsewhere (a pipe, a CI log, ``make demo >
log``) at most one plain line every :data:`LINE_INTERVAL_S` seconds and one at the end,
instead of a stream of carriage-return redraws.
"""

from __future__ import annotations

import sys
import time

#: Seconds between two progress lines when stderr is not a terminal.
LINE_INTERVAL_S = 10.0


class _Lines:
    """The tqdm calls the commands use, as occasional plain lines on stderr."""

    def __init__(self, total: int, desc: str, unit: str, initial: int = 0):
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.postfix = ""
        self._last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.monotonic() - self._last >= LINE_INTERVAL_S:
            self._print()

    def set_postfix(self, refresh: bool = True, **kw) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in kw.items())

    def _print(self) -> None:
        self._last = time.monotonic()
        extra = f" ({self.postfix})" if self.postfix else ""
        print(f"{self.desc}: {self.n}/{self.total} {self.unit}s{extra}", file=sys.stderr,
              flush=True)

    def close(self) -> None:
        self._print()


def progress_bar(total: int, desc: str, unit: str, *, initial: int = 0, leave: bool = True):
    """A tqdm bar on a terminal, occasional plain lines elsewhere (same calls)."""
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=leave,
                    dynamic_ncols=True)
    return _Lines(total, desc, unit, initial)
