"""The weights file a trained renderer ships as: its network, config and the dancer's pose stats."""
from __future__ import annotations

from pathlib import Path

import torch

from generator.contract.weights import save_weights
from renderer.posenorm import PoseStats
from renderer.render import KIND, RendererConfig
from train.renderer_training.data import DancerFrames


def export(gen: torch.nn.Module, rcfg: RendererConfig, data: DancerFrames, path: str | Path,
           dtype: torch.dtype | None = None, training: dict | None = None) -> None:
    """The weights file the Renderer loads: G, its config, the dancer's pose stats."""
    dancer = {"pose_stats": PoseStats.of(data.poses).to_dict(), "label_mode": rcfg.label_mode,
              "size": rcfg.size, "source": str(data.folder), "appearance": data.meta.get("appearance")}
    save_weights(path, gen.state_dict(), KIND, rcfg.to_dict(), extra={"dancer": dancer, "training": training or {}},
                 dtype=dtype)
