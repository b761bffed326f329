"""Progress of a long command on stderr, wherever stderr goes.

On a terminal: a bar for each counted stage (tqdm), as before. Anywhere else (a log file, a
pipe, a script's capture): one plain line as soon as ``interval`` seconds of work have passed
without one, and again every ``interval`` seconds, even inside a stage that reports nothing
(a ticker thread looks every fraction of a second), so that a reader of the log can tell work
from a hang::

    dance2video: rendering 37 % (156/420 frames), 9 s left
    dance2video: loading the models, 4 s so far

A command that ends within ``interval`` prints no progress at all (a failing one still gives
its single error line). ``quiet`` prints nothing. The time left is the stage's measured
speed so far: elapsed * (total - done) / done.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Callable, TextIO

INTERVAL = 4.0  # seconds between lines off a terminal (the promise is "at least every 5 s")


def duration(seconds: float) -> str:
    """A short human duration: '9 s', '2 min 05 s', '1 h 02 min'."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class Progress:
    """``with Progress(quiet=args.quiet) as p: p.stage("rendering", total=n); p.update(1) ...``"""

    def __init__(
        self,
        prog: str = "dance2video",
        *,
        quiet: bool = False,
        stream: TextIO | None = None,
        tty: bool | None = None,
        interval: float | None = None,
        clock: Callable[[], float] = time.monotonic,
        ticker: bool = True,
    ):
        self.prog, self.quiet, self.clock = prog, quiet, clock
        self.interval = float(INTERVAL if interval is None else interval)
        self.stream = stream if stream is not None else sys.stderr
        if tty is None:
            try:
                tty = self.stream.isatty()
            except (AttributeError, ValueError):
                tty = False
        self.tty = bool(tty)
        self.name, self.total, self.done, self.unit = "working", 0, 0, "frame"
        self._stage_start = self._last = clock()
        self._bar = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker = None
        if ticker and not self.quiet and not self.tty:
            self._ticker = threading.Thread(target=self._tick, name="dance2video-progress", daemon=True)
            self._ticker.start()

    # ---- what the command tells -------------------------------------------------------------
    def stage(self, name: str | None, total: int = 0, unit: str = "frame") -> None:
        """A new stage begins (the last one ended); ``total`` > 0: it counts ``update`` calls.
        None: the work is over (nothing more is printed until the next stage)."""
        with self._lock:
            self._close_bar()
            self.name, self.total, self.done, self.unit = name, int(total), 0, unit
            self._stage_start = self.clock()
            if self.tty and not self.quiet and self.total > 0:
                from tqdm import tqdm

                self._bar = tqdm(total=self.total, desc=name, unit=unit, file=self.stream, leave=False)

    def update(self, n: int = 1) -> None:
        with self._lock:
            self.done += n
            if self._bar is not None:
                self._bar.update(n)
        self._maybe_print()

    def close(self) -> None:
        self._stop.set()
        if self._ticker is not None and self._ticker is not threading.current_thread():
            self._ticker.join()
        with self._lock:
            self._close_bar()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- what it prints -----------------------------------------------------------------------
    def line(self) -> str:
        """The current state as one line (without the newline)."""
        elapsed = self.clock() - self._stage_start
        if self.total > 0:
            frac = min(1.0, self.done / self.total)
            text = f"{self.prog}: {self.name} {100 * frac:.0f} % ({self.done}/{self.total} {self.unit}s)"
            if self.done <= 0:
                return text + ", time left not known yet"
            left = elapsed * max(0, self.total - self.done) / self.done
            return text + f", {duration(left)} left"
        return f"{self.prog}: {self.name}, {duration(elapsed)} so far"

    def _maybe_print(self) -> None:
        if self.quiet or self.tty:
            return
        with self._lock:
            if self.name is None:
                return
            now = self.clock()
            if now - self._last < self.interval:
                return
            self._last = now
            try:
                print(self.line(), file=self.stream, flush=True)
            except (OSError, ValueError):  # a closed or broken stderr must not stop the work
                self.quiet = True

    def _tick(self) -> None:
        while not self._stop.wait(min(0.25, self.interval / 4)):
            self._maybe_print()

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
