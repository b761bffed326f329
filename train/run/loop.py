"""What both trainings share around their step: seeding, the learning-rate schedules, the CSV
log (and TensorBoard when installed), periodic checkpoints and weights, and stopping cleanly on
Ctrl-C / SIGTERM or a time budget. Each trainer keeps only its data, losses and step:

    run = TrainingRun(run_dir, total, models, optimizers, log_fields, write_weights=...)
    step = run.resume() if resume else 0
    while run.keep_going(step):
        ...one optimiser step...
        step += 1
        run.end_step(step, row)       # progress bar, log row, checkpoint + weights every save_every
    run.finish(step)                  # last checkpoint + weights (unless just written), close the log
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch

import train.run.distributed as distributed
from train.run.checkpoint import load_checkpoint, save_checkpoint
from train.run.runlog import CsvLog, StopFlag

PROGRESS_INTERVAL = 4.0  # seconds between progress lines when stderr is not a terminal


def seed_everything(seed: int, threads: int | None = None) -> None:
    """Torch's global RNG (model init, dropout, noise) and its CPU thread count."""
    torch.manual_seed(seed)
    if threads:
        torch.set_num_threads(threads)


def warmup_cosine(step: int, total: int, warmup: int, floor: float = 0.05) -> float:
    """Learning-rate factor: linear warm-up over ``warmup`` steps, then cosine decay to ``floor``."""
    if step < warmup:
        return (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, p)))


def linear_decay(step: int, total: int, decay_from: float) -> float:
    """Learning-rate factor: 1 until ``decay_from`` of the steps, then linear to 0 at ``total``."""
    return min(1.0, max(0.0, (total - step) / max(1.0, total * (1 - decay_from))))


def set_lr(optimizers, lr: float) -> None:
    """Set every group's learning rate to ``lr`` times its own ``lr_scale`` (default 1)."""
    for opt in optimizers:
        for group in opt.param_groups:
            group["lr"] = lr * group.get("lr_scale", 1.0)


class TrainingRun:
    """The bookkeeping of one training run in ``run_dir`` (see the module docstring).

    ``write_weights(step)`` writes the run's weights file (main rank only); ``extra`` is saved in
    every checkpoint (a trainer may update it, e.g. the epoch). ``budget_s`` > 0 stops and saves
    after that many seconds of ``clock`` ("wall", or "cpu": this process's CPU time, fair on a
    shared machine). ``optional``: models / optimizers a resumed run may add (see load_checkpoint).
    """

    def __init__(
        self,
        run_dir: str | Path,
        total: int,
        models: dict[str, torch.nn.Module],
        optimizers: dict[str, torch.optim.Optimizer],
        log_fields: list[str],
        *,
        write_weights: Callable[[int], Any],
        schedulers: dict[str, Any] | None = None,
        save_every: int = 100,
        dist=None,
        desc: str = "train",
        progress: bool | None = None,
        extra: dict | None = None,
        budget_s: float = 0.0,
        clock: str = "wall",
        optional: tuple[str, ...] = (),
    ):
        self.run_dir = Path(run_dir)
        self.total, self.models, self.optimizers, self.schedulers = total, models, optimizers, schedulers
        self.write_weights, self.save_every, self.extra, self.optional = (
            write_weights,
            save_every,
            extra or {},
            optional,
        )
        self.dist = dist if dist is not None else distributed.init(device="cpu")
        self.log_fields = log_fields
        self.desc, self.progress = desc, progress
        self._clock = time.process_time if clock == "cpu" else time.time
        self._budget_end = self._clock() + budget_s if budget_s > 0 else float("inf")
        self._stop = StopFlag()
        self._saved_at = -1
        self._stopping = False
        self.log = self.bar = self.board = None
        self._lines = False

    def resume(self) -> int:
        """Restore the newest checkpoint (models, optimizers, schedulers, RNG); the step it was at."""
        found = load_checkpoint(self.run_dir, self.models, self.optimizers, self.schedulers, optional=self.optional)
        if not found:
            return 0
        step, extra = found
        self.extra.update(extra)  # the saved values over the defaults given
        return step

    def start(self, step: int) -> None:
        """Open the log (dropping rows after ``step``: a killed run's unsaved tail) and the bar."""
        from tqdm import tqdm

        self.log = CsvLog(self.run_dir / "log.csv", self.log_fields, enabled=self.dist.is_main)
        self.log.rewind(step)
        self.board = _tensorboard(self.run_dir) if self.dist.is_main else None
        show = sys.stderr.isatty() if self.progress is None else self.progress
        self.bar = tqdm(total=self.total, initial=step, desc=self.desc, file=sys.stderr, disable=not show)
        # off a terminal (a log file, a script): a plain line every few seconds instead of a bar
        self._lines = self.progress is None and not show and self.dist.is_main
        self._first_step, self._started, self._last_line = step, time.monotonic(), time.monotonic()

    def keep_going(self, step: int) -> bool:
        if self.log is None:
            self.start(step)
        return step < self.total and not self._stopping

    def end_step(self, step: int, row: dict | None = None, postfix: dict | None = None) -> None:
        """After optimiser step ``step`` (1-based): log ``row``, checkpoint every ``save_every`` steps
        and at the last, and stop (after saving) on a signal or when the time budget is spent.
        Every rank calls it: the stop decision is taken by all ranks together."""
        self.bar.update(1)
        if postfix:
            self.bar.set_postfix(**postfix)
        if self._lines and time.monotonic() - self._last_line >= PROGRESS_INTERVAL:
            self._progress_line(step, postfix)
        if row is not None:
            self.log.write(row)
            if self.board is not None:
                for key, value in row.items():
                    if key not in ("step", "epoch", "seconds") and value is not None:
                        self.board.add_scalar(key, value, step)
        out_of_time = distributed.any_rank(self._clock() >= self._budget_end, self.dist)
        self._stopping = distributed.any_rank(self._stop.requested, self.dist) or out_of_time
        if step % self.save_every == 0 or step == self.total or self._stopping:
            self.save(step)

    def _progress_line(self, step: int, postfix: dict | None) -> None:
        from renderer.app.progress import duration

        now = time.monotonic()
        done = step - self._first_step
        left = (now - self._started) * (self.total - step) / max(done, 1)
        extra = "".join(f", {k} {v}" for k, v in (postfix or {}).items())
        print(
            f"{self.desc}: step {step}/{self.total} ({100 * step // max(self.total, 1)} %){extra}, "
            f"{duration(left)} left",
            file=sys.stderr,
            flush=True,
        )
        self._last_line = now

    def save(self, step: int) -> None:
        save_checkpoint(self.run_dir, step, self.models, self.optimizers, self.schedulers, extra=self.extra)
        if self.dist.is_main:
            self.write_weights(step)
        self._saved_at = step

    def finish(self, step: int) -> None:
        """Save what the last step left unsaved, close the log and bar, give the signals back."""
        if step and self._saved_at != step:
            self.save(step)
        if self.bar is not None:
            self.bar.close()
        if self.log is not None:
            self.log.close()
        if self.board is not None:
            self.board.close()
        self._stop.restore()


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))
