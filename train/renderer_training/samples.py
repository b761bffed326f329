"""What a renderer in training makes of held-out frames: sequences generated frame by frame
(each from the previous generated one), their SSIM / PSNR, and sample grids."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from renderer.networks import RendererNetConfig, net_input
from train.renderer_training.losses import psnr, ssim
from train.renderer_training.data import DancerFrames, resize_to


def set_plate(gen: torch.nn.Module, plate: torch.Tensor | None) -> None:
    """Give a composite generator this frame's view of the room (None: its own plate)."""
    if hasattr(gen, "plate"):
        gen.plate = plate


@torch.no_grad()
def generate_sequence(
    gen, labels: torch.Tensor, gcfg: RendererNetConfig, plates: torch.Tensor | None = None
) -> torch.Tensor:
    """Frames (T, 3, S, S) made one by one, each from the previous generated frame
    (``plates``: each frame's view of the room, for a moving crop)."""
    out, prev = [], None
    for t in range(labels.shape[0]):
        lab = labels[t : t + 1].contiguous(memory_format=torch.channels_last)
        set_plate(gen, None if plates is None else resize_to(plates[t : t + 1], lab.shape[-1]))
        prev = gen(net_input(lab, prev, gcfg))
        out.append(prev)
    set_plate(gen, None)
    return torch.cat(out)


def evaluate(gen, data: DancerFrames, idx: np.ndarray, gcfg: RendererNetConfig, size: int) -> tuple[float, float]:
    if len(idx) == 0:
        return float("nan"), float("nan")
    labels, images = data.batch(idx[idx > 0])
    labels, images = resize_to(labels[:, 1], size), resize_to(images[:, 1], size)
    was = gen.training
    gen.eval()
    fake = generate_sequence(gen, labels, gcfg, data.plate_batch(idx[idx > 0]))
    gen.train(was)
    return float(ssim(fake, images)), float(psnr(fake, images))


def save_samples(path: Path, gen, data: DancerFrames, idx: np.ndarray, gcfg: RendererNetConfig, size: int) -> None:
    """A grid: one row per sample, label | generated | real."""
    labels, images = data.batch(idx)
    labels, images = resize_to(labels.flatten(0, 1), size), resize_to(images.flatten(0, 1), size)
    was = gen.training
    gen.eval()
    with torch.no_grad():
        plates = data.plate_batch(np.stack([idx - 1, idx], 1))  # the frames data.batch pairs
        plates = None if plates is None else plates.flatten(0, 1)
        fake = torch.cat(
            [
                generate_sequence(gen, labels[i : i + 2], gcfg, None if plates is None else plates[i : i + 2])[1:]
                for i in range(0, len(labels), 2)
            ]
        )
    gen.train(was)
    rows = [torch.cat([labels[2 * i + 1, :3], fake[i], images[2 * i + 1]], 2) for i in range(len(fake))]
    grid = ((torch.cat(rows, 1) + 1) * 127.5).clamp(0, 255).byte().permute(1, 2, 0).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
