"""2-process DDP on CPU (gloo): ranks agree, and the run matches 1 process with the same global batch.

Workers are forked processes given torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK,
MASTER_ADDR, MASTER_PORT), so ``train.run.distributed.init`` takes the same path as under torchrun.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import socket
from pathlib import Path

import pytest
import torch

from generator.contract.weights import load_weights, save_weights
from train.run.checkpoint import load_checkpoint, save_checkpoint
from train.run.distributed import (
    Dist,
    MixedPrecision,
    all_reduce_mean,
    any_rank,
    barrier,
    batches,
    cleanup,
    init,
    make_loader,
    split_batch,
    unwrap,
    wrap_model,
)
from tests.tiny import TINY_GENERATOR

GLOBAL_BATCH = 8
STEPS = 12


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_ranks(target, world: int, *args, timeout: float = 120) -> None:
    """Run ``target(*args)`` in ``world`` forked processes with torchrun's environment."""
    torch.optim.AdamW([torch.zeros(1, requires_grad=True)])  # lazy imports once, before forking
    port = free_port()
    ctx = multiprocessing.get_context("fork")
    procs = []
    for rank in range(world):
        env = {
            "RANK": str(rank),
            "WORLD_SIZE": str(world),
            "LOCAL_RANK": str(rank),
            "LOCAL_WORLD_SIZE": str(world),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
        }
        proc = ctx.Process(target=_with_env, args=(env, target, args))
        proc.start()
        procs.append(proc)
    for proc in procs:
        proc.join(timeout)
    for proc in procs:
        if proc.is_alive():
            proc.kill()
    assert [p.exitcode for p in procs] == [0] * world, "a rank failed (its traceback is in the captured stderr)"


def _with_env(env: dict, target, args) -> None:
    os.environ.update(env)
    torch.set_num_threads(1)
    try:
        target(*args)
    finally:
        cleanup()


def _tiny_ddp_training(out_dir: str, steps: int, stop_rank_at: int | None = None, resume: bool = False) -> None:
    """A small regression net trained with the project's helpers; writes weights and losses per rank."""
    dist = init(device="cpu")
    torch.manual_seed(0)
    data = torch.utils.data.TensorDataset(torch.randn(64, 3), torch.randn(64, 2))
    torch.manual_seed(1)
    model = wrap_model(torch.nn.Sequential(torch.nn.Linear(3, 32), torch.nn.GELU(), torch.nn.Linear(32, 2)), dist)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LinearLR(opt, 1.0, 0.1, total_iters=steps)
    amp = MixedPrecision(dist.device, "auto")
    loader = make_loader(data, dist, split_batch(GLOBAL_BATCH, dist), seed=3)
    start = 0
    if resume:
        start = load_checkpoint(out_dir, {"model": model}, {"opt": opt}, {"sched": sched, "amp": amp})[0]
    losses = []
    for step, (_, (x, y)) in zip(range(start, steps), batches(loader, start)):
        with amp.autocast():
            loss = torch.nn.functional.mse_loss(model(x), y)
        opt.zero_grad(set_to_none=True)
        amp.step(loss, opt, clip_grad_norm=10.0)
        sched.step()
        losses.append(all_reduce_mean(loss.detach(), dist).item())
        if any_rank(stop_rank_at is not None and dist.rank == dist.world - 1 and step + 1 == stop_rank_at, dist):
            save_checkpoint(out_dir, step + 1, {"model": model}, {"opt": opt}, {"sched": sched, "amp": amp})
            break
    barrier(dist)
    out = Path(out_dir)
    save_weights(out / f"rank{dist.rank}.safetensors", unwrap(model).state_dict(), "tiny", {})
    (out / f"losses{dist.rank}.json").write_text(json.dumps({"start": start, "losses": losses}))


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return load_weights(path, "tiny")[0]


