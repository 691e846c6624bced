"""A small progress line on stderr: iteration and residual, redrawn in place on a terminal.

It also carries the user's ``callback(iteration, residual, bound)`` of
:class:`~occtoolbox.solving.options.SolveOptions`, called at every update, drawn or not.
"""

from __future__ import annotations

import sys
import time


class Progress:
    """Report ``iteration`` and ``residual`` of long solves.

    On a terminal the line is redrawn at most every ``interval`` seconds; elsewhere (CI logs) a line
    is printed at most every ``10 * interval`` seconds, so logs stay short.
    """

    def __init__(self, label: str, enabled: bool = True, interval: float = 0.2, stream=None,
                 quantity: str = "residual", callback=None):
        self.label = label
        self.callback = callback
        self.quantity = quantity
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.interval = interval if self.tty else 10 * interval
        self._last = 0.0
        self._start = time.perf_counter()
        self._last_iteration = None

    def update(self, iteration: int, residual: float, extra: str = "",
               bound: float | None = None) -> None:
        if self.callback is not None:
            self.callback(int(iteration), float(residual), None if bound is None else float(bound))
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self._last < self.interval:
            return
        self._last = now
        self._write(iteration, residual, extra, final=False)

    def close(self, iteration: int, residual: float, extra: str = "") -> None:
        if self.enabled and (self.tty or iteration != self._last_iteration):
            self._write(iteration, residual, extra, final=True)

    def _write(self, iteration, residual, extra, final) -> None:
        elapsed = time.perf_counter() - self._start
        shown = f"{residual:9.3e}" if self.quantity == "residual" else f"{residual:g}"
        text = (f"[{self.label}] iter {iteration:>6d}  {self.quantity} {shown}  "
                f"{elapsed:7.2f}s {extra}").rstrip()
        if self.tty:
            self.stream.write("\r\x1b[2K" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._last_iteration = iteration


NO_PROGRESS = Progress("", enabled=False)
