"""Checkpoints: SIGKILL at random moments + resume ends exactly where an uninterrupted run does.

The child training loop (a forked process) uses every kind of state a real trainer
has: dropout (torch RNG), numpy and python ``random`` noise, AdamW, an LR schedule, shuffled
data over several epochs and a CSV log.
"""

from __future__ import annotations

import multiprocessing
import os
import random
import select
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from generator.contract.errors import InputError
from kill_resume import CheckpointWatcher  # noqa: E402
from train.run.checkpoint import (
    CHECKPOINT,
    PREVIOUS,
    CsvLog,
    StopFlag,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from tests.tiny import TINY_GENERATOR

STEPS = 48


def _tiny_training(run_dir: str, resume: bool, step_delay: float, report_fd: int) -> None:
    from generator.contract.weights import save_weights
    from train.run.distributed import batches, init, make_loader

    def report(text: str) -> None:
        os.write(report_fd, (text + "\n").encode())

    torch.set_num_threads(1)
    seed = 7
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    dist = init(device="cpu")
    data = torch.utils.data.TensorDataset(
        torch.linspace(-2, 2, 80).unsqueeze(1), torch.sin(torch.linspace(-6, 6, 80)).unsqueeze(1)
    )
    model = torch.nn.Sequential(
        torch.nn.Linear(1, 64),
        torch.nn.Tanh(),
        torch.nn.Dropout(0.2),
        torch.nn.Linear(64, 64),
        torch.nn.Tanh(),
        torch.nn.Linear(64, 1),
    )
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=STEPS)
    loader = make_loader(data, dist, batch_size=8, seed=seed)
    log = CsvLog(Path(run_dir) / "log.csv", ["step", "epoch", "loss"])
    stop = StopFlag()
    start = 0
    if resume:
        got = load_checkpoint(run_dir, {"model": model}, {"opt": opt}, {"sched": sched})
        start = got[0] if got else 0
        log.rewind(start)
    for step, (epoch, (x, y)) in zip(range(start, STEPS), batches(loader, start)):
        x = x + 0.01 * torch.from_numpy(np.random.randn(*x.shape).astype(np.float32)) + 0.01 * random.random()
        loss = torch.nn.functional.mse_loss(model(x), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        log.write({"step": step + 1, "epoch": epoch, "loss": f"{loss.item():.6f}"})
        report(f"step {step + 1}")
        time.sleep(step_delay)
        stopping = stop.requested  # read once: a signal between two reads would skip the save
        if (step + 1) % 3 == 0 or stopping:
            save_checkpoint(run_dir, step + 1, {"model": model}, {"opt": opt}, {"sched": sched}, {"epoch": epoch})
        if stopping:
            report("stopped")
            return
    save_weights(Path(run_dir) / "tiny.safetensors", model.state_dict(), "tiny", {"steps": STEPS})
    report("done")


class _Child:
    """The tiny training in a forked process (starts in milliseconds: torch is already imported)."""

    def __init__(self, run_dir: Path, resume: bool, delay: float = 0.0):
        torch.optim.AdamW([torch.zeros(1, requires_grad=True)])  # its lazy imports, once, before forking
        self.read_fd, write_fd = os.pipe()
        ctx = multiprocessing.get_context("fork")
        self.proc = ctx.Process(target=_tiny_training, args=(str(run_dir), resume, delay, write_fd))
        self.proc.start()
        os.close(write_fd)
        self.buffer = b""

    def lines(self, idle=lambda: None):
        """Lines the child reports; ``idle`` runs while waiting (the checkpoint watcher)."""
        while True:
            while b"\n" in self.buffer:
                line, self.buffer = self.buffer.split(b"\n", 1)
                yield line.decode()
            ready, _, _ = select.select([self.read_fd], [], [], 0.005)
            idle()
            if ready:
                chunk = os.read(self.read_fd, 4096)
                if not chunk:
                    return
                self.buffer += chunk

    def finish(self, idle=lambda: None) -> list[str]:
        out = list(self.lines(idle))
        self.proc.join(timeout=60)
        os.close(self.read_fd)
        return out

    def signal(self, sig) -> None:
        os.kill(self.proc.pid, sig)


def _final_weights(run_dir: Path) -> dict[str, torch.Tensor]:
    from generator.contract.weights import load_weights

    return load_weights(run_dir / "tiny.safetensors", "tiny")[0]


def _run_to_end(run_dir: Path, resume: bool, idle=lambda: None) -> list[str]:
    child = _Child(run_dir, resume)
    out = child.finish(idle)
    assert child.proc.exitcode == 0 and out[-1] == "done", out[-3:]
    return out


def test_sigkill_at_random_moments_then_resume_matches_uninterrupted_run(tmp_path):
    reference = tmp_path / "reference"
    _run_to_end(reference, resume=False)

    run = tmp_path / "killed"
    watch = CheckpointWatcher(run, tmp_path / "snapshot.safetensors")
    rng = random.Random(1234)
    kills = 0
    for attempt in range(5):
        child = _Child(run, resume=attempt > 0, delay=0.003)
        target = rng.randint(2, STEPS - 4)
        for line in child.lines(watch):
            if line.startswith("step") and int(line.split()[1]) >= target:
                time.sleep(rng.uniform(0, 0.01))  # land anywhere: mid-step, mid-save, mid-log
                break
        child.signal(signal.SIGKILL)
        child.finish(watch)
        assert child.proc.exitcode == -signal.SIGKILL
        kills += 1
        watch()
    # SIGTERM: the loop saves and exits cleanly, and the resume continues from that exact step.
    child = _Child(run, resume=True, delay=0.003)
    for line in child.lines(watch):
        if line.startswith("step"):
            child.signal(signal.SIGTERM)
            break
    assert child.finish(watch)[-1] == "stopped" and child.proc.exitcode == 0
    stopped_at = read_checkpoint(run / CHECKPOINT)[0]
    out = _run_to_end(run, resume=True, idle=watch)
    assert out[0] == f"step {stopped_at + 1}", "resume after SIGTERM must continue at the saved step"

    assert kills == 5 and watch.seen > 0
    assert watch.bad == [], watch.bad
    for name in (CHECKPOINT, PREVIOUS):
        read_checkpoint(run / name)
    assert not list(run.glob(".checkpoint*")), "a killed save's temporary must be cleaned up by the next save"
    final, expected = _final_weights(run), _final_weights(reference)
    assert final.keys() == expected.keys()
    for key in expected:
        assert torch.equal(final[key], expected[key]), key
    # Each step logged once, in order, with the uninterrupted run's losses.
    assert (run / "log.csv").read_text().splitlines() == (reference / "log.csv").read_text().splitlines()


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _small_state():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 2))
    opt = torch.optim.Adam(model.parameters(), lr=0.01)
    sched = torch.optim.lr_scheduler.StepLR(opt, 2, gamma=0.5)
    for _ in range(3):
        loss = model(torch.randn(5, 3)).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return model, opt, sched