def test_two_cpu_ranks_hold_identical_weights_and_match_one_process(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir()
    two.mkdir()
    run_ranks(_tiny_ddp_training, 1, str(one), STEPS)
    run_ranks(_tiny_ddp_training, 2, str(two), STEPS)
    ref, rank0, rank1 = (
        _weights(one / "rank0.safetensors"),
        _weights(two / "rank0.safetensors"),
        _weights(two / "rank1.safetensors"),
    )
    for key in ref:
        assert torch.equal(rank0[key], rank1[key]), f"ranks disagree on {key}"
        torch.testing.assert_close(rank0[key], ref[key], rtol=1e-4, atol=1e-5)
    losses1 = json.loads((one / "losses0.json").read_text())["losses"]
    losses2 = json.loads((two / "losses0.json").read_text())["losses"]
    assert len(losses1) == len(losses2) == STEPS
    torch.testing.assert_close(torch.tensor(losses2), torch.tensor(losses1), rtol=1e-4, atol=1e-6)
    assert losses1[-1] < losses1[0], "the tiny model should learn"


def test_a_stop_on_one_rank_stops_all_and_ddp_resume_ends_where_uninterrupted_run_does(tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    whole.mkdir()
    split.mkdir()
    run_ranks(_tiny_ddp_training, 2, str(whole), STEPS)
    run_ranks(_tiny_ddp_training, 2, str(split), STEPS, 5)  # rank 1 asks to stop after step 5
    first = [json.loads((split / f"losses{r}.json").read_text()) for r in range(2)]
    assert [len(f["losses"]) for f in first] == [5, 5], "both ranks stop at the same step"
    assert (split / "rng.rank1.safetensors").is_file()
    run_ranks(_tiny_ddp_training, 2, str(split), STEPS, None, True)
    second = json.loads((split / "losses0.json").read_text())
    assert second["start"] == 5
    full = json.loads((whole / "losses0.json").read_text())["losses"]
    assert first[0]["losses"] + second["losses"] == full
    ref, got = _weights(whole / "rank0.safetensors"), _weights(split / "rank1.safetensors")
    for key in ref:
        assert torch.equal(got[key], ref[key]), key


def test_single_process_without_torchrun_environment(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(name, raising=False)
    dist = init(device="cpu")
    assert dist == Dist(0, 1, 0, torch.device("cpu"), True, None)
    model = torch.nn.Linear(2, 2)
    assert wrap_model(model, dist) is model
    t = torch.tensor([1.0, 2.0])
    assert all_reduce_mean(t, dist) is t and any_rank(True, dist) and not any_rank(False, dist)
    assert split_batch(8, dist) == 8
    amp = MixedPrecision("cpu", "auto")
    assert amp.precision == "fp32" and not amp.scaler.is_enabled()


def test_bad_launch_environment_is_a_clear_error(monkeypatch):
    from generator.contract.errors import InputError

    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    with pytest.raises(InputError, match="MASTER_ADDR"):
        init(device="cpu")
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(InputError, match="WORLD_SIZE"):
        init(device="cpu")
    with pytest.raises(InputError, match="does not divide"):
        split_batch(7, Dist(0, 2, 0, torch.device("cpu"), True, "gloo"))


def test_sampler_order_depends_only_on_seed_and_epoch_and_ranks_partition_it():
    data = list(range(20))
    one = make_loader(data, Dist(), 4, seed=5)
    ranks = [make_loader(data, Dist(r, 2, r, torch.device("cpu"), r == 0, "gloo"), 2, seed=5) for r in range(2)]
    stream = [b.tolist() for _, b in zip(range(10), (b for _, b in batches(one, 0)))]
    per_rank = [[b.tolist() for _, b in zip(range(10), (b for _, b in batches(loader, 0)))] for loader in ranks]
    for step in range(10):
        assert sorted(per_rank[0][step] + per_rank[1][step]) == sorted(stream[step])
    resumed = [b.tolist() for _, b in zip(range(3), (b for _, b in batches(one, 7)))]
    assert resumed == stream[7:10]
    assert stream[:5] != stream[5:10], "each epoch is shuffled differently"


def _load_from_own_folder(base: str) -> None:
    from generator.contract.errors import InputError

    init(device="cpu")
    model, rank = torch.nn.Linear(2, 2), int(os.environ["RANK"])
    try:
        load_checkpoint(Path(base) / f"node{rank}", {"m": model}, {"o": torch.optim.SGD(model.parameters(), 0.1)})
    except InputError as err:
        (Path(base) / f"refused{rank}").write_text(str(err))


def test_ranks_that_see_different_checkpoints_refuse_to_resume(tmp_path):
    model = torch.nn.Linear(2, 2)
    save_checkpoint(tmp_path / "node0", 4, {"m": model}, {"o": torch.optim.SGD(model.parameters(), 0.1)})
    (tmp_path / "node1").mkdir()  # as if the run folder were not shared between nodes
    run_ranks(_load_from_own_folder, 2, str(tmp_path))
    for rank in range(2):
        assert "file system all nodes share" in (tmp_path / f"refused{rank}").read_text()


# --- the real trainings under 2 gloo ranks ------------------------------------------------------


def _uses_distributed(module_name: str) -> bool:
    import importlib.util

    spec = importlib.util.find_spec(module_name)
    return spec is not None and "train.run.distributed" in Path(spec.origin).read_text()


def _train_and_dump_rank_weights(module_name: str, body, out_dir: str) -> None:
    """Run a trainer; every checkpoint also writes this rank's models as rank<R>.safetensors,
    with each parameter's value when the trainer wrapped its model for DDP ("init." keys)."""
    import importlib

    import train.run.distributed as distributed

    importlib.import_module(module_name)
    module = importlib.import_module("train.run.loop")  # where both trainers' checkpoints are saved
    original, original_wrap = module.save_checkpoint, distributed.wrap_model
    initial: dict[int, torch.Tensor] = {}

    def wrap_and_remember(model, *args, **kwargs):
        initial.update({id(p): p.detach().clone() for p in model.parameters()})
        return original_wrap(model, *args, **kwargs)

    def save_and_dump(run_dir, step, models, *args, **kwargs):
        rank = int(os.environ.get("RANK", "0"))
        tensors = {f"{name}.{k}": v for name, m in models.items() for k, v in unwrap(m).state_dict().items()}
        tensors.update(
            {
                f"init.{name}.{k}": initial[id(p)]
                for name, m in models.items()
                for k, p in unwrap(m).named_parameters()
                if id(p) in initial
            }
        )
        save_weights(Path(out_dir) / f"rank{rank}.safetensors", tensors, "tiny", {"step": step})
        return original(run_dir, step, models, *args, **kwargs)

    module.save_checkpoint = save_and_dump
    distributed.wrap_model = wrap_and_remember
    body()


def _compare_one_and_two_ranks(
    tmp_path,
    module_name: str,
    body,
    loss_columns: list[str],
    weight_atol: float,
    loss_rtol: float = 1e-3,
    drift: float = 0.6,
) -> None:
    """Ranks agree exactly; weights and logged losses match 1 process. ``weight_atol``: Adam turns the
    rounding noise of near-zero gradients (e.g. conv biases before InstanceNorm) into steps of up to lr,
    so single weights can differ by a few lr where losses agree to 1e-5; that bound alone is as far as
    Adam can move a weight at all, so over all parameters together the 2-rank weights must also lie
    within ``drift`` of the distance the 1-process run moved them (measured here: 0.13 and 0.34 for
    the renderer, 0.39 for the generator: Adam's noise on near-zero gradients is most of it)."""
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir()
    two.mkdir()
    run_ranks(_train_and_dump_rank_weights, 1, module_name, lambda: body(one / "run"), str(one))
    run_ranks(_train_and_dump_rank_weights, 2, module_name, lambda: body(two / "run"), str(two))
    ref, rank0, rank1 = (
        _weights(p) for p in (one / "rank0.safetensors", two / "rank0.safetensors", two / "rank1.safetensors")
    )
    moved = apart = 0.0
    for key in ref:
        if key.rsplit(".", 1)[-1] in ("running_mean", "running_var") or key.startswith("init."):
            continue  # BatchNorm statistics are per rank on CPU (no SyncBatchNorm); rank 0's are saved
        assert torch.equal(rank0[key], rank1[key]), f"ranks disagree on {key}"
        torch.testing.assert_close(rank0[key], ref[key], rtol=0, atol=weight_atol)
        if f"init.{key}" in ref:
            moved += float(((ref[key].double() - ref[f"init.{key}"].double()) ** 2).sum())
            apart += float(((rank0[key].double() - ref[key].double()) ** 2).sum())
    assert moved > 0, "no parameter was seen at its start"
    assert apart**0.5 < drift * moved**0.5, (
        f"2 ranks end {apart**0.5:.3g} from 1 process, which moved the weights {moved**0.5:.3g}"
    )
    import csv

    logs = []
    for run in (one / "run", two / "run"):
        with open(run / "log.csv", newline="") as f:
            logs.append([[float(row[c]) for c in loss_columns if row[c]] for row in csv.DictReader(f)])
    assert len(logs[0]) == len(logs[1]) > 0
    torch.testing.assert_close(torch.tensor(logs[1]), torch.tensor(logs[0]), rtol=loss_rtol, atol=1e-5)


@pytest.mark.parametrize("local_enhancer", [False, True])  # the enhancer leaves its global net's output layer unused
def test_renderer_training_on_two_ranks_matches_one_process(tmp_path, local_enhancer):
    assert _uses_distributed("train.renderer_training.trainer"), (
        "the renderer trainer no longer uses train.run.distributed (DDP)"
    )
    from renderer_fixtures import make_dancer_folder

    from renderer.networks import RendererNetConfig
    from train.renderer_training.discriminators import DiscriminatorConfig
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import RendererTrainConfig, train

    dancer = make_dancer_folder(tmp_path / "dancer", n=10, size=32)
    # lr 5x the default and 8 steps: gradients that differ from one process's would show in the losses.
    cfg = RendererTrainConfig(
        size=32,
        steps=8,
        batch_size=4,
        lr=1e-3,
        val_fraction=0.0,
        save_every=8,
        log_every=1,
        sample_every=1000,
        losses=LossConfig(gan_start=2),
        net=RendererNetConfig(
            ngf=8,
            n_downsample=2,
            n_blocks=1,
            outer_kernel=3,
            max_channels=32,
            local_enhancer=local_enhancer,
            ngf_local=4,
        ),
        discriminator=DiscriminatorConfig(ndf=8, n_layers=2, num_d=1, max_channels=16),
    )
    _compare_one_and_two_ranks(
        tmp_path,
        "train.renderer_training.trainer",
        lambda run: train(dancer, run, cfg, progress=False),
        ["loss_g", "l1", "loss_d"],
        weight_atol=2 * cfg.steps * cfg.lr,
        loss_rtol=1e-2,
    )  # GAN steps amplify rounding


def test_generator_training_on_two_ranks_matches_one_process(tmp_path):
    assert _uses_distributed("train.generator_training.trainer"), (
        "train.generator_training.trainer no longer uses train.run.distributed (DDP)"
    )
    from generator.model import GeneratorConfig
    from train.generator_training.trainer import GeneratorTrainConfig, train
    from train.data.windows import make_toy_clips

    clips = make_toy_clips(n_songs=2, seconds=4.0, seed=3)
    mcfg = dict(**TINY_GENERATOR, dropout=0.0)
    tcfg = GeneratorTrainConfig(steps=4, batch_size=8, warmup=2, save_every=4, eval_every=100, threads=1)
    _compare_one_and_two_ranks(
        tmp_path,
        "train.generator_training.trainer",
        lambda run: train("toy", run, tcfg, GeneratorConfig(**mcfg), progress=False, clips=(clips, [])),
        ["loss", "rcon"],
        # Not exact: the model draws its random frame and VAE noise per row on
        # each rank, and BatchNorm (style producer) sees the rank's share.
        weight_atol=2 * tcfg.steps * tcfg.lr,
        loss_rtol=0.1,
    )
