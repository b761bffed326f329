"""Resume by work done: a training stopped after its checkpoint and resumed does only the
steps it had left, and ends with the step count, optimizer state and weights of one run
straight through; its log holds each step once, the first part's rows as they were written.

The work is counted from outside the trainers: torch's global optimizer-step hook sees
every ``optimizer.step()`` of the process.
"""

from __future__ import annotations

import csv
import signal
from pathlib import Path

import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_post_hook

from train.run.checkpoint import CHECKPOINT, read_checkpoint
from tests.tiny import TINY_GENERATOR

STEPS, STOP_AFTER = 6, 3


class _Stopped(Exception):
    """Raised inside the step after ``STOP_AFTER``: the process dies after the checkpoint."""


class StepCounter:
    """Counts optimizer steps (of optimizers named by ``which``, else all) while active."""

    def __init__(self, stop_at: int | None = None):
        self.steps, self.stop_at = 0, stop_at

    def __enter__(self):
        self.handle = register_optimizer_step_post_hook(self._count)
        self.signals = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def _count(self, optimizer, args, kwargs):
        self.steps += 1
        if self.stop_at is not None and self.steps > self.stop_at:
            raise _Stopped

    def __exit__(self, *exc):
        self.handle.remove()
        for s, handler in self.signals.items():  # a killed loop leaves its stop handlers behind
            signal.signal(s, handler)
        return exc[0] is _Stopped


def _rows(log: Path) -> list[dict]:
    with open(log, newline="") as f:
        return list(csv.DictReader(f))


def _check_resumed_like_straight(
    straight: Path, resumed: Path, done_after_resume: int, per_step: int, weights: str, kind: str, columns: list[str]
) -> None:
    from generator.contract.weights import load_weights

    assert done_after_resume == (STEPS - STOP_AFTER) * per_step, (
        f"the resumed run did {done_after_resume // per_step} steps, {STEPS - STOP_AFTER} were left"
    )
    step_a, state_a = read_checkpoint(straight / CHECKPOINT)
    step_b, state_b = read_checkpoint(resumed / CHECKPOINT)
    assert step_a == step_b == STEPS
    for name, opt in state_a["optimizers"].items():
        other = state_b["optimizers"][name]
        for key, value in opt["state"].items():
            for field, tensor in value.items():
                torch.testing.assert_close(
                    other["state"][key][field],
                    tensor,
                    rtol=1e-5,
                    atol=1e-6,
                    msg=f"optimizer {name} state {key}.{field} differs",
                )
    want, _, _ = load_weights(straight / weights, kind)
    got, _, _ = load_weights(resumed / weights, kind)
    assert want.keys() == got.keys()
    for key in want:
        torch.testing.assert_close(got[key], want[key], rtol=1e-5, atol=1e-6, msg=f"weight {key} differs")
    rows_a, rows_b = _rows(straight / "log.csv"), _rows(resumed / "log.csv")
    assert [int(r["step"]) for r in rows_b] == list(range(1, STEPS + 1)), "a step is logged twice or missing"
    assert [[r[c] for c in columns] for r in rows_b] == [[r[c] for c in columns] for r in rows_a]


@pytest.mark.usefixtures("one_thread")
def test_renderer_training_resumed_does_only_the_steps_left(tmp_path):
    from renderer_fixtures import make_dancer_folder
    from renderer.networks import RendererNetConfig
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import WEIGHTS_NAME, RendererTrainConfig, train

    dancer = make_dancer_folder(tmp_path / "dancer", n=10, size=32)
    cfg = RendererTrainConfig(
        size=32,
        steps=STEPS,
        batch_size=2,
        val_fraction=0.0,
        save_every=STOP_AFTER,
        log_every=1,
        sample_every=1000,
        losses=LossConfig(gan=False),
        net=RendererNetConfig(ngf=8, n_downsample=2, n_blocks=1, outer_kernel=3, max_channels=32),
    )
    train(dancer, tmp_path / "straight", cfg, progress=False)
    with StepCounter(stop_at=STOP_AFTER):
        train(dancer, tmp_path / "resumed", cfg, progress=False)
    first_part = _rows(tmp_path / "resumed" / "log.csv")
    with StepCounter() as resumed:
        train(dancer, tmp_path / "resumed", cfg, resume=True, progress=False)
    _check_resumed_like_straight(
        tmp_path / "straight",
        tmp_path / "resumed",
        resumed.steps,
        1,
        WEIGHTS_NAME,
        "renderer",
        ["step", "lr", "loss_g", "l1"],
    )
    assert _rows(tmp_path / "resumed" / "log.csv")[:STOP_AFTER] == first_part[:STOP_AFTER], (
        "the first part's rows were written again"
    )


@pytest.mark.usefixtures("one_thread")
def test_generator_training_resumed_does_only_the_steps_left(tmp_path):
    from generator.model import GeneratorConfig
    from train.generator_training.trainer import GeneratorTrainConfig, train
    from train.data.windows import make_toy_clips

    clips = make_toy_clips(n_songs=2, seconds=4.0, seed=3)
    split = (clips[:-1], clips[-1:])
    mcfg = GeneratorConfig(**TINY_GENERATOR, dropout=0.1)
    tcfg = GeneratorTrainConfig(
        steps=STEPS, batch_size=4, warmup=2, save_every=STOP_AFTER, eval_every=3, val_batches=1, threads=1
    )

    def run(name, resume=False):
        train("toy", tmp_path / name, tcfg, mcfg, resume=resume, progress=False, clips=split)

    with StepCounter() as straight:
        run("straight")
    per_step = straight.steps // STEPS  # optimizers stepped in one training step
    with StepCounter(stop_at=STOP_AFTER * per_step):
        run("resumed")
    first_part = _rows(tmp_path / "resumed" / "log.csv")
    with StepCounter() as resumed:
        run("resumed", resume=True)
    _check_resumed_like_straight(
        tmp_path / "straight",
        tmp_path / "resumed",
        resumed.steps,
        per_step,
        "generator.safetensors",
        "generator",
        ["step", "epoch", "lr", "loss"],
    )
    assert _rows(tmp_path / "resumed" / "log.csv")[:STOP_AFTER] == first_part[:STOP_AFTER], (
        "the first part's rows were written again"
    )
