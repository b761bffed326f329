"""The renderer's image networks: a simplified pix2pixHD (Wang et al. 2018) with the
Everybody-Dance-Now temporal input (Chan et al. 2019).

``GlobalGenerator``: 7x7 (configurable) conv, ``n_downsample`` stride-2 convs, residual blocks
at the bottleneck, then transposed-conv or resize-then-conv upsampling (the latter avoids
checkerboards), a final conv and tanh; instance norm throughout. With ``temporal`` the input
is the label map concatenated with the previously generated frame. ``LocalEnhancer`` wraps a
global generator run at half resolution for 2x output. ``CompositeGenerator`` has either one
draw only the dancer (colour and alpha) over a learned background plate of the dancer's room,
since the camera is fixed (as in EDN's footage): the room then costs the network nothing and
cannot flicker. The discriminators, which only training needs, are
``train.renderer_training.discriminators``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from generator.contract import config_check
from renderer.exemplar import EXEMPLAR_CHANNELS
from renderer.labelmap import BODY_PARTS, label_channels

EXEMPLAR_ALPHA_BIAS = -1.5  # alpha 0.05 at first over a warped exemplar
HEAD_RAMP_CHANNEL = label_channels("rgb") + list(BODY_PARTS).index("head")  # in "fields" labels


@dataclass
class RendererNetConfig:
    label_channels: int = 3  # 3 for an RGB stick figure, 20 for one channel per limb
    output_channels: int = 3
    temporal: bool = True  # EDN: input also holds the previous generated frame
    ngf: int = 8
    n_downsample: int = 4
    n_blocks: int = 3
    max_channels: int = 128  # cap, so deep levels stay cheap
    outer_kernel: int = 5  # first and last conv (pix2pixHD: 7; 5 is as good here and faster)
    upsample: str = "transpose"  # "transpose" (pix2pixHD) or "resize" (nearest + 3x3 conv)
    padding: str = "reflect"  # "reflect" (pix2pixHD) or "zeros" (a little faster)
    local_enhancer: bool = False  # 2x output with a full-resolution branch
    ngf_local: int = 8
    composite: bool = False  # draw the dancer (RGB + alpha) over a learned background plate
    background_size: int = 256  # the plate's side (= the frame size) when composite
    texture_channels: int = 0  # > 0: a learned texture in the body frame ("fields" labels only)
    texture_size: int = 256
    input_rank: int = 0  # > 0: the first convs see the input through a 1x1 conv to this many channels
    fine_skip: bool = False  # local enhancer: a 1x1 conv from its first full-res features to its last
    exemplar_channels: int = 0  # of label_channels, the last ones: a bank frame warped onto the pose
    face_window: float = 0.0  # > 0: EDN's face enhancer on a window of this share of the side
    ngf_face: int = 16

    @property
    def figure_channels(self) -> int:
        """Label channels drawn from the pose (the stick figure and its fields)."""
        return self.label_channels - self.exemplar_channels

    @property
    def input_channels(self) -> int:
        return self.label_channels + (self.output_channels if self.temporal else 0)

    @classmethod
    def from_dict(cls, d: dict) -> "RendererNetConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown renderer network config keys {sorted(unknown)}")
        return cls(**d)

    @property
    def network_inputs(self) -> int:
        """Channels of the first convs: the input, plus the sampled body texture."""
        return self.input_channels + self.texture_channels

    @property
    def network_outputs(self) -> int:
        """Channels of the final conv: the image, plus alpha when compositing."""
        return self.output_channels + int(self.composite)


config_check.register("renderer.net", RendererNetConfig)  # the weights' config schema, from these fields


class InstanceNorm(nn.Module):
    """pix2pixHD's instance norm (no affine, no running stats) that keeps channels_last.

    torch's InstanceNorm2d hands back an NCHW tensor (so every later conv runs NCHW) and takes
    2.4x as long here. Group norm with one group per channel is the same function, but its
    channels_last kernel sums squares, which cancels catastrophically when a channel's mean
    dwarfs its spread (0.5 off at mean 5, std 0.01); the norm ignores a shift, so each channel is
    first shifted by one of its own values, which keeps it as exact as instance_norm. Small maps
    (the bottleneck) take torch's two-pass var_mean instead: there one kernel launch dominates."""

    SMALL = 1024  # H * W at or below which var_mean is faster

    def __init__(self, eps: float = 1e-5):
        super().__init__()
        self.eps = eps

    def forward(self, x):
        if x.dim() != 4 or not x.is_contiguous(memory_format=torch.channels_last):
            return F.instance_norm(x, eps=self.eps)
        if x.shape[2] * x.shape[3] <= self.SMALL:
            var, mean = torch.var_mean(x, dim=(2, 3), keepdim=True, correction=0)
            return (x - mean) * torch.rsqrt(var + self.eps)
        return F.group_norm(x - x[:, :, :1, :1], x.shape[1], eps=self.eps)


