"""Kill a real training at random moments and resume it: the harness behind the trainers' resume tests.

A training runs in a forked process (torch already imported, so it starts at once) with one
thread, so two runs of the same config compute bit for bit the same. Progress is read from
the run's CSV log (one row per step); every checkpoint file that appears is loaded.
"""

from __future__ import annotations

import multiprocessing
import os
import random
import signal
import time
from pathlib import Path
from typing import Callable

import torch

from generator.contract.errors import InputError
from train.run.checkpoint import CHECKPOINT, PREVIOUS, read_checkpoint


def _in_one_thread(target: Callable[[], object]) -> None:
    torch.set_num_threads(1)
    target()


def start(target: Callable[[], object]) -> multiprocessing.Process:
    torch.optim.AdamW([torch.zeros(1, requires_grad=True)])  # lazy optimizer imports once, before forking
    proc = multiprocessing.get_context("fork").Process(target=_in_one_thread, args=(target,))
    proc.start()
    return proc


def logged_steps(log: Path, column: str = "step") -> int:
    """The last step of the complete rows of a CSV log (0 when none)."""
    try:
        lines = log.read_text().split("\n")[1:-1]  # header off, and the last (unterminated) piece
    except FileNotFoundError:
        return 0
    last = 0
    for line in lines:
        try:
            last = int(float(line.split(",")[0]))
        except ValueError:
            pass
    return last


class CheckpointWatcher:
    """Copies the bytes of every checkpoint file present and loads the copy: none may be half-written."""

    def __init__(self, run_dir: Path, snapshot: Path):
        self.run_dir, self.snapshot, self.seen, self.bad = run_dir, snapshot, 0, []

    def __call__(self) -> None:
        for name in (CHECKPOINT, PREVIOUS):
            try:
                self.snapshot.write_bytes((self.run_dir / name).read_bytes())
            except FileNotFoundError:  # not written yet, or between the two renames of a save
                continue
            try:
                read_checkpoint(self.snapshot)
                self.seen += 1
            except InputError as err:
                self.bad.append(f"{name}: {err}")


def wait_for(
    proc: multiprocessing.Process, done: Callable[[], bool], idle: Callable[[], None], timeout: float = 120.0
) -> None:
    end = time.time() + timeout
    while not done() and proc.is_alive():
        idle()
        time.sleep(0.002)
        assert time.time() < end, "the training made no progress"


def kill_and_resume(
    train: Callable[[bool], Callable[[], object]],
    run_dir: Path,
    log: Path,
    steps: int,
    watch: CheckpointWatcher,
    kills: int = 3,
    seed: int = 0,
) -> dict:
    """SIGKILL ``kills`` times at random steps (and random moments within them), then SIGTERM once
    (the loop must save and exit 0), then run to the end. ``train(resume)`` gives the child's body."""
    rng = random.Random(seed)
    report = {"killed_at": [], "stopped_at": None}
    for attempt in range(kills):
        proc = start(train(attempt > 0))
        # In the first half, so the steps left outlast the random delay below (a tiny model's
        # last steps take a few ms: a kill aimed at them can come after the run has ended).
        target = rng.randint(1, max(1, steps // 2))
        wait_for(proc, lambda: logged_steps(log) >= target, watch)
        time.sleep(rng.uniform(0, 0.05))  # anywhere: mid-step, mid-save, mid-log
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(30)
        assert proc.exitcode == -signal.SIGKILL, f"the run ended on its own (exit {proc.exitcode}) before the kill"
        report["killed_at"].append(logged_steps(log))
        watch()
    proc = start(train(True))
    begun = logged_steps(log)
    wait_for(proc, lambda: logged_steps(log) > begun, watch)
    os.kill(proc.pid, signal.SIGTERM)
    proc.join(60)
    assert proc.exitcode == 0, f"SIGTERM must end the run cleanly, got exit {proc.exitcode}"
    report["stopped_at"] = read_checkpoint(run_dir / CHECKPOINT)[0]
    assert report["stopped_at"] == logged_steps(log), "on SIGTERM the checkpoint is of the last step done"
    proc = start(train(True))
    wait_for(proc, lambda: False, watch)
    proc.join(60)
    assert proc.exitcode == 0
    watch()
    assert watch.bad == [], watch.bad
    assert watch.seen > 0
    return report


def run_once(target: Callable[[], object]) -> None:
    proc = start(target)
    proc.join(300)
    assert proc.exitcode == 0


def assert_same_tensors(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> None:
    assert got.keys() == want.keys()
    for key in want:
        assert torch.equal(got[key], want[key]), f"{key} differs from the uninterrupted run"