def test_round_trip_restores_everything(tmp_path):
    model, opt, sched = _small_state()
    gen = torch.Generator().manual_seed(3)
    save_checkpoint(tmp_path, 3, {"m": model}, {"o": opt}, {"s": sched, "g": gen}, {"epoch": 2, "best": 0.5})
    expect = (torch.rand(4), np.random.rand(3), random.random(), torch.rand(2, generator=gen))
    model2, opt2, sched2 = _small_state()
    torch.manual_seed(99)
    gen2 = torch.Generator()
    for p in model2.parameters():
        p.data.zero_()
    assert load_checkpoint(tmp_path, {"m": model2}, {"o": opt2}, {"s": sched2, "g": gen2}) == (
        3,
        {"epoch": 2, "best": 0.5},
    )
    for key, value in model.state_dict().items():
        assert torch.equal(value, model2.state_dict()[key])
    assert _same(opt.state_dict(), opt2.state_dict())
    assert sched2.state_dict() == sched.state_dict()
    got = (torch.rand(4), np.random.rand(3), random.random(), torch.rand(2, generator=gen2))
    assert torch.equal(got[0], expect[0]) and np.array_equal(got[1], expect[1]) and got[2] == expect[2]
    assert torch.equal(got[3], expect[3])
    with open(tmp_path / CHECKPOINT, "rb") as f:  # a plain safetensors file, no pickle inside
        header = f.read(8)
    assert int.from_bytes(header, "little") < (tmp_path / CHECKPOINT).stat().st_size


