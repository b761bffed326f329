"""A CSV log that survives resuming, and the stop signals a training loop obeys.

Both are re-exported by ``train.run.checkpoint`` (the trainers import them from there).
"""

from __future__ import annotations

import csv
import io
import os
import signal
import sys
from pathlib import Path
from typing import Any

from generator.contract.errors import InputError

from generator.contract.files import atomic_path


class CsvLog:
    """Append rows to a CSV file, flushed after each; resuming appends without a second header.

    ``rewind(step)`` drops rows logged after ``step`` (those a killed run wrote after its last
    checkpoint), so a resumed run's log holds each step once. A ``seconds`` column keeps
    counting across resumes: rows appended to an existing log get the last kept row's
    seconds added (the trainers count from their own start). ``enabled=False`` (non-main
    ranks) makes every call a no-op.
    """

    def __init__(self, path: str | os.PathLike, fields: list[str], enabled: bool = True):
        self.path, self.fields, self.enabled = Path(path), list(fields), enabled
        self._file = None
        self._offset = 0.0  # seconds of the earlier runs this log continues
        if not enabled:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_file() and self.path.stat().st_size > 0:
            with open(self.path, newline="") as f:
                header = next(csv.reader(f), [])
            if header != self.fields and not set(header) <= set(self.fields):
                raise InputError(self.path, f"log has columns {header}, this run writes {self.fields}")
            if header != self.fields:  # a resumed run that logs more (a loss term added): widen the old rows
                self._widen(header)
            self._drop_partial_line()
            self._offset = self._last_seconds()
            self._file = open(self.path, "a", newline="")
        else:
            self._file = open(self.path, "w", newline="")
            csv.writer(self._file).writerow(self.fields)
            self._file.flush()
        self._writer = csv.DictWriter(self._file, fieldnames=self.fields)

    def _widen(self, header: list[str]) -> None:
        self._drop_partial_line()
        with open(self.path, newline="") as f:
            rows = list(csv.DictReader(f))
        tmp = self.path.with_name(self.path.name + ".widen")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, self.path)

    def _drop_partial_line(self) -> None:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):  # the last row of a killed run
            self.path.write_bytes(data[: data.rfind(b"\n") + 1])

    def _last_seconds(self) -> float:
        if "seconds" not in self.fields:
            return 0.0
        last = 0.0
        with open(self.path, newline="") as f:
            for row in csv.DictReader(f):
                try:
                    last = max(last, float(row.get("seconds") or 0.0))
                except (TypeError, ValueError):
                    pass
        return last

    def write(self, row: dict[str, Any]) -> None:
        if not self.enabled:
            return
        unknown = set(row) - set(self.fields)
        if unknown:
            raise ValueError(f"log columns {sorted(unknown)} are not among {self.fields}")
        if self._offset and isinstance(row.get("seconds"), (int, float)):
            row = dict(row, seconds=round(row["seconds"] + self._offset, 1))
        self._writer.writerow(row)
        self._file.flush()

    def rewind(self, step: int, key: str = "step") -> None:
        """Keep only rows whose ``key`` column is <= ``step``."""
        if not self.enabled:
            return
        self._file.close()
        with open(self.path, newline="") as f:
            rows = list(csv.DictReader(f))
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=self.fields, lineterminator="\r\n")
        writer.writeheader()
        for row in rows:
            try:
                keep = float(row[key]) <= step
            except (KeyError, TypeError, ValueError):
                keep = True
            if keep:
                writer.writerow(row)
        with atomic_path(self.path) as tmp:
            tmp.write_text(buf.getvalue(), newline="")
        self._offset = self._last_seconds()
        self._file = open(self.path, "a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.fields)

    def close(self) -> None:
        if self._file is not None and not self._file.closed:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class StopFlag:
    """SIGTERM/SIGINT set ``.requested`` so the loop can checkpoint and exit; a second signal exits now.
    ``StopFlag.last_signal`` keeps the signal, so the command can exit with 128 + its number.

    Under torchrun, combine ranks with ``train.run.distributed.any_rank(stop.requested, dist)`` so
    all ranks stop at the same step. ``restore()`` (or leaving the ``with`` block) puts the
    previous handlers back. Outside the main thread no handler can be installed; the flag
    then only changes through ``request()``.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)
    last_signal: int | None = None  # the signal that stopped the latest training in this process

    def __init__(self):
        StopFlag.last_signal = None
        self.requested = False
        self.signal: int | None = None
        self._previous = {}
        for sig in self.SIGNALS:
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                break

    def _handle(self, signum, frame) -> None:
        if self.requested:
            signal.signal(signum, signal.SIG_DFL)
            sys.stderr.write(f"second {signal.Signals(signum).name}: stopping immediately\n")
            os.kill(os.getpid(), signum)
            return
        self.request(signum)
        sys.stderr.write(
            f"{signal.Signals(signum).name} received: saving a checkpoint, then stopping (send it again to stop now)\n"
        )

    def request(self, signum: int | None = None) -> None:
        self.requested = True
        self.signal = signum
        if signum is not None:  # the command then exits 128 + signum, not 0
            StopFlag.last_signal = signum

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.restore()