def _norm(channels: int) -> nn.Module:
    return InstanceNorm()


def _conv(cin, cout, k, stride=1, padding_mode="reflect") -> nn.Conv2d:
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, padding_mode=padding_mode)


class ResnetBlock(nn.Module):
    def __init__(self, channels: int, padding_mode: str = "reflect"):
        super().__init__()
        self.block = nn.Sequential(
            _conv(channels, channels, 3, padding_mode=padding_mode),
            _norm(channels),
            nn.ReLU(True),
            _conv(channels, channels, 3, padding_mode=padding_mode),
            _norm(channels),
        )

    def forward(self, x):
        return x + self.block(x)


def _input_conv(cfg: RendererNetConfig, cout: int, padding_mode: str) -> nn.Module:
    """The KxK conv on the network input. With ``input_rank`` it is factorised as a 1x1 conv
    to ``input_rank`` channels, then the KxK conv: with many smooth label channels the full
    conv is the costliest layer at full resolution, and its weights are close to low rank."""
    if not cfg.input_rank or cfg.input_rank >= cfg.network_inputs:
        return _conv(cfg.network_inputs, cout, cfg.outer_kernel, padding_mode=padding_mode)
    return nn.Sequential(
        nn.Conv2d(cfg.network_inputs, cfg.input_rank, 1, bias=False),
        _conv(cfg.input_rank, cout, cfg.outer_kernel, padding_mode=padding_mode),
    )


def _up(cin: int, cout: int, mode: str, padding_mode: str) -> list[nn.Module]:
    if mode == "transpose":
        return [nn.ConvTranspose2d(cin, cout, 3, stride=2, padding=1, output_padding=1)]
    if mode == "resize":
        return [nn.Upsample(scale_factor=2, mode="nearest"), _conv(cin, cout, 3, padding_mode=padding_mode)]
    raise ValueError(f"upsample must be 'transpose' or 'resize', got {mode!r}")


def _channels(cfg: RendererNetConfig, level: int, ngf: int | None = None) -> int:
    return min((ngf or cfg.ngf) * 2**level, cfg.max_channels)


class GlobalGenerator(nn.Module):
    """pix2pixHD's global generator. ``head`` gives the last feature map before the output
    conv (used by the local enhancer); ``forward`` gives the image in [-1, 1]."""

    def __init__(self, cfg: RendererNetConfig):
        super().__init__()
        self.cfg = cfg
        pm = "zeros" if cfg.padding == "zeros" else "reflect"
        layers: list[nn.Module] = [_input_conv(cfg, cfg.ngf, pm), _norm(cfg.ngf), nn.ReLU(True)]
        for i in range(cfg.n_downsample):
            a, b = _channels(cfg, i), _channels(cfg, i + 1)
            layers += [_conv(a, b, 3, stride=2, padding_mode=pm), _norm(b), nn.ReLU(True)]
        bottleneck = _channels(cfg, cfg.n_downsample)
        layers += [ResnetBlock(bottleneck, pm) for _ in range(cfg.n_blocks)]
        for i in reversed(range(cfg.n_downsample)):
            a, b = _channels(cfg, i + 1), _channels(cfg, i)
            layers += _up(a, b, cfg.upsample, pm) + [_norm(b), nn.ReLU(True)]
        self.head = nn.Sequential(*layers)
        self.out = nn.Sequential(_conv(cfg.ngf, cfg.network_outputs, cfg.outer_kernel, padding_mode=pm), nn.Tanh())

    def forward(self, x):
        return self.out(self.head(x))


