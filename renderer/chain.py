"""One temporal chain of a local-enhancer renderer, on two CPU threads.

Each frame waits for the one before it, and a chain of 8-16-channel convs does not keep two
cores busy with intra-op threads (here 2 threads do a frame in ~0.7x the time of one). But the
first convs are linear in their input, and most of that input (the label map and the body
texture, 15 of 18 channels for the default dancer) does not depend on the previous frame. So
``SplitChain`` splits each input conv in two: the label part of frame t+1 is made on a helper
thread while the main thread still finishes frame t, and the global generator runs on the
helper beside the full-resolution branch (the main thread draws the label maps meanwhile).
Only the previous-frame part of the input convs stays on the chain's critical path. Each thread runs one intra-op thread, so
no idle OpenMP team spins on a core the other thread needs. The frames are the plain network's
up to float rounding (``tests/test_renderer_chain.py``).
"""

from __future__ import annotations

import queue
import threading
from contextlib import AbstractContextManager
from typing import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import nn

from renderer.networks import BodyTexture, CompositeGenerator, RendererNetConfig, LocalEnhancer, blank_frame


def _full_weight(conv: nn.Module) -> tuple[torch.Tensor, torch.Tensor, nn.Conv2d]:
    """Weight, bias and the KxK conv of an input conv, a factorised one (1x1 then KxK) folded back."""
    if isinstance(conv, nn.Sequential):  # input_rank: the 1x1 conv commutes with the padding
        reduce, kxk = conv
        w = torch.einsum("orhw,ri->oihw", kxk.weight, reduce.weight[:, :, 0, 0])
        return w, kxk.bias, kxk
    return conv.weight, conv.bias, conv


def _conv_like(template: nn.Conv2d, weight: torch.Tensor, bias: torch.Tensor | None) -> nn.Conv2d:
    conv = nn.Conv2d(
        weight.shape[1],
        weight.shape[0],
        template.kernel_size,
        template.stride,
        template.padding,
        bias=bias is not None,
        padding_mode=template.padding_mode,
    )
    with torch.no_grad():
        conv.weight.copy_(weight)
        if bias is not None:
            conv.bias.copy_(bias)
    return conv.to(weight.device, memory_format=torch.channels_last).requires_grad_(False)


def split_input_conv(conv: nn.Module, cfg: RendererNetConfig) -> tuple[nn.Conv2d, nn.Conv2d]:
    """(label + texture part with the bias, previous-frame part) of an input conv, whose input
    channels are [label, previous frame, texture]."""
    w, b, kxk = _full_weight(conv)
    lc, pc = cfg.label_channels, cfg.output_channels
    static = torch.cat([w[:, :lc], w[:, lc + pc :]], 1)
    return _conv_like(kxk, static, b), _conv_like(kxk, w[:, lc : lc + pc], None)


