"""One training command on 1 process or N (torchrun), one node or several; mixed precision on GPU.

``init()`` reads torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR,
MASTER_PORT) and joins the process group (NCCL on GPUs, gloo on CPU); without those
variables it is a plain single process. The rest are small helpers a loop calls the same
way whatever the world size::

    dist = init()
    model = wrap_model(Net().to(dist.device), dist)       # DDP when world > 1
    loader = make_loader(dataset, dist, split_batch(cfg.batch, dist), seed=cfg.seed)  # DistributedSampler
    amp = MixedPrecision(dist.device, "auto")               # no-op on CPU
    for step, (epoch, batch) in zip(range(start_step, cfg.steps), batches(loader, start_step)):
        with amp.autocast(): loss = ...
        optimizer.zero_grad(set_to_none=True); amp.step(loss, optimizer)
        logged = all_reduce_mean(loss.detach(), dist)
        if any_rank(stop.requested, dist): break           # all ranks stop at the same step
    cleanup()

The per-rank batch is the global batch divided by the world size, so 1 process with batch
B and N processes with B/N each see the same samples in the same steps.
"""

from __future__ import annotations

import contextlib
import datetime
import math
import os
import warnings
from dataclasses import dataclass
from typing import Iterator

import torch
import torch.distributed as tdist
from torch.utils.data import DataLoader, DistributedSampler

from generator.contract.errors import InputError


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    is_main: bool = True
    backend: str | None = None  # None: no process group


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise InputError(None, f"environment variable {name}={value!r} is not an integer") from None


def pick_device(device: str = "auto", local_rank: int = 0) -> torch.device:
    """'auto' -> this process's GPU when there is one, else CPU; 'cpu'/'cuda'/'cuda:N' as given."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise InputError(None, "--device cuda was asked for but no CUDA GPU is available")
        return torch.device("cuda", local_rank % torch.cuda.device_count())
    try:
        return torch.device(device)
    except RuntimeError:
        raise InputError(None, f"unknown device {device!r} (use auto, cpu or cuda)") from None


def init(device: str = "auto", backend: str | None = None, timeout_minutes: float = 30.0) -> Dist:
    """Join torchrun's process group if launched by it, else run as a single process."""
    world = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    dev = pick_device(device, local_rank)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world <= 1:
        return Dist(0, 1, 0, dev, True, None)
    if not 0 <= rank < world:
        raise InputError(None, f"RANK={rank} is outside WORLD_SIZE={world}")
    for name in ("MASTER_ADDR", "MASTER_PORT"):
        if not os.environ.get(name):
            raise InputError(None, f"WORLD_SIZE={world} but {name} is not set (launch with torchrun)")
    backend = backend or ("nccl" if dev.type == "cuda" else "gloo")
    if not tdist.is_initialized():
        kwargs = {"device_id": dev} if backend == "nccl" else {}
        tdist.init_process_group(
            backend=backend,
            init_method="env://",
            rank=rank,
            world_size=world,
            timeout=datetime.timedelta(minutes=timeout_minutes),
            **kwargs,
        )
    return Dist(rank, world, local_rank, dev, rank == 0, backend)


def cleanup() -> None:
    if tdist.is_available() and tdist.is_initialized():
        tdist.destroy_process_group()


def barrier(dist: Dist) -> None:
    if dist.world > 1:
        if dist.backend == "nccl":
            tdist.barrier(device_ids=[dist.device.index])
        else:
            tdist.barrier()


