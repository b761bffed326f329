"""A sequence discriminator on motion windows, conditioned on the music and the style.

Why: with L1 alone, whatever the music leaves uncertain (which way the dancer steps, which
arm leads) is averaged away, and the average of many dances is a body standing still with
its arms waving. The discriminator sees a window of poses (relative to where the window
starts, so travel counts), their velocities, the music features and the style, and says
per time step whether it is a real choreography; the generator is trained to fool it
(hinge loss, spectral norm on every layer; a temporal PatchGAN).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from generator.contract.constants import N_FEATURES
from generator.model import POSE_DIM
from generator.contract.skeleton import J


@dataclass
class MotionDiscriminatorConfig:
    channels: int = 64
    layers: int = 4  # temporal convs; every other one halves the time axis
    kernel: int = 5
    lr: float = 4e-4
    betas: tuple = (0.5, 0.9)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d


def motion_input(
    dance: torch.Tensor, music: torch.Tensor, style: torch.Tensor, n_styles: int, fps: float
) -> torch.Tensor:
    """(B, C, T) discriminator input: poses relative to the window's first mid hip, velocities
    (body heights per 0.1 s), music features and the style as one-hot."""
    B, T, _ = dance.shape
    onehot = F.one_hot(style.long(), n_styles).to(dance.dtype)[:, None, :].expand(B, T, n_styles)
    return torch.cat([_motion(dance, fps), music, onehot], -1).transpose(1, 2)


def _motion(dance: torch.Tensor, fps: float) -> torch.Tensor:
    """(B, T, 84): poses relative to the window's first mid hip (so travel counts) and
    velocities in body heights per 0.1 s."""
    joints = dance.unflatten(-1, (-1, 2))
    rel = (joints - joints[:, :1, J["mid_hip"]][:, :, None]).flatten(2)
    vel = torch.cat([torch.zeros_like(dance[:, :1]), dance[:, 1:] - dance[:, :-1]], 1) * fps / 10
    return torch.cat([rel, vel], -1)


def _temporal_convs(channels_in: int, cfg: "MotionDiscriminatorConfig", norm=lambda conv: conv) -> list[nn.Module]:
    """cfg.layers 1-D convs with leaky ReLUs; every other one halves the time axis."""
    layers, ch = [], channels_in
    for i in range(cfg.layers):
        layers += [
            norm(nn.Conv1d(ch, cfg.channels, cfg.kernel, stride=2 if i % 2 else 1, padding=cfg.kernel // 2)),
            nn.LeakyReLU(0.2),
        ]
        ch = cfg.channels
    return layers


class MotionDiscriminator(nn.Module):
    def __init__(self, n_styles: int, cfg: MotionDiscriminatorConfig | None = None):
        super().__init__()
        self.cfg = cfg or MotionDiscriminatorConfig()
        self.n_styles = n_styles
        layers = _temporal_convs(2 * POSE_DIM + N_FEATURES + n_styles, self.cfg, spectral_norm)
        self.net = nn.Sequential(*layers, spectral_norm(nn.Conv1d(self.cfg.channels, 1, 3, padding=1)))

    def forward(self, dance, music, style, fps: float) -> torch.Tensor:
        """(B, T') logits: > 0 = looks like a real dance to this music in this style."""
        return self.net(motion_input(dance, music, style, self.n_styles, fps)).squeeze(1)


class MotionStyleClassifier(nn.Module):
    """Tells the style of a motion window from the motion alone (no music, no style input).

    Why: the discriminator is told the style, so it can pass a dance that is real-looking but of
    the wrong style. This critic is trained on the choreographies only and the generator is
    trained to be classified as the style it was asked for (an auxiliary-classifier loss), which
    pulls the styles apart where the regression losses blur them.
    """

    def __init__(self, n_styles: int, cfg: MotionDiscriminatorConfig | None = None):
        super().__init__()
        self.cfg = cfg or MotionDiscriminatorConfig()
        self.features = nn.Sequential(*_temporal_convs(2 * POSE_DIM, self.cfg))
        self.head = nn.Linear(self.cfg.channels, n_styles)

    def forward(self, dance: torch.Tensor, fps: float) -> torch.Tensor:
        """(B, n_styles) logits of a (B, T, 42) window."""
        return self.head(self.features(_motion(dance, fps).transpose(1, 2)).mean(-1))


def discriminator_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    return F.relu(1 - real_logits).mean() + F.relu(1 + fake_logits).mean()


def generator_adv_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    return -fake_logits.mean()
