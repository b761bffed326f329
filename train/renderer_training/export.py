"""The weights file a trained renderer ships as: its network, config and the dancer's pose stats."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from generator.contract.weights import save_weights
from renderer.posenorm import PoseStats
from renderer.render import KIND, RendererConfig
from train.renderer_training.data import DancerFrames


def export(
    gen: torch.nn.Module,
    rcfg: RendererConfig,
    data: DancerFrames,
    path: str | Path,
    dtype: torch.dtype | None = None,
    training: dict | None = None,
) -> None:
    """The weights file the Renderer loads: G, its config, the dancer's pose stats (and its
    exemplar bank, when the network takes exemplar channels)."""
    dancer = {
        "pose_stats": PoseStats.of(data.poses).to_dict(),
        "label_mode": rcfg.label_mode,
        "size": rcfg.size,
        "source": str(data.folder),
        "appearance": data.meta.get("appearance"),
    }
    tensors = dict(gen.state_dict())
    if rcfg.net.exemplar_channels:  # the bank ships inside the weights file
        tensors.update({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in data.bank.state().items()})
    save_weights(path, tensors, KIND, rcfg.to_dict(), extra={"dancer": dancer, "training": training or {}}, dtype=dtype)