class LocalEnhancer(nn.Module):
    """pix2pixHD's 2x local enhancer: the global generator sees the half-resolution input,
    a full-resolution branch adds its features and refines. With ``fine_skip`` its first
    full-resolution features also reach its output conv through a 1x1 conv (U-Net style), so
    sub-pixel outlines and fine clothing patterns need not pass the half-resolution path."""

    def __init__(self, cfg: RendererNetConfig):
        super().__init__()
        self.cfg = cfg
        pm = "zeros" if cfg.padding == "zeros" else "reflect"
        self.global_net = GlobalGenerator(cfg)
        ngl, ngg = cfg.ngf_local, cfg.ngf
        self.down = nn.Sequential(
            _input_conv(cfg, ngl, pm),
            _norm(ngl),
            nn.ReLU(True),
            _conv(ngl, ngg, 3, stride=2, padding_mode=pm),
            _norm(ngg),
            nn.ReLU(True),
        )
        self.up = nn.Sequential(
            ResnetBlock(ngg, pm),
            ResnetBlock(ngg, pm),
            *_up(ngg, ngl, cfg.upsample, pm),
            _norm(ngl),
            nn.ReLU(True),
            _conv(ngl, cfg.network_outputs, cfg.outer_kernel, padding_mode=pm),
            nn.Tanh(),
        )
        self.skip = nn.Conv2d(ngl, ngl, 1) if cfg.fine_skip else None

    def forward(self, x):
        half = F.avg_pool2d(x, 2)  # = area resize, as the half-size training stage sees its input
        fine = self.down[:3](x)
        return self.combine(fine, self.down[3:](fine), self.global_net.head(half))

    def combine(self, fine: torch.Tensor, local: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        """The output from the first full-resolution features (``fine``: after the input conv,
        norm and ReLU), the local branch's half-resolution features (``down[3:]`` of them) and
        the global generator's last features."""
        last = self.up[:-2](local + coarse)
        if self.skip is not None:
            last = last + self.skip(fine)
        return self.up[-2:](last)


class BodyTexture(nn.Module):
    """A learned texture in the body's own frame, sampled at every pixel's body-frame
    coordinates (the last two label channels of the "fields" mode) and handed to the network
    as extra input channels, as Textured Neural Avatars (Shysheya et al. 2019) do with body-part
    coordinates: a clothing pattern that follows the body is then a lookup, not something a
    small network must synthesise from a stick figure."""

    def __init__(self, net: nn.Module, cfg: RendererNetConfig):
        super().__init__()
        self.cfg, self.net = cfg, net
        # Small noise, not zeros: the new input weights start at zero and need a signal to grow.
        self.texture = nn.Parameter(0.1 * torch.randn(1, cfg.texture_channels, cfg.texture_size, cfg.texture_size))

    def forward(self, x):
        return self.net(torch.cat([x, self.sample(x[:, : self.cfg.label_channels])], 1))

    def sample(self, label: torch.Tensor) -> torch.Tensor:
        """The texture at each pixel's body-frame coordinates, the last two figure channels."""
        lc = self.cfg.figure_channels
        grid = label[:, lc - 2 : lc].permute(0, 2, 3, 1)  # (across, along) -> grid (x, y) in [-1, 1]
        tex = F.grid_sample(
            self.texture.expand(label.shape[0], -1, -1, -1),
            grid,
            mode="bilinear",
            padding_mode="border",
            align_corners=False,
        )
        return tex.contiguous(memory_format=torch.channels_last)


FACE_FEATHER = 0.15  # of the window: the face residual fades out over its outer 15 %


class FaceEnhancer(nn.Module):
    """EDN's face enhancement (Chan et al. 2019, 3.3): a small residual generator on a square
    window around the head. It sees the frame drawn so far and the label inside the window (the
    stick head and, with exemplars, the dancer's own warped face) and adds a residual that fades
    to zero at the window's edge, so no seam shows. Its output conv starts at zero: a new
    enhancer leaves the frame as it is. The window is found from the label's head distance
    ramp ("fields" labels), so it goes wherever the network is called."""

    def __init__(self, cfg: RendererNetConfig):
        super().__init__()
        self.cfg = cfg
        w, cin = cfg.ngf_face, cfg.output_channels + cfg.label_channels
        self.net = nn.Sequential(
            _conv(cin, w, 3),
            _norm(w),
            nn.ReLU(True),
            _conv(w, 2 * w, 3, stride=2),
            _norm(2 * w),
            nn.ReLU(True),
            ResnetBlock(2 * w, "reflect"),
            ResnetBlock(2 * w, "reflect"),
            *_up(2 * w, w, "resize", "reflect"),
            _norm(w),
            nn.ReLU(True),
            _conv(w, cfg.output_channels, 3),
        )
        with torch.no_grad():
            self.net[-1].weight.zero_()
            self.net[-1].bias.zero_()

    def window(self, side: int) -> int:
        return max(8, 2 * round(self.cfg.face_window * side / 2))

    def boxes(self, label: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-left corners (B, 2) as (x, y) of each frame's face window, and whether the frame
        shows a head at all (B,): the centroid of the head ramp's inner half."""
        side, win = label.shape[-1], self.window(label.shape[-1])
        head = label[:, HEAD_RAMP_CHANNEL].float().clamp_min(0)  # (B, H, W)
        mass = head.sum((1, 2))
        ys = torch.arange(head.shape[1], dtype=head.dtype, device=head.device)
        xs = torch.arange(head.shape[2], dtype=head.dtype, device=head.device)
        cy = (head.sum(2) * ys).sum(1) / mass.clamp_min(1e-6)
        cx = (head.sum(1) * xs).sum(1) / mass.clamp_min(1e-6)
        corner = torch.stack([cx, cy], 1) - win / 2
        corner = corner.round().clamp(0, side - win).long()
        return corner, mass > 0

    @staticmethod
    def crop(img: torch.Tensor, corners: torch.Tensor, win: int) -> torch.Tensor:
        return torch.stack([img[b, :, y : y + win, x : x + win] for b, (x, y) in enumerate(corners.tolist())])

    def forward(self, frame: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
        side, win = frame.shape[-1], self.window(frame.shape[-1])
        corners, seen = self.boxes(label)
        if not bool(seen.any()):
            return frame
        x = torch.cat([self.crop(frame, corners, win), self.crop(label[:, : self.cfg.label_channels], corners, win)], 1)
        res = self.net(x.contiguous(memory_format=torch.channels_last))
        res = res * _feather(win, frame) * seen[:, None, None, None]
        pads = [F.pad(r, (x0, side - x0 - win, y0, side - y0 - win)) for r, (x0, y0) in zip(res, corners.tolist())]
        return (frame + torch.stack(pads).to(frame.dtype)).clamp(-1, 1)


def _feather(win: int, like: torch.Tensor) -> torch.Tensor:
    """(win, win) weights: 1 inside, falling linearly to 0 over the outer FACE_FEATHER."""
    edge = max(1.0, FACE_FEATHER * win)
    r = torch.arange(win, dtype=torch.float32, device=like.device)
    ramp = (torch.minimum(r + 0.5, win - r - 0.5) / edge).clamp(max=1.0)
    return (ramp[:, None] * ramp[None, :]).to(like.dtype)


class CompositeGenerator(nn.Module):
    """The dancer over the room: the inner generator's last channel is alpha (tanh mapped to
    0..1), the frame is alpha * colour + (1 - alpha) * plate. The plate is a parameter, set
    from the dancer folder's background before training and refined by it."""

    def __init__(self, net: nn.Module, cfg: RendererNetConfig):
        super().__init__()
        self.cfg, self.net = cfg, net
        self.background = nn.Parameter(torch.zeros(1, cfg.output_channels, cfg.background_size, cfg.background_size))
        # A crop that follows the dancer sees another part of the room every frame: training sets
        # this to each frame's own view of the room's plate (B, C, S, S) in place of the parameter.
        self.plate: torch.Tensor | None = None
        if cfg.exemplar_channels:  # start nearly transparent: the warped exemplar shows through
            core = net.net if isinstance(net, BodyTexture) else net
            out = core.up[-2] if isinstance(core, LocalEnhancer) else core.out[0]
            with torch.no_grad():
                out.bias[-1] = EXEMPLAR_ALPHA_BIAS
        self.face = FaceEnhancer(cfg) if cfg.face_window else None

    def forward(self, x):
        return self.draw(self.net(x), x)

    def draw(self, out: torch.Tensor, x: torch.Tensor, under: torch.Tensor | None = None) -> torch.Tensor:
        """The frame from the inner generator's output ``out`` and the network input ``x`` (its
        first channels the label): over ``under`` (default: what ``under`` makes of them), with
        the face enhanced if the network has a face enhancer."""
        if under is None:
            under = self.under(x)
        frame = self.blend(out, under)
        return frame if self.face is None else self.face(frame, x)

    def room(self, size: tuple[int, int]) -> torch.Tensor:
        """This frame's view of the room at ``size`` (the half-size stages of coarse-to-fine training)."""
        plate = self.background if self.plate is None else self.plate
        return plate if plate.shape[-2:] == size else F.interpolate(plate, size=size, mode="area")

    def under(self, x: torch.Tensor) -> torch.Tensor | None:
        """What the dancer is drawn over when the input carries a warped exemplar: that
        exemplar laid over the room (so an untrained alpha already shows the dancer's own
        picture in the pose, and the network learns only what to draw over it); else None."""
        if not self.cfg.exemplar_channels:
            return None
        fc = self.cfg.figure_channels
        warped, cover = 0.5 * (x[:, fc : fc + 3] + 1), 0.5 * (x[:, fc + 3 : fc + 4] + 1)  # premultiplied
        return 2 * (warped + 0.5 * (self.room(x.shape[-2:]) + 1) * (1 - cover)) - 1

    def blend(self, out: torch.Tensor, under: torch.Tensor | None = None) -> torch.Tensor:
        """The frame from the inner generator's colour + alpha output, over ``under`` (default:
        the room's plate)."""
        colour, alpha = out[:, :-1], 0.5 * (out[:, -1:] + 1)
        if under is None:
            under = self.room(out.shape[-2:])
        return alpha * colour + (1 - alpha) * under


def build_net(cfg: RendererNetConfig) -> nn.Module:
    if cfg.fine_skip and not cfg.local_enhancer:
        raise ValueError("the fine skip is part of the local enhancer (--local-enhancer)")
    if cfg.exemplar_channels not in (0, EXEMPLAR_CHANNELS) or cfg.exemplar_channels >= cfg.label_channels:
        raise ValueError(f"exemplar channels must be 0 or {EXEMPLAR_CHANNELS}, below the label channels")
    if cfg.face_window and not (cfg.composite and cfg.figure_channels == label_channels("fields")):
        raise ValueError("the face enhancer needs a composite renderer on 'fields' labels (their head ramp)")
    if not 0 <= cfg.face_window <= 0.5:
        raise ValueError(f"the face window is a share of the frame side, 0 to 0.5, got {cfg.face_window}")
    net = LocalEnhancer(cfg) if cfg.local_enhancer else GlobalGenerator(cfg)
    if cfg.texture_channels:
        if cfg.figure_channels != label_channels("fields"):  # its last two channels: the body frame
            raise ValueError("a body texture needs the 'fields' label mode (body-frame coordinates)")
        net = BodyTexture(net, cfg)
    return CompositeGenerator(net, cfg) if cfg.composite else net


def core_prefix(cfg: RendererNetConfig) -> str:
    """Parameter-name prefix of the conv network under the texture / composite wrappers."""
    return "net." * (int(cfg.texture_channels > 0) + int(cfg.composite))


def texture_key(cfg: RendererNetConfig) -> str:
    """State-dict name of the body texture (it sits under the composite wrapper, if any)."""
    return ("net." if cfg.composite else "") + "texture"


def net_core(gen: nn.Module) -> tuple[nn.Module, str]:
    """The conv network under the texture / composite wrappers, with its parameter-name prefix."""
    prefix = ""
    while isinstance(gen, (CompositeGenerator, BodyTexture)):
        gen, prefix = gen.net, prefix + "net."
    return gen, prefix


def net_input(label: torch.Tensor, previous: torch.Tensor | None, cfg: RendererNetConfig) -> torch.Tensor:
    """Concatenate the label map with the previous frame; ``None`` means a blank (black,
    all -1) previous frame, as for the first frame of a video."""
    if not cfg.temporal:
        return label
    return torch.cat([label, blank_frame(label, cfg) if previous is None else previous], 1)


def blank_frame(label: torch.Tensor, cfg: RendererNetConfig) -> torch.Tensor:
    """The all -1 "previous frame" of a first frame, in the label's memory format."""
    blank = label.new_full((label.shape[0], cfg.output_channels, *label.shape[2:]), -1.0)
    if label.is_contiguous(memory_format=torch.channels_last):
        blank = blank.contiguous(memory_format=torch.channels_last)
    return blank


def count_macs(model: nn.Module, example: torch.Tensor) -> int:
    """Multiply-accumulates of the convolutions for one forward pass of ``example``."""
    total = 0

    def hook(mod, inputs, output):
        nonlocal total
        k = mod.kernel_size[0] * mod.kernel_size[1] * (mod.in_channels // mod.groups)
        if isinstance(mod, nn.ConvTranspose2d):  # every input pixel scatters to k*out
            total += inputs[0].numel() * mod.out_channels * mod.kernel_size[0] * mod.kernel_size[1] // mod.groups
        else:
            total += output.numel() * k

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    try:
        with torch.no_grad():
            model(example)
    finally:
        for h in handles:
            h.remove()
    return total
