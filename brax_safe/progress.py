"""A terminal progress bar (steps, steps/s, ETA and named fields) and a table. Host-side.

On a terminal the bar redraws one line; into a file or pipe it prints a plain
line per update, so logs stay readable.
"""

from __future__ import annotations

import sys
import time


def _fmt_time(s: float) -> str:
    if s != s or s == float("inf"):
        return "--:--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def _fmt_num(n: float) -> str:
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= div:
            return f"{n / div:.2f}{unit}"
    return f"{n:.0f}"


class Progress:
    """``Progress(total, "train").update(done, success=0.5, cost=0.1)``.

    Args:
      total: the step count at which the work is done.
      desc: a short label.
      start: the count already done (a resumed run); rates count from here.
    """

    def __init__(self, total: int, desc: str, start: int = 0, stream=None, width: int = 24):
        self.total, self.desc, self.start = max(int(total), 1), desc, int(start)
        self.stream = stream or sys.stdout
        self.width = width
        self.t0 = time.time()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = ""
        self._prev: tuple[float, int] | None = None  # (time, done) of the last update

    def update(self, done: int, **fields) -> None:
        """Redraws the bar; the rate is that since the last update that moved (the last
        epoch's, not an average over the compilation), the ETA follows from it."""
        now = time.time()
        t_prev, d_prev = self._prev if self._prev is not None else (self.t0, self.start)
        rate = (done - d_prev) / (now - t_prev) if now > t_prev and done > d_prev else 0.0
        if done > d_prev:
            self._prev = (now, done)
        eta = max(self.total - done, 0) / rate if rate > 0 else float("inf")
        frac = min(max(done / self.total, 0.0), 1.0)
        fill = int(round(frac * self.width))
        bar = "#" * fill + "-" * (self.width - fill)
        extra = "  ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
                          for k, v in fields.items() if v is not None)
        line = (f"{self.desc} [{bar}] {_fmt_num(done)}/{_fmt_num(self.total)} "
                f"{_fmt_num(rate)}/s ETA {_fmt_time(eta)}  {extra}").rstrip()
        if self.tty:
            pad = max(len(self._last) - len(line), 0)
            self.stream.write("\r" + line + " " * pad)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        self._last = line

    def close(self) -> None:
        if self.tty and self._last:
            self.stream.write("\n")
            self.stream.flush()


def table(rows: list[tuple[str, str]], title: str = "") -> str:
    """A two-column text table."""
    w = max((len(k) for k, _ in rows), default=0)
    lines = [title] if title else []
    lines.append("-" * (w + 2 + max((len(v) for _, v in rows), default=0)))
    lines += [f"{k.ljust(w)}  {v}" for k, v in rows]
    return "\n".join(lines)