def wrap_model(
    model: torch.nn.Module,
    dist: Dist,
    sync_batchnorm: bool = True,
    find_unused_parameters: bool = False,
    static_graph: bool = False,
) -> torch.nn.Module:
    """Move to the device; DistributedDataParallel when world > 1 (BatchNorm synced on GPUs).

    On CPU (gloo) SyncBatchNorm is not available, so BatchNorm statistics stay per rank there;
    models meant to match a 1-process run exactly should avoid BatchNorm or use GPUs.
    ``static_graph``: the same parameters take part in every step, possibly several times a
    step (the renderer runs G twice before one backward) or not at all (a local enhancer
    leaves its global net's output layer unused).
    """
    model = model.to(dist.device)
    if dist.world <= 1:
        return model
    if sync_batchnorm and dist.device.type == "cuda":
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    ids = [dist.device.index] if dist.device.type == "cuda" else None
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=ids, static_graph=static_graph, find_unused_parameters=find_unused_parameters
    )


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The plain module inside a DDP wrapper (for saving weights)."""
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


class ResumableSampler(DistributedSampler):
    """DistributedSampler whose order depends only on (seed, epoch) and that can start mid-epoch.

    ``set_epoch(epoch, skip_batches=k, batch_size=b)`` skips the first k*b indices of this
    rank's share, i.e. the batches a resumed run already trained on. Used with 1 process too,
    so the sample order is the same whatever the world size.
    """

    def __init__(self, dataset, num_replicas: int, rank: int, shuffle: bool, seed: int, drop_last: bool):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=drop_last)
        self.skip = 0

    def set_epoch(self, epoch: int, skip_batches: int = 0, batch_size: int = 1) -> None:
        super().set_epoch(epoch)
        self.skip = max(0, int(skip_batches) * int(batch_size))

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        return iter(indices[self.skip :])

    def __len__(self) -> int:
        return max(0, self.num_samples - self.skip)


def make_sampler(dataset, dist: Dist, shuffle: bool = True, seed: int = 0, drop_last: bool = False) -> ResumableSampler:
    if len(dataset) == 0:
        raise InputError(None, "the training data set is empty")
    return ResumableSampler(dataset, dist.world, dist.rank, shuffle, seed, drop_last)


def make_loader(
    dataset,
    dist: Dist,
    batch_size: int,
    shuffle: bool = True,
    seed: int = 0,
    drop_last: bool = True,
    num_workers: int = 0,
    collate_fn=None,
    pin_memory: bool = False,
) -> DataLoader:
    """DataLoader over this rank's share (``batch_size`` per rank) with its own RNG.

    The loader's generator is private and reseeded from (seed, epoch) by ``start_epoch``, so
    starting an iterator never draws from torch's global RNG (which DataLoader otherwise does,
    making a resumed run's dropout/noise differ from an uninterrupted one).
    """
    sampler = make_sampler(dataset, dist, shuffle=shuffle, seed=seed, drop_last=drop_last)
    generator = torch.Generator().manual_seed(seed)
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        drop_last=drop_last,
        num_workers=num_workers,
        collate_fn=collate_fn,
        pin_memory=pin_memory,
        generator=generator,
        persistent_workers=False,
    )


def batches_per_epoch(loader: DataLoader) -> int:
    n = loader.sampler.num_samples
    return n // loader.batch_size if loader.drop_last else math.ceil(n / loader.batch_size)


def start_epoch(loader: DataLoader, epoch: int, skip_batches: int = 0) -> None:
    """Set the sample order of ``epoch`` and skip the batches a resumed run already did."""
    loader.sampler.set_epoch(epoch, skip_batches=skip_batches, batch_size=loader.batch_size)
    if loader.generator is not None:
        loader.generator.manual_seed(loader.sampler.seed * 1_000_003 + epoch)


def batches(loader: DataLoader, start_step: int = 0) -> Iterator[tuple[int, object]]:
    """Endless (epoch, batch) stream starting after ``start_step`` optimizer steps.

    ``for step, (epoch, batch) in zip(range(start, total), batches(loader, start)):`` gives a
    resumed run exactly the batches the uninterrupted run had from that step on.
    """
    per_epoch = batches_per_epoch(loader)
    epoch, skip = epoch_position(start_step, per_epoch)
    while True:
        start_epoch(loader, epoch, skip)
        for batch in loader:
            yield epoch, batch
        epoch, skip = epoch + 1, 0


def epoch_position(step: int, batches_per_epoch: int) -> tuple[int, int]:
    """(epoch, batches already done in it) after ``step`` optimizer steps."""
    if batches_per_epoch <= 0:
        raise InputError(None, "an epoch holds no batch: the data set is smaller than one batch")
    return divmod(int(step), int(batches_per_epoch))


def all_reduce_mean(tensor: torch.Tensor, dist: Dist) -> torch.Tensor:
    """Mean of ``tensor`` over ranks (a copy; the input is left as it is)."""
    if dist.world <= 1:
        return tensor
    out = tensor.detach().clone().to(dist.device)
    tdist.all_reduce(out, op=tdist.ReduceOp.SUM)
    return out / dist.world


def any_rank(flag: bool, dist: Dist) -> bool:
    """True when ``flag`` is true on any rank (so all ranks stop at the same step)."""
    if dist.world <= 1:
        return bool(flag)
    t = torch.tensor([1.0 if flag else 0.0], device=dist.device)
    tdist.all_reduce(t, op=tdist.ReduceOp.MAX)
    return bool(t.item() > 0)


def split_batch(global_batch: int, dist: Dist) -> int:
    """Per-rank batch size; the global batch must divide evenly so results match any world size."""
    if global_batch % dist.world:
        raise InputError(None, f"batch size {global_batch} does not divide among {dist.world} processes")
    return global_batch // dist.world


# ---------------------------------------------------------------------------------------------
# Mixed precision


def cpu_has_fast_bf16() -> bool:
    """AMX or AVX512-BF16 present (without them bf16 autocast is far slower than fp32 on CPU)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


