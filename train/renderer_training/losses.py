"""Renderer losses: LSGAN, discriminator feature matching, optional VGG19 perceptual loss
(from a local weights file only), L1 and SSIM. Each has a weight and an off switch."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from generator.contract.errors import InputError


@dataclass
class LossConfig:
    l1: bool = True
    l1_weight: float = 10.0
    ssim: bool = True
    ssim_weight: float = 5.0
    ssim_window: int = 7
    gan: bool = True
    gan_weight: float = 1.0
    gan_start: int = 0  # step at which the adversarial terms switch on
    feature_matching: bool = True
    feature_matching_weight: float = 10.0
    temporal_gan: bool = True  # EDN's temporal discriminator on consecutive pairs
    temporal_weight: float = 1.0
    vgg: bool = False  # switched on when a local VGG19 weights file is given
    vgg_weight: float = 10.0
    figure: bool = True  # extra L1 on the dancer's own pixels (needs the folder's masks/)
    figure_weight: float = 20.0
    figure_mse_weight: float = 0.0  # + squared error on the figure: what figure PSNR measures, so the
    # few large errors (a lost forearm) weigh more than under L1
    figure_ssim_weight: float = 0.0  # + 1 - SSIM averaged over the figure: the plain SSIM term is
    # a frame's mean, nine tenths of it an easy background
    figure_dilate: int = 5  # mask dilation in pixels, as the figure-PSNR metric uses
    part_weight: float = 0.0  # head and hands count (1 + this) times the rest of the figure
    face_weight: float = 10.0  # L1 + (1 - SSIM) on the face window (a renderer with a face enhancer)


def lsgan_loss(outputs: list[list[torch.Tensor]], real: bool) -> torch.Tensor:
    """Least-squares GAN loss summed over discriminator scales (last item = patch map)."""
    target = 1.0 if real else 0.0
    return sum(F.mse_loss(feats[-1], torch.full_like(feats[-1], target)) for feats in outputs)


def feature_matching_loss(fake: list[list[torch.Tensor]], real: list[list[torch.Tensor]]) -> torch.Tensor:
    """pix2pixHD's L1 between the discriminator's hidden features of real and fake,
    averaged over layers and scales."""
    num_d = len(fake)
    total = 0.0
    for f_scale, r_scale in zip(fake, real):
        n = len(f_scale) - 1
        for f, r in zip(f_scale[:-1], r_scale[:-1]):
            total = total + F.l1_loss(f, r.detach()) * (4.0 / (n + 1)) / num_d
    return total


def ssim_map(a: torch.Tensor, b: torch.Tensor, window: int = 7) -> torch.Tensor:
    """Per-pixel SSIM (B, C, H, W) of images in [-1, 1] (computed on [0, 1])."""
    return kornia.metrics.ssim((a + 1) / 2, (b + 1) / 2, window)


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 7) -> torch.Tensor:
    """Mean SSIM of images in [-1, 1] (computed on [0, 1])."""
    return ssim_map(a, b, window).mean()


def ssim_loss(a: torch.Tensor, b: torch.Tensor, window: int = 7) -> torch.Tensor:
    return 1.0 - ssim(a, b, window)


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """PSNR in dB of images in [-1, 1] (peak 1 on [0, 1])."""
    mse = F.mse_loss((a + 1) / 2, (b + 1) / 2)
    return -10 * torch.log10(mse.clamp_min(1e-10))


# --- VGG19 perceptual loss -------------------------------------------------------------------

VGG19_LAYOUT = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512]
VGG_SLICES = (2, 7, 12, 21, 30)  # relu1_1, relu2_1, relu3_1, relu4_1, relu5_1 (torchvision indices)
VGG_LAYER_WEIGHTS = (1 / 32, 1 / 16, 1 / 8, 1 / 4, 1.0)


class VGG19Features(nn.Module):
    """VGG19's convolutional trunk with torchvision's parameter names ("features.N.weight"),
    so a converted torchvision checkpoint loads; returns the five relu_x_1 maps."""

    def __init__(self):
        super().__init__()
        layers, cin = [], 3
        for v in VGG19_LAYOUT:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(cin, v, 3, padding=1), nn.ReLU(inplace=False)]
                cin = v
        self.features = nn.Sequential(*layers[: VGG_SLICES[-1]])
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, x):
        x = ((x + 1) / 2 - self.mean) / self.std
        out, start = [], 0
        for end in VGG_SLICES:
            x = self.features[start:end](x)
            out.append(x)
            start = end
        return out

    @classmethod
    def from_file(cls, path: str | Path) -> "VGG19Features":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        path = Path(path)
        if not path.is_file():
            raise InputError(path, "VGG19 weights file not found")
        try:
            tensors = load_file(str(path))
        except (SafetensorError, OSError, ValueError) as err:
            raise InputError(path, f"not a readable safetensors file ({err})") from None
        net = cls()
        own = net.state_dict()
        wanted = {k: v for k, v in tensors.items() if k in own}
        missing = [k for k in own if k not in wanted and k not in ("mean", "std")]
        if missing:
            raise InputError(path, f"not VGG19 weights in torchvision naming: missing {missing[:3]}")
        try:
            net.load_state_dict({**own, **wanted})
        except RuntimeError as err:
            raise InputError(path, f"VGG19 weights have the wrong shapes ({str(err).splitlines()[-1]})") from None
        net.requires_grad_(False)
        return net.eval()


class VGGLoss(nn.Module):
    def __init__(self, vgg: VGG19Features):
        super().__init__()
        self.vgg = vgg

    def forward(self, fake, real):
        fake_f, real_f = self.vgg(fake), self.vgg(real)
        return sum(w * F.l1_loss(f, r.detach()) for w, f, r in zip(VGG_LAYER_WEIGHTS, fake_f, real_f))


def reconstruction_loss(
    fake: torch.Tensor,
    real: torch.Tensor,
    cfg: LossConfig,
    vgg: VGGLoss | None = None,
    figure: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """The non-adversarial terms, weighted; keys name each term for the log. ``figure`` is an
    optional (B, 1, H, W) 0/1 mask of the dancer: the figure is a tenth of the frame, so a plain
    mean spends most of the L1 on a background that is easy anyway."""
    out = {}
    if cfg.l1 and cfg.l1_weight:
        out["l1"] = cfg.l1_weight * F.l1_loss(fake, real)
    if cfg.figure and (cfg.figure_weight or cfg.figure_mse_weight) and figure is not None:
        diff, area = fake - real, (figure > 0).sum().clamp_min(1.0)  # figure may carry part weights
        out["figure"] = (
            cfg.figure_weight * (diff.abs().mean(1, keepdim=True) * figure).sum()
            + cfg.figure_mse_weight * (diff.square().mean(1, keepdim=True) * figure).sum()
        ) / area
    figure_ssim = cfg.figure and cfg.figure_ssim_weight and figure is not None
    if figure_ssim or (cfg.ssim and cfg.ssim_weight):  # one SSIM map serves both terms
        smap = ssim_map(fake, real, cfg.ssim_window)
    if figure_ssim:
        out["figure_ssim"] = (
            cfg.figure_ssim_weight * ((1 - smap.mean(1, keepdim=True)) * figure).sum() / figure.sum().clamp_min(1.0)
        )
    if cfg.ssim and cfg.ssim_weight:
        out["ssim"] = cfg.ssim_weight * (1.0 - smap.mean())
    if cfg.vgg and vgg is not None and cfg.vgg_weight:
        out["vgg"] = cfg.vgg_weight * vgg(fake, real)
    return out