def test_damaged_newest_falls_back_and_foreign_files_are_refused(tmp_path):
    model, opt, sched = _small_state()
    assert load_checkpoint(tmp_path, {"m": model}, {"o": opt}) is None
    save_checkpoint(tmp_path, 1, {"m": model}, {"o": opt})
    save_checkpoint(tmp_path, 2, {"m": model}, {"o": opt})
    data = bytearray((tmp_path / CHECKPOINT).read_bytes())
    data[-3] ^= 0xFF  # one flipped bit in a tensor
    (tmp_path / CHECKPOINT).write_bytes(bytes(data))
    with pytest.warns(UserWarning, match="previous checkpoint"):
        assert load_checkpoint(tmp_path, {"m": model}, {"o": opt})[0] == 1
    (tmp_path / PREVIOUS).write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(InputError, match="no readable checkpoint"):
        load_checkpoint(tmp_path, {"m": model}, {"o": opt})

    from generator.contract.weights import save_weights

    other = tmp_path / "other"
    other.mkdir()
    save_weights(other / CHECKPOINT, model.state_dict(), "renderer", {})
    with pytest.raises(InputError, match="not a dance2video checkpoint"):
        load_checkpoint(other, {"m": model}, {"o": opt})

    bigger = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.BatchNorm1d(5), torch.nn.Linear(5, 2))
    fresh = tmp_path / "fresh"
    save_checkpoint(fresh, 1, {"m": model}, {"o": opt})
    before = [p.clone() for p in bigger.parameters()]
    with pytest.raises(InputError, match="shape"):
        load_checkpoint(fresh, {"m": bigger}, {"o": torch.optim.Adam(bigger.parameters())})
    assert all(torch.equal(a, b) for a, b in zip(before, bigger.parameters())), "a refused load changes nothing"
    with pytest.raises(InputError, match="no optimizer 'missing'"):
        load_checkpoint(fresh, {"m": model}, {"missing": opt})


def test_csv_log_resumes_without_duplicate_header_or_rows(tmp_path):
    path = tmp_path / "log.csv"
    log = CsvLog(path, ["step", "loss"])
    for step in range(1, 6):
        log.write({"step": step, "loss": step / 10})
    log.close()
    with open(path, "a") as f:
        f.write("6,0.")  # a row cut by SIGKILL
    log = CsvLog(path, ["step", "loss"])
    log.rewind(3)
    log.write({"step": 4, "loss": 9})
    log.close()
    assert path.read_text().splitlines() == ["step,loss", "1,0.1", "2,0.2", "3,0.3", "4,9"]
    with pytest.raises(InputError, match="columns"):
        CsvLog(path, ["step", "other"])


def _signal_self_twice(report_fd: int) -> None:
    stop = StopFlag()
    os.kill(os.getpid(), signal.SIGTERM)
    assert stop.requested and stop.signal == signal.SIGTERM
    os.write(report_fd, b"requested\n")
    os.kill(os.getpid(), signal.SIGTERM)  # the second one ends the process at once
    time.sleep(5)
    os.write(report_fd, b"alive\n")


def test_stop_flag_first_signal_requests_second_signal_exits():
    read_fd, write_fd = os.pipe()
    proc = multiprocessing.get_context("fork").Process(target=_signal_self_twice, args=(write_fd,))
    proc.start()
    os.close(write_fd)
    proc.join(timeout=30)
    with os.fdopen(read_fd) as f:
        assert f.read() == "requested\n"
    assert proc.exitcode == -signal.SIGTERM
    previous = signal.getsignal(signal.SIGINT)
    with StopFlag() as stop:
        assert not stop.requested
    assert signal.getsignal(signal.SIGINT) is previous


# --- the real trainings ------------------------------------------------------------------------


