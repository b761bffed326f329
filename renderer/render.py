"""Poses -> frames of one dancer, streamed.

    r = Renderer.from_pretrained()             # shipped renderer/weights/default.safetensors
    for rgb in r.render(r.normalize_poses(poses)):   # (H, W, 3) uint8, one at a time
        ...

Each frame is generated from its label map and the previous generated frame (EDN temporal
smoothing; the first from a blank frame), so frames are made one by one with flat memory.
Inference runs under ``inference_mode``. On CPU, precision "auto" and the memory layout, the
threads of a lone chain and the number of streams are chosen by timing them on the machine at
first use (``renderer.autotune``, cached): CPU flags do not tell, bf16 was measured slower than
fp32 for this small-channel network even on an AMX Xeon. On CUDA "auto" is bf16.
"""

from __future__ import annotations

import os
import queue
import threading
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence
from generator.contract import config_check
from generator.contract.config_check import build_checked
from generator.contract.weights import load_into, load_weights

from renderer import autotune
from renderer.chain import SplitChain, run_chain
from renderer.exemplar import ExemplarBank, split_bank
from renderer.labelmap import label_channels, label_map
from renderer.networks import RendererNetConfig, build_net, net_input
from renderer.posenorm import PoseNormalizer, PoseStats

KIND = "renderer"
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "default.safetensors"
# Shipped dancers by name: "default" (best quality, ~28 fps with two streams here) and "fast"
# (the round-2 model: lower quality, ~43 fps, keeps a whole song under real time on 2 cores).
SHIPPED_DANCERS = {"default": DEFAULT_WEIGHTS, "fast": DEFAULT_WEIGHTS.with_name("fast.safetensors")}
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
CHUNK = 120  # frames a stream renders in one go (with ``warmup`` frames before each chunk)
MIN_CHUNK = 30  # a short dance is cut into one chunk per stream, but none under a second


@dataclass
class RendererConfig:
    net: RendererNetConfig = field(default_factory=RendererNetConfig)
    size: int = 256  # square frames, the training size
    label_mode: str = "rgb"  # renderer.labelmap mode

    @classmethod
    def from_dict(cls, d: dict) -> "RendererConfig":
        net = d["net"] if "net" in d else d["generator"]  # "generator": files written before 2026-12-15
        return cls(RendererNetConfig.from_dict(net), int(d["size"]), str(d["label_mode"]))

    def to_dict(self) -> dict:
        return asdict(self)


config_check.register("renderer", RendererConfig, nested={"net": "renderer.net"})


@lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """True when the CPU has AMX or AVX512-BF16. Reported by the benchmarks only: whether bf16 is
    faster for a given network is measured (``renderer.autotune``)."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        flags = []
    if any(f in flags for f in ("amx_bf16", "avx512_bf16")):
        return True
    return torch.backends.cpu.get_cpu_capability().upper().startswith(("AMX", "AVX512_BF16"))


def resolve_device(device: str = "auto") -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(None, "device 'cuda' asked for, but no CUDA GPU is available")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise InputError(None, f"device must be auto, cpu or cuda, got {device!r}")
    return torch.device(device)


def precision_candidates(precision: str, device: torch.device) -> tuple[str, ...]:
    """The precisions to choose from by timing: 'auto' on CPU is fp32 or bf16; anything else is
    one (fp16 on CPU is bf16: CPU autocast has no fast fp16 convs; 'auto' on CUDA is bf16)."""
    if precision not in PRECISIONS:
        raise InputError(None, f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return ("bf16",) if device.type == "cuda" else ("fp32", "bf16")
    if precision == "fp16" and device.type == "cpu":
        return ("bf16",)
    return (precision,)


class Renderer:
    """A trained dancer: ``render(poses)`` streams RGB uint8 frames."""

    def __init__(
        self,
        net: torch.nn.Module,
        config: RendererConfig,
        target_stats: PoseStats | None = None,
        device: str = "auto",
        precision: str = "auto",
        source: str | None = None,
        bank: ExemplarBank | None = None,
    ):
        if bool(config.net.exemplar_channels) != (bank is not None):
            raise ValueError("a renderer with exemplar channels needs its exemplar bank, and only it")
        self.config = config
        self.bank = bank
        self.device = resolve_device(device)
        self.requested_precision = precision
        self._precisions = precision_candidates(precision, self.device)
        self.dtype = DTYPES[self._precisions[0]]  # until ``tune`` has measured
        self.memory_format = torch.channels_last
        self.target_stats = target_stats
        self.source = source
        self.net = net.eval().to(self.device, memory_format=torch.channels_last)
        self.net.requires_grad_(False)
        self._chain: SplitChain | None = None
        self.plan: autotune.Plan | None = None

    @property
    def size(self) -> int:
        return self.config.size

    @property
    def precision(self) -> str:
        """The precision in use (after the first render, the measured one)."""
        return {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[self.dtype]

    # --- how to run on this machine ------------------------------------------------------
    def tune(self) -> autotune.Plan:
        """The plan (precision, layout, threads, streams), measured on first use on a CPU and
        cached per CPU model and weights file; ``plan.reason()`` says what was chosen and why."""
        if self.plan is None:
            threads = max(1, min(torch.get_num_threads(), os.cpu_count() or 1))
            if self.device.type != "cpu":
                plan = autotune.Plan(self._precisions[0], True, threads, 1)
            else:
                digest = autotune.file_digest(self.source) if self.source else None
                key = digest and autotune.cache_key(digest, "cpu", self.requested_precision, threads)
                plan = autotune.load_plan(key) if key else None
                if plan is None:
                    poses = autotune.measurement_poses(self.size, autotune.WARM_FRAMES + autotune.TIMED_FRAMES)
                    plan = autotune.measure(
                        self._configure, lambda n: self._timed_chain(poses, n), self._precisions, threads
                    )
                    if key:
                        autotune.save_plan(key, plan)
            self._configure(plan.precision, plan.channels_last)
            self.plan = plan
        return self.plan

    def _configure(self, precision: str, channels_last: bool) -> None:
        self.dtype = DTYPES[precision]
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.net.to(memory_format=self.memory_format)

    @torch.inference_mode()
    def _timed_chain(self, poses: PoseSequence, n: int) -> Iterator[np.ndarray]:
        yield from self._render_span(poses, 0, n, True)

    @classmethod
    def from_pretrained(
        cls, path: str | os.PathLike | None = None, device: str = "auto", precision: str = "auto"
    ) -> "Renderer":
        """Load a renderer weights file (None: the shipped default dancer; "fast": the shipped
        real-time one; a file of that name in the working folder wins)."""
        if path is None or (str(path) in SHIPPED_DANCERS and not Path(path).exists()):
            path = SHIPPED_DANCERS["default" if path is None else str(path)]
        path = Path(path)
        tensors, config, extra = load_weights(path, KIND)
        try:
            cfg = RendererConfig.from_dict(config)
            label_channels(cfg.label_mode)
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(path, f"renderer config is damaged ({err})") from None
        # Every tensor counted before it is allocated: a hostile config is refused, not built.
        tensors, bank_tensors = split_bank(tensors)
        net = build_checked(path, lambda: build_net(cfg.net), tensors)
        load_into(net, tensors, path)
        bank = None
        if cfg.net.exemplar_channels or bank_tensors:
            if not cfg.net.exemplar_channels:
                raise InputError(path, "holds an exemplar bank but its network takes no exemplar channels")
            try:
                bank = ExemplarBank.from_state(bank_tensors, cfg.size)
            except (ValueError, TypeError) as err:
                raise InputError(path, str(err)) from None
        stats = extra.get("dancer", {}).get("pose_stats")
        return cls(net, cfg, PoseStats.from_dict(stats) if stats else None, device, precision, str(path), bank)

    # --- poses ----------------------------------------------------------------------------
    def normalize_poses(self, poses: PoseSequence) -> PoseSequence:
        """Map any poses into this dancer's frame (EDN global normalization): her image size,
        ankle lines and height. Without stored dancer stats, poses are only rescaled."""
        if self.target_stats is None:
            return rescale(poses, (self.size, self.size))
        return PoseNormalizer.fit(poses, self.target_stats).apply(poses)

    def label(self, keypoints: np.ndarray, confidence: np.ndarray, pose_size: tuple[int, int]) -> torch.Tensor:
        s = self.size
        kp = keypoints * (np.asarray([s / pose_size[0], s / pose_size[1]], np.float32))
        lab = label_map(kp, confidence, (s, s), self.config.label_mode)
        if self.bank is not None:
            lab = np.concatenate([lab, self.bank.warp(kp, confidence)])
        return torch.from_numpy(lab)[None]

    # --- frames ---------------------------------------------------------------------------
    @torch.inference_mode()  # torch's decorator re-enters the mode on each resume; a ``with`` here would leak
    def render(
        self,
        poses: PoseSequence,
        smoothing: bool = True,
        streams: int | None = None,
        chunk: int | None = None,
        warmup: int = 3,
    ) -> Iterator[np.ndarray]:
        """RGB uint8 frames (size x size x 3) one by one, in order. ``smoothing=False`` feeds a
        blank previous frame every time (EDN off), for comparison.

        One chain (``streams=1``, or a dance of at most ``chunk`` frames) of a local-enhancer
        model with a rich label map on a CPU with two or more threads runs split over two threads
        (``renderer.chain.SplitChain``: the label part of the input convs and the global
        generator beside the full-resolution branch); elsewhere frame by frame.

        Each frame waits for the one before it, so one chain cannot use two cores well. With
        ``streams`` > 1 (None: as measured by ``tune``, on CPU usually one per core; 1 on CUDA)
        the dance is cut into chunks of ``chunk`` frames (None: 120, or for a dance shorter than
        120 a stream, one chunk per stream of at least 30 frames), dealt round-robin to that many
        worker threads of one intra-op thread each; a chunk after the first starts ``warmup``
        frames early from a blank frame, which brings its first frame within ~70 dB of an
        unbroken chain. Frames still come out in order, and at most ``streams`` chunks are held
        in memory. A lone chain runs on the intra-op threads ``tune`` measured fastest."""
        poses.validate()
        if (streams is not None and streams < 1) or (chunk is not None and chunk < 1) or warmup < 0:
            raise ValueError("streams and chunk must be >= 1 and warmup >= 0")
        plan = self.tune()
        n = len(poses)
        if streams is None:
            streams = plan.streams
            if chunk is None and 1 < streams and n < streams * CHUNK:
                chunk = max(MIN_CHUNK, -(-n // streams))  # a short song: every stream gets a share
        chunk = chunk or CHUNK
        if streams == 1 or n <= chunk:
            chain = self._split_chain()
            if chain is None:
                yield from self._lone_chain(poses, n, smoothing, min(plan.chain_threads, torch.get_num_threads()))
                return
            for frame in run_chain(chain, lambda t: self._label_at(poses, t), n, smoothing, self._inference):
                yield to_uint8(frame[0])
            return
        yield from self._render_parallel(poses, smoothing, streams, chunk, warmup)

    def _split_chain(self) -> SplitChain | None:
        """The two-thread single chain (``renderer.chain``), where it helps: a CPU with two or
        more threads and a temporal local-enhancer model whose input is mostly label map."""
        cfg = self.config.net
        if (
            self.device.type != "cpu"
            or torch.get_num_threads() < 2
            or not SplitChain.supports(cfg)
            or not SplitChain.pays_off(cfg)
        ):
            return None
        if self._chain is None:
            self._chain = SplitChain(self.net, cfg)
        return self._chain

    def _lone_chain(self, poses: PoseSequence, n: int, smoothing: bool, threads: int) -> Iterator[np.ndarray]:
        threads_before = torch.get_num_threads()
        torch.set_num_threads(threads)  # on a busy box a chain on 2 threads ran 13x slower than on 1
        try:
            yield from self._render_span(poses, 0, n, smoothing)
        finally:
            torch.set_num_threads(threads_before)

    def _autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=self.dtype, enabled=self.dtype != torch.float32)

    @contextmanager
    def _inference(self) -> Iterator[None]:
        with torch.inference_mode(), self._autocast():
            yield

    def _label_at(self, poses: PoseSequence, t: int) -> torch.Tensor:
        lab = self.label(poses.keypoints[t], poses.confidence[t], poses.size)
        return lab.to(self.device).contiguous(memory_format=self.memory_format)

    def _step(self, labels: torch.Tensor, previous: torch.Tensor | None) -> torch.Tensor:
        """The generator on (N, C, S, S) labels and the previous frames (None: blank), as fp32."""
        lab = labels.to(self.device).contiguous(memory_format=self.memory_format)
        with self._autocast():
            return self.net(net_input(lab, previous, self.config.net)).float()

    def _render_span(
        self, poses: PoseSequence, start: int, stop: int, smoothing: bool, warmup: int = 0
    ) -> Iterator[np.ndarray]:
        """Frames start..stop-1 of one chain, first settling over ``warmup`` earlier frames."""
        previous = None
        for t in range(max(0, start - warmup), stop):
            out = self._step(self._label_at(poses, t), previous).clamp_(-1, 1)
            previous = out if smoothing else None
            if t >= start:
                yield to_uint8(out[0])

    def _render_parallel(
        self, poses: PoseSequence, smoothing: bool, streams: int, chunk: int, warmup: int
    ) -> Iterator[np.ndarray]:
        n = len(poses)
        spans = [(a, min(n, a + chunk)) for a in range(0, n, chunk)]
        queues = [queue.Queue(maxsize=chunk) for _ in range(streams)]  # a worker runs at most a chunk ahead
        stop = threading.Event()

        def put(q: queue.Queue, item) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def work(k: int) -> None:
            try:
                with torch.inference_mode():
                    for a, b in spans[k::streams]:
                        for frame in self._render_span(poses, a, b, smoothing, warmup):
                            if not put(queues[k], frame):
                                return
            except BaseException as err:  # handed to the reading thread, which raises it
                put(queues[k], _WorkerError(err))

        threads_before = torch.get_num_threads()
        torch.set_num_threads(1)  # one intra-op thread per stream: 2 x 1 beats 1 x 2 here
        workers = [threading.Thread(target=work, args=(k,), daemon=True, name=f"render-{k}") for k in range(streams)]
        try:
            for w in workers:
                w.start()
            for c, (a, b) in enumerate(spans):
                q = queues[c % streams]
                for _ in range(b - a):
                    item = q.get()
                    if isinstance(item, _WorkerError):
                        raise item.error
                    yield item
        finally:
            stop.set()
            for w in workers:
                w.join()
            torch.set_num_threads(threads_before)

    @torch.inference_mode()
    def render_frame(self, label: torch.Tensor, previous: torch.Tensor | None = None) -> torch.Tensor:
        """One step on tensors: label (N, C, S, S) and previous frame (N, 3, S, S) in [-1, 1]."""
        self.tune()
        return self._step(label, None if previous is None else previous.to(self.device))


class _WorkerError:
    def __init__(self, error: BaseException):
        self.error = error


def to_uint8(img: torch.Tensor) -> np.ndarray:
    """(3, H, W) in [-1, 1] -> (H, W, 3) uint8."""
    return ((img + 1) * 127.5).round_().clamp_(0, 255).to(torch.uint8).permute(1, 2, 0).cpu().numpy()


def rescale(poses: PoseSequence, size: tuple[int, int]) -> PoseSequence:
    sx, sy = size[0] / poses.size[0], size[1] / poses.size[1]
    kp = poses.keypoints * np.asarray([sx, sy], np.float32)
    return poses.replace(keypoints=kp, size=size)