class MixedPrecision:
    """Autocast + GradScaler as one object; ``precision``: auto | fp32 | bf16 | fp16.

    auto: bf16 on GPUs that support it, else fp16 (with loss scaling); fp32 on CPU. On CPU
    bf16 is used only when asked for and the CPU has AMX/AVX512-BF16, and fp16 is refused.
    Pass the object in ``save_checkpoint(..., schedulers={"amp": amp})`` to keep the loss scale.
    """

    def __init__(self, device: torch.device | str, precision: str = "auto"):
        self.device = torch.device(device)
        cuda = self.device.type == "cuda"
        if precision not in ("auto", "fp32", "bf16", "fp16"):
            raise InputError(None, f"unknown precision {precision!r} (use auto, fp32, bf16 or fp16)")
        if precision == "auto":
            precision = ("bf16" if torch.cuda.is_bf16_supported() else "fp16") if cuda else "fp32"
        if not cuda and precision == "fp16":
            warnings.warn("fp16 autocast is not used on CPU; training in fp32")
            precision = "fp32"
        if not cuda and precision == "bf16" and not cpu_has_fast_bf16():
            warnings.warn("this CPU has no AMX/AVX512-BF16, where bf16 is slower than fp32; training in fp32")
            precision = "fp32"
        self.precision = precision
        self.dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[precision]
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=precision == "fp16")

    def autocast(self):
        if self.dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self.dtype)

    def backward(self, loss: torch.Tensor) -> None:
        self.scaler.scale(loss).backward()

    def step(
        self,
        loss: torch.Tensor | None,
        optimizer: torch.optim.Optimizer,
        clip_grad_norm: float | None = None,
        parameters=None,
    ) -> float | None:
        """backward (if ``loss`` is given), optional gradient clipping, optimizer step, scale update.

        Returns the gradient norm before clipping when clipping was asked for.
        """
        if loss is not None:
            self.backward(loss)
        norm = None
        if clip_grad_norm is not None:
            self.scaler.unscale_(optimizer)
            params = parameters if parameters is not None else [p for g in optimizer.param_groups for p in g["params"]]
            norm = float(torch.nn.utils.clip_grad_norm_(params, clip_grad_norm))
            if not math.isfinite(norm) and not self.scaler.is_enabled():
                warnings.warn(f"gradient norm is {norm}; this step is skipped")
                optimizer.zero_grad(set_to_none=True)
                return norm
        self.scaler.step(optimizer)
        self.scaler.update()
        return norm

    def state_dict(self) -> dict:
        return {"precision": self.precision, "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {}}

    def load_state_dict(self, state: dict) -> None:
        if state.get("scaler") and self.scaler.is_enabled():
            self.scaler.load_state_dict(state["scaler"])