def test_renderer_training_killed_and_resumed_ends_like_an_uninterrupted_run(tmp_path):
    import kill_resume
    from renderer_fixtures import make_dancer_folder

    from generator.contract.weights import load_weights
    from renderer.networks import RendererNetConfig
    from train.renderer_training.discriminators import DiscriminatorConfig
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import WEIGHTS_NAME, RendererTrainConfig, train

    dancer = make_dancer_folder(tmp_path / "dancer", n=10, size=32)
    cfg = RendererTrainConfig(
        size=32,
        steps=8,
        batch_size=2,
        val_fraction=0.0,
        save_every=2,
        log_every=1,
        sample_every=1000,
        losses=LossConfig(gan_start=3),  # GAN terms and both optimizers
        net=RendererNetConfig(ngf=8, n_downsample=2, n_blocks=1, outer_kernel=3, max_channels=32),
        discriminator=DiscriminatorConfig(ndf=8, n_layers=2, num_d=1, max_channels=16),
    )

    def run(run_dir, resume):
        return lambda: train(dancer, run_dir, cfg, resume=resume, progress=False)

    kill_resume.run_once(run(tmp_path / "reference", False))
    killed = tmp_path / "killed"
    watch = kill_resume.CheckpointWatcher(killed, tmp_path / "snapshot.safetensors")
    kill_resume.kill_and_resume(
        lambda resume: run(killed, resume), killed, killed / "log.csv", cfg.steps, watch, kills=2, seed=5
    )
    want = load_weights(tmp_path / "reference" / WEIGHTS_NAME, "renderer")[0]
    got = load_weights(killed / WEIGHTS_NAME, "renderer")[0]
    kill_resume.assert_same_tensors(got, want)
    deterministic = ["step", "size", "lr", "loss_g", "l1", "gan", "loss_d", "train_ssim"]
    assert _log_columns(killed / "log.csv", deterministic) == _log_columns(
        tmp_path / "reference" / "log.csv", deterministic
    )


def _log_columns(path: Path, columns: list[str]) -> list[list[str]]:
    import csv

    with open(path, newline="") as f:
        return [[row[c] for c in columns] for row in csv.DictReader(f)]


def test_generator_training_killed_and_resumed_ends_like_an_uninterrupted_run(tmp_path):
    import kill_resume

    from generator.model import GeneratorConfig
    from generator.contract.weights import load_weights
    from train.generator_training.trainer import GeneratorTrainConfig, train
    from train.data.windows import make_toy_clips

    clips = make_toy_clips(n_songs=2, seconds=4.0, seed=3)
    split = (clips[:-1], clips[-1:])
    mcfg = dict(**TINY_GENERATOR, dropout=0.1)  # dropout: RNG in the loop
    tcfg = GeneratorTrainConfig(steps=10, batch_size=4, warmup=2, save_every=2, eval_every=3, val_batches=1, threads=1)

    def run(run_dir, resume):
        return lambda: train("toy", run_dir, tcfg, GeneratorConfig(**mcfg), resume=resume, progress=False, clips=split)

    kill_resume.run_once(run(tmp_path / "reference", False))
    killed = tmp_path / "killed"
    watch = kill_resume.CheckpointWatcher(killed, tmp_path / "snapshot.safetensors")
    kill_resume.kill_and_resume(
        lambda resume: run(killed, resume), killed, killed / "log.csv", tcfg.steps, watch, kills=2, seed=11
    )
    want = load_weights(tmp_path / "reference" / "generator.safetensors", "generator")[0]
    got = load_weights(killed / "generator.safetensors", "generator")[0]
    kill_resume.assert_same_tensors(got, want)
    deterministic = ["step", "epoch", "lr", "loss", "rcon", "val_loss"]
    assert _log_columns(killed / "log.csv", deterministic) == _log_columns(
        tmp_path / "reference" / "log.csv", deterministic
    )


def test_training_into_a_log_prints_a_progress_line_every_few_seconds(tmp_path, capsys, monkeypatch):
    """`dance2video-train ... 2> log`: stderr is not a terminal, so no bar but plain lines
    (step, percent, time left), here every 0 s instead of every 4."""
    import torch
    import train.run.loop as loop

    monkeypatch.setattr(loop, "PROGRESS_INTERVAL", 0.0)
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    run = loop.TrainingRun(
        tmp_path / "run",
        3,
        {"model": model},
        {"opt": opt},
        ["step", "loss"],
        write_weights=lambda step: None,
        save_every=100,
        desc="generator",
    )
    step = 0
    while run.keep_going(step):
        step += 1
        run.end_step(step, {"step": step, "loss": 1.0 / step}, postfix={"loss": f"{1.0 / step:.2f}"})
    run.finish(step)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("generator: step")]
    assert [ln.split(" (")[0] for ln in lines] == ["generator: step 1/3", "generator: step 2/3", "generator: step 3/3"]
    assert all(ln.endswith(" left") and "loss" in ln for ln in lines)
