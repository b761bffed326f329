"""The renderer's critics in training (pix2pixHD): ``MultiscaleDiscriminator`` runs ``num_d``
PatchGANs on an image pyramid and returns every layer's features (for feature matching); the
temporal discriminator is the same class fed two consecutive frames, the face discriminator
the same on the face window. Nothing of them ships: the weights file holds the generator only."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from renderer.networks import InstanceNorm


@dataclass
class DiscriminatorConfig:
    input_channels: int = 6  # label + image (temporal D: 2 labels + 2 images)
    ndf: int = 16
    n_layers: int = 3
    num_d: int = 2
    max_channels: int = 128


class NLayerDiscriminator(nn.Module):
    """PatchGAN (70x70 at n_layers 3) returning the output of every layer."""

    def __init__(self, cfg: DiscriminatorConfig):
        super().__init__()
        ch = lambda i: min(cfg.ndf * 2**i, cfg.max_channels)  # noqa: E731
        layers = [nn.Sequential(nn.Conv2d(cfg.input_channels, cfg.ndf, 4, 2, 2), nn.LeakyReLU(0.2, True))]
        for i in range(1, cfg.n_layers):
            layers.append(nn.Sequential(nn.Conv2d(ch(i - 1), ch(i), 4, 2, 2), InstanceNorm(), nn.LeakyReLU(0.2, True)))
        last = cfg.n_layers
        layers.append(
            nn.Sequential(nn.Conv2d(ch(last - 1), ch(last), 4, 1, 2), InstanceNorm(), nn.LeakyReLU(0.2, True))
        )
        layers.append(nn.Conv2d(ch(last), 1, 4, 1, 2))
        self.layers = nn.ModuleList(layers)

    def forward(self, x) -> list[torch.Tensor]:
        feats = []
        for layer in self.layers:
            x = layer(x)
            feats.append(x)
        return feats


class MultiscaleDiscriminator(nn.Module):
    """``num_d`` PatchGANs at scales 1, 1/2, 1/4...; returns one feature list per scale
    (the last item of each list is that scale's real/fake map)."""

    def __init__(self, cfg: DiscriminatorConfig):
        super().__init__()
        self.cfg = cfg
        self.nets = nn.ModuleList(NLayerDiscriminator(cfg) for _ in range(cfg.num_d))

    def forward(self, x) -> list[list[torch.Tensor]]:
        out = []
        for i, net in enumerate(self.nets):
            if i:
                x = F.avg_pool2d(x, 3, stride=2, padding=1, count_include_pad=False)
            out.append(net(x))
        return out