class SplitChain:
    """The pieces of a (composite, textured) local-enhancer generator that the two threads run."""

    def __init__(self, generator: nn.Module, cfg: RendererNetConfig):
        self.cfg = cfg
        self.composite = generator if isinstance(generator, CompositeGenerator) else None
        net = generator.net if self.composite is not None else generator
        self.texture = net if isinstance(net, BodyTexture) else None
        core = net.net if self.texture is not None else net
        if not isinstance(core, LocalEnhancer) or not self.supports(cfg):
            raise ValueError("SplitChain needs a temporal local-enhancer generator")
        self.core = core
        self.local_static, self.local_prev = split_input_conv(core.down[0], cfg)
        self.global_static, self.global_prev = split_input_conv(core.global_net.head[0], cfg)

    @staticmethod
    def supports(cfg: RendererNetConfig) -> bool:
        return cfg.local_enhancer and cfg.temporal

    @staticmethod
    def pays_off(cfg: RendererNetConfig) -> bool:
        """Whether moving the label part off the chain is worth a second thread: it must be
        most of the input convs' input. Measured here: the default dancer (15 label + texture
        channels against 3) 27.3 fps split against 24.3 on 2 intra-op threads; the rgb
        `fast` one (3 against 3) 31.6 against 38.0. A factorised input conv (``input_rank``)
        is folded back to full for the split, which costs more than the split saves (network:
        27.6 against 31.9 fps for the rank-8 default)."""
        return cfg.label_channels + cfg.texture_channels >= 2 * cfg.output_channels and not cfg.input_rank

    def label_part(self, label: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, tuple | None]:
        """The input convs' label + texture part (full resolution, half resolution), and for
        a composite what it draws over (None without an exemplar) with the label itself (its
        face enhancer finds the head there)."""
        x = label if self.texture is None else torch.cat([label, self.texture.sample(label)], 1)
        under = None
        if self.composite is not None:
            under = (self.composite.under(label), label)
        return self.local_static(x), self.global_static(F.avg_pool2d(x, 2)), under

    def coarse(self, half_part: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        """The global generator's last features."""
        return self.core.global_net.head[1:](half_part + self.global_prev(F.avg_pool2d(previous, 2)))

    def fine(self, full_part: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
        """The local branch's first features (input conv, norm, ReLU)."""
        return self.core.down[1:3](full_part + self.local_prev(previous))

    def local(self, fine: torch.Tensor) -> torch.Tensor:
        """The local branch's half-resolution features (they do not wait for the global net)."""
        return self.core.down[3:](fine)

    def finish(
        self, fine: torch.Tensor, local: torch.Tensor, coarse: torch.Tensor, under: tuple | None = None
    ) -> torch.Tensor:
        out = self.core.combine(fine, local, coarse)
        if self.composite is None:
            return out
        return self.composite.draw(out, under[1], under[0])


LABELS_AHEAD = 2


class _Stopped(Exception):
    """The reader went away or the other thread failed: wind down."""


def run_chain(
    chain: SplitChain,
    labels: Callable[[int], torch.Tensor],
    n: int,
    smoothing: bool,
    context: Callable[[], AbstractContextManager],
) -> Iterator[torch.Tensor]:
    """Frames 0..n-1 as (1, 3, S, S) fp32 tensors in [-1, 1], each made from the one before
    (``smoothing``) or from a blank frame. ``labels(t)`` gives frame t's label map; it is
    called on the main chain thread, ``LABELS_AHEAD`` frames ahead, in the time the global
    generator runs on the helper (that balances the two threads). ``context()`` is entered in
    both threads (inference mode and autocast are per thread in torch)."""
    stop = threading.Event()
    failures: list[BaseException] = []
    previous_frames: queue.Queue = queue.Queue(maxsize=2)  # main -> helper, for the global generator
    full_parts: queue.Queue = queue.Queue(maxsize=2)  # helper -> main, the next frame's label part (+ under)
    coarse_parts: queue.Queue = queue.Queue(maxsize=2)  # helper -> main, the global features
    frames: queue.Queue = queue.Queue(maxsize=8)  # main -> reader
    label_maps: queue.Queue = queue.Queue(maxsize=LABELS_AHEAD + 1)  # main -> helper

    def get(q: queue.Queue):
        while not stop.is_set():
            try:
                return q.get(timeout=0.1)
            except queue.Empty:
                continue
        raise _Stopped

    def put(q: queue.Queue, item) -> None:
        while not stop.is_set():
            try:
                return q.put(item, timeout=0.1)
            except queue.Full:
                continue
        raise _Stopped

    def guarded(work: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                with context():
                    work()
            except _Stopped:
                pass
            except BaseException as err:  # the reader raises it
                failures.append(err)
                stop.set()

        return run

    def helper() -> None:
        full, half, under = chain.label_part(get(label_maps))
        put(full_parts, (full, under))
        for t in range(n):
            put(coarse_parts, chain.coarse(half, get(previous_frames)))
            if t + 1 < n:
                full, half, under = chain.label_part(get(label_maps))
                put(full_parts, (full, under))

    def main() -> None:
        for t in range(min(n, LABELS_AHEAD)):
            put(label_maps, labels(t))
        blank = previous = None
        for t in range(n):
            full, under = get(full_parts)
            if previous is None:
                if blank is None:
                    blank = blank_frame(full, chain.cfg)
                previous = blank
            put(previous_frames, previous)
            fine = chain.fine(full, previous)
            if t + LABELS_AHEAD < n:  # drawn here, while the helper runs the global generator
                put(label_maps, labels(t + LABELS_AHEAD))
            local = chain.local(fine)
            frame = chain.finish(fine, local, get(coarse_parts), under).float().clamp_(-1, 1)
            put(frames, frame)
            previous = frame if smoothing else None

    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)  # one intra-op thread each: no OpenMP team spins idle
    workers = [
        threading.Thread(target=guarded(helper), daemon=True, name="render-helper"),
        threading.Thread(target=guarded(main), daemon=True, name="render-chain"),
    ]
    try:
        for w in workers:
            w.start()
        for _ in range(n):
            try:
                yield get(frames)
            except _Stopped:
                raise failures[0] from None
    finally:
        stop.set()
        for w in workers:
            w.join()
        torch.set_num_threads(threads_before)
