"""Progress of the training loops: tqdm's bar where a person watches, plain lines in a log.

A bar redrawn with carriage returns is right in a terminal or a notebook and wrong in a file
(``difik train ... > log`` gave one long line of carriage returns ending at a stale step). So
:class:`Progress` draws tqdm's bar only when its stream is a terminal or the code runs in a
Jupyter kernel; anywhere else it writes one plain line every ``every_s`` seconds and a last one
at the end, each with the true figures of that moment.
"""

from __future__ import annotations

import sys
import time

#: [s] between plain lines when progress is on but the output is not a terminal ...
LINE_EVERY_S = 30.0
#: ... and when it is off but a log is given (``difik train --no-progress``): a line a minute.
QUIET_LINE_EVERY_S = 60.0


def in_notebook() -> bool:
    """Running in a Jupyter kernel (where tqdm.auto draws its widget)."""
    ipython = sys.modules.get("IPython")
    if ipython is None:
        return False
    try:
        shell = ipython.get_ipython()
        return shell is not None and "IPKernelApp" in shell.config
    except Exception:  # an IPython without a shell, or a stub: not a kernel
        return False


def interactive(stream=None) -> bool:
    """A bar would be seen as one: ``stream`` (default ``sys.stderr``, tqdm's) is a terminal, or
    this is a notebook."""
    if in_notebook():
        return True
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _stderr_line(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class Progress:
    """A bar (``mode="bar"``: tqdm over ``total`` ``unit``), plain lines (``"lines"``: through
    ``write`` every ``every_s`` seconds and at :meth:`close`) or nothing (``"off"``).

    ``update(n, **fields)`` moves to position ``n`` (absolute) with the figures ``fields``
    (name -> already formatted text); ``close(n, **fields)`` ends with the final ones.
    """

    def __init__(self, total: float, *, desc: str, unit: str, mode: str, initial: float = 0,
                 every_s: float = LINE_EVERY_S, write=None, leave: bool = True):
        if mode not in ("bar", "lines", "off"):
            raise ValueError(f"mode must be 'bar', 'lines' or 'off', got {mode!r}")
        self.total, self.desc, self.unit, self.mode = total, desc, unit, mode
        self.every_s = float(every_s)
        self.write = _stderr_line if write is None else write
        self._last, self._last_text = time.perf_counter(), None
        self.bar = None
        if mode == "bar":
            from tqdm.auto import tqdm  # noqa: PLC0415

            self.bar = tqdm(total=total, initial=initial, unit=unit, desc=desc,
                            dynamic_ncols=True, leave=leave)

    def _position(self, n) -> str:
        if self.unit == "s":
            f = ".0f" if self.total >= 100 else ".1f"
            return f"{n:{f}}/{self.total:{f}} s"
        return f"{self.unit} {n}/{self.total}"

    def line(self, n, fields: dict) -> str:
        """The plain line of position ``n`` with ``fields``."""
        return ", ".join([f"{self.desc}: {self._position(n)}"] +
                         [f"{k} {v}" for k, v in fields.items()])

    def due(self) -> bool:
        """A plain line is due (``"lines"`` mode and ``every_s`` passed since the last)."""
        return self.mode == "lines" and time.perf_counter() - self._last >= self.every_s

    def update(self, n, **fields) -> None:
        if self.bar is not None:
            if fields:
                self.bar.set_postfix(fields, refresh=False)
            self.bar.update(max(0, n - self.bar.n))
        elif fields and self.due():  # a line needs its figures: none without them
            self._write(self.line(n, fields))

    def postfix(self, **fields) -> None:
        """Set the bar's figures without moving it (nothing in the other modes)."""
        if self.bar is not None:
            self.bar.set_postfix(fields, refresh=False)

    def close(self, n, **fields) -> None:
        if self.bar is not None:
            if fields:
                self.bar.set_postfix(fields, refresh=False)
            self.bar.update(max(0, n - self.bar.n))
            self.bar.refresh()
            self.bar.close()
        elif self.mode == "lines":
            text = self.line(n, fields)
            if text != self._last_text:  # not the line just written again
                self._write(text)

    def _write(self, text: str) -> None:
        self.write(text)
        self._last, self._last_text = time.perf_counter(), text
