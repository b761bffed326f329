"""Train the renderer (simplified pix2pixHD + EDN temporal smoothing) on one dancer folder.

Each step takes consecutive frame pairs (t-1, t): the generator makes frame t-1 from its label
and a blank previous frame, then frame t from its label and that generated frame; L1 + SSIM
(+ optional VGG) on both, and, once ``gan_start`` is reached, LSGAN + feature matching from a
multi-scale image discriminator and a temporal discriminator on the pair. Fine-tuning starts
from ``init`` weights (lower learning rate, optional frozen groups). Reads top to bottom.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from generator.contract.errors import InputError
from generator.contract.poses import PoseSequence
from generator.contract.weights import load_into, load_weights, save_weights
from renderer.labelmap import label_channels, label_map
from renderer.networks import (DiscriminatorConfig, GeneratorConfig, MultiscaleDiscriminator,
                               build_generator, core_prefix, generator_core, generator_input, texture_key)
from renderer.posenorm import PoseStats
from renderer.render import KIND, RendererConfig
import train.distributed as distributed
from train.checkpoint import CsvLog, StopFlag, load_checkpoint, save_checkpoint
from train.losses import (LossConfig, VGG19Features, VGGLoss, feature_matching_loss, lsgan_loss, psnr,
                          reconstruction_loss, ssim)

WEIGHTS_NAME = "renderer.safetensors"
LOG_FIELDS = ["step", "size", "seconds", "img_per_s", "lr", "loss_g", "l1", "figure", "ssim_loss", "vgg", "gan", "fm",
              "temporal", "loss_d", "train_ssim", "train_psnr", "val_ssim", "val_psnr"]


@dataclass
class TrainConfig:
    size: int = 256
    steps: int = 4000
    batch_size: int = 2             # pairs per step (each pair = 2 generated frames)
    lr: float = 2e-4
    beta1: float = 0.5
    decay_from: float = 0.6         # linear lr decay to 0 over the last 40% of the steps
    progressive_steps: int = 0      # this many first steps at half size (coarse to fine)
    seed: int = 0
    save_every: int = 250
    sample_every: int = 250
    log_every: int = 10
    val_every: int = 250
    val_fraction: float = 0.05      # the last frames of the folder, never trained on
    freeze: tuple[str, ...] = ()    # "encoder", "bottleneck", "decoder" or parameter-name prefixes
    texture_lr_scale: float = 50.0  # the body texture's learning rate, in units of lr
    budget_s: float = 0.0           # stop (and save) after this many seconds; 0 = no limit
    budget_clock: str = "wall"      # "wall" or "cpu" (this process's CPU time: fair on a shared machine)
    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    discriminator: DiscriminatorConfig = field(default_factory=DiscriminatorConfig)
    losses: LossConfig = field(default_factory=LossConfig)


# --- data ------------------------------------------------------------------------------------

def read_meta(path: Path) -> dict:
    if not path.exists():
        return {}
    try:
        meta = json.loads(path.read_bytes())
    except (ValueError, RecursionError) as err:
        raise InputError(path, f"not valid JSON ({str(err)[:80]})") from None
    if not isinstance(meta, dict):
        raise InputError(path, f"must hold a JSON object, got {type(meta).__name__}")
    return meta


def clip_starts(meta: dict, n: int, path: Path) -> set[int]:
    """First frames of the clips in the folder (a pair never spans two clips)."""
    starts = meta.get("clip_starts", [0])
    if not isinstance(starts, list) or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < max(n, 1)
                                               for s in starts):
        raise InputError(path, f"clip_starts must be a list of frame indices below {n}")
    return set(starts)


class DancerFrames:
    """A dancer folder in memory at the training size: frames, poses and stick-figure labels."""

    def __init__(self, folder: str | Path, size: int, label_mode: str = "rgb", figure_dilate: int = 5):
        folder = Path(folder)
        for need in ("frames", "poses.npz"):
            if not (folder / need).exists():
                raise InputError(folder, f"not a dancer folder: {need} is missing")
        self.folder, self.size, self.label_mode = folder, size, label_mode
        poses = PoseSequence.load(folder / "poses.npz")
        paths = sorted((folder / "frames").glob("*.png")) + sorted((folder / "frames").glob("*.jpg"))
        if len(paths) != len(poses):
            raise InputError(folder, f"{len(paths)} frames but {len(poses)} poses")
        self.meta = read_meta(folder / "meta.json")
        scale = np.asarray([size / poses.size[0], size / poses.size[1]], np.float32)
        self.poses = poses.replace(keypoints=poses.keypoints * scale, size=(size, size))
        self.images = np.stack([self._read(p) for p in paths])
        self.masks = self._masks(folder / "masks", paths, figure_dilate)
        self.plates = self._plates(folder, len(paths))
        # Pairs (t-1, t) never straddle a cut between clips (meta "clip_starts", if given).
        starts = clip_starts(self.meta, len(poses), folder / "meta.json")
        self.pair_ends = np.array([t for t in range(1, len(poses)) if t not in starts])

    def _read(self, path: Path) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(path, "cannot read image")
        if img.shape[:2] != (self.size, self.size):
            img = cv2.resize(img, (self.size, self.size), interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def _masks(self, folder: Path, frame_paths: list[Path], dilate: int) -> np.ndarray | None:
        """The dancer's dilated 0/1 masks (masks/NNNNNN.png beside frames/), or None without them."""
        if not folder.is_dir():
            return None
        kernel = np.ones((2 * dilate + 1,) * 2, np.uint8)
        out = np.zeros((len(frame_paths), self.size, self.size), np.uint8)
        for k, frame in enumerate(frame_paths):
            path = folder / (frame.stem + ".png")
            m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise InputError(path, "missing or unreadable mask (masks/ must hold one per frame)")
            if m.shape != (self.size, self.size):
                m = cv2.resize(m, (self.size, self.size), interpolation=cv2.INTER_NEAREST)
            out[k] = cv2.dilate((m > 0).astype(np.uint8), kernel)
        return out

    def _plates(self, folder: Path, n: int) -> np.ndarray | None:
        """Each frame's own view of the room, (N, S, S, 3) uint8, when the crop moved (a zooming or
        following crop): the full-frame plate (background_full.png) seen through the frame's
        crop box. None for a fixed crop (one plate serves every frame)."""
        boxes, name = self.meta.get("crop_boxes"), self.meta.get("background_full")
        if self.meta.get("crop_mode") not in ("zoom", "follow") or not boxes or not name:
            return None
        path = folder / str(name)
        try:
            boxes = np.asarray(boxes, np.float32).reshape(n, 4)
            scale = float(self.meta.get("background_full_scale", 1.0))
        except (ValueError, TypeError):
            raise InputError(folder / "meta.json", f"crop_boxes must be {n} boxes of 4 numbers") from None
        full = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if full is None:
            raise InputError(path, "missing or unreadable full-frame background plate")
        from renderer.detect.backends import crop_square
        full = cv2.cvtColor(full, cv2.COLOR_BGR2RGB)
        return np.stack([crop_square(full, b * scale, self.size)[0] for b in boxes])

    def plate_batch(self, idx: np.ndarray) -> torch.Tensor | None:
        """The plates of frame indices of any shape, (*idx.shape, 3, S, S) in [-1, 1], or None."""
        if self.plates is None:
            return None
        return torch.from_numpy(self.plates[idx]).movedim(-1, -3).float() / 127.5 - 1

    def part_masks(self, idx: np.ndarray, head: float = 0.09, hand: float = 0.05) -> torch.Tensor:
        """(*idx.shape, 1, S, S) 0/1 discs on the head and hands, radius ``head`` / ``hand`` of the
        body height: the parts a viewer recognises a person by, a few % of the figure's pixels."""
        from generator.contract.skeleton import J, body_scale
        kp, cf = self.poses.keypoints, self.poses.confidence
        if getattr(self, "_height", None) is None:
            self._height = body_scale(kp, cf)
        height = self._height
        out = np.zeros((np.size(idx), self.size, self.size), np.uint8)
        for k, t in enumerate(np.ravel(idx)):
            for names, r in ((("nose", "r_ear", "l_ear"), head), (("r_hand", "l_hand", "r_wrist", "l_wrist"), hand)):
                for n in names:
                    if cf[t, J[n]] > 0:
                        cv2.circle(out[k], tuple(int(round(v)) for v in kp[t, J[n]]), max(1, int(r * height)), 1, -1)
        return torch.from_numpy(out).reshape(*np.shape(idx), 1, self.size, self.size).float()

    def labels(self, idx: np.ndarray) -> np.ndarray:
        """Label maps for frame indices of any shape, (*idx.shape, C, S, S) float32 in [-1, 1].
        Drawn when asked (a few ms each): held for the whole folder they would outweigh the frames."""
        flat = [label_map(self.poses.keypoints[t], self.poses.confidence[t], (self.size,) * 2, self.label_mode)
                for t in np.ravel(idx)]
        return np.stack(flat).reshape(*np.shape(idx), *flat[0].shape)

    def background(self) -> np.ndarray:
        """The empty room, (S, S, 3) uint8 RGB: background.png, else the per-pixel median of
        frames spread over the folder (the dancer moves, the room does not)."""
        path = self.folder / "background.png"
        if path.exists():
            return self._read(path)
        pick = np.linspace(0, len(self.images) - 1, min(len(self.images), 101)).astype(int)
        return np.median(self.images[pick], axis=0).astype(np.uint8)

    def split(self, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
        """Pair ends for training and consecutive frame indices held out for validation."""
        n_val = int(round(len(self.images) * val_fraction))
        first_val = len(self.images) - n_val
        return self.pair_ends[self.pair_ends < first_val], np.arange(first_val, len(self.images))

    def batch(self, ends: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(labels, images), each (B, 2, C, S, S) in [-1, 1], for pairs ending at ``ends``."""
        idx = np.stack([ends - 1, ends], 1)
        images = torch.from_numpy(self.images[idx]).permute(0, 1, 4, 2, 3).float() / 127.5 - 1
        return torch.from_numpy(self.labels(idx)), images

    def figure_masks(self, ends: np.ndarray) -> torch.Tensor | None:
        """(B, 2, 1, S, S) 0/1 figure masks for the same pairs, or None if the folder has none."""
        if self.masks is None:
            return None
        idx = np.stack([ends - 1, ends], 1)
        return torch.from_numpy(self.masks[idx]).unsqueeze(2).float()


# --- model pieces -----------------------------------------------------------------------------

class FramePair(torch.nn.Module):
    """Frames t-1 (from a blank previous frame) and t (from the generated t-1), as EDN trains."""

    def __init__(self, gen: torch.nn.Module, cfg: GeneratorConfig):
        super().__init__()
        self.gen, self.cfg = gen, cfg

    def forward(self, label0: torch.Tensor, label1: torch.Tensor, plate0: torch.Tensor | None = None,
                plate1: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        set_plate(self.gen, plate0)
        f0 = self.gen(generator_input(label0, None, self.cfg))
        set_plate(self.gen, plate1)
        f1 = self.gen(generator_input(label1, f0, self.cfg))
        set_plate(self.gen, None)
        return f0, f1


def set_plate(gen: torch.nn.Module, plate: torch.Tensor | None) -> None:
    """Give a composite generator this frame's view of the room (None: its own plate)."""
    if hasattr(gen, "plate"):
        gen.plate = plate


def parameter_groups(gen: torch.nn.Module) -> dict[str, list[str]]:
    """Names of the generator's parameters by part: encoder, bottleneck, decoder."""
    from renderer.networks import ResnetBlock, generator_core
    net, prefix = generator_core(gen)
    core = getattr(net, "global_net", net)
    prefix += "global_net." if core is not net else ""
    groups = {"encoder": [], "bottleneck": [], "decoder": []}
    seen_block = False
    for i, mod in enumerate(core.head):
        part = "bottleneck" if isinstance(mod, ResnetBlock) else ("decoder" if seen_block else "encoder")
        seen_block |= isinstance(mod, ResnetBlock)
        groups[part] += [f"{prefix}head.{i}.{n}" for n, _ in mod.named_parameters()]
    groups["decoder"] += [f"{prefix}out.{n}" for n, _ in core.out.named_parameters()]
    return groups


def freeze(gen: torch.nn.Module, names: tuple[str, ...]) -> int:
    """Freeze groups or parameter-name prefixes; returns how many tensors were frozen."""
    groups = parameter_groups(gen)
    chosen = set()
    for name in names:
        if name in groups:
            chosen |= set(groups[name])
        else:
            hits = {n for n, _ in gen.named_parameters() if n.startswith(name)}
            if not hits:
                raise InputError(None, f"--freeze {name!r} matches no generator parameter "
                                       f"(groups: {', '.join(groups)})")
            chosen |= hits
    for n, p in gen.named_parameters():
        if n in chosen:
            p.requires_grad_(False)
    return len(chosen)


def set_given(gcfg: GeneratorConfig, **options) -> None:
    """Set the options given on the command line (None: keep the config's)."""
    for name, value in options.items():
        if value is not None:
            setattr(gcfg, name, value)


def load_init(path: str | Path, grow: bool = False, label_mode: str | None = None,
              composite: bool | None = None, texture_channels: int | None = None,
              input_rank: int | None = None, fine_skip: bool | None = None) -> tuple[torch.nn.Module, RendererConfig]:
    """The generator of a renderer weights file. ``grow``: wrap a global generator in a new
    local enhancer (pix2pixHD's coarse-to-fine step: the global net was trained at half size).
    A ``label_mode``, ``composite``, ``texture_channels`` or ``fine_skip`` other than the file's gives the new
    architecture with the file's weights carried over (see ``carry_over``); an ``input_rank``
    factorises its input convs (see ``factorize_input_convs``)."""
    if input_rank is not None:
        full, rcfg = load_init(path, grow, label_mode, composite, texture_channels, fine_skip=fine_skip)
        if input_rank == rcfg.generator.input_rank:
            return full, rcfg
        if rcfg.generator.input_rank:
            raise InputError(path, "its input convs are factorised already")
        rcfg.generator.input_rank = input_rank
        gen = build_generator(rcfg.generator)
        factorize_input_convs(full, gen)
        return gen, rcfg
    tensors, config, _ = load_weights(path, KIND)
    try:
        rcfg = RendererConfig.from_dict(config)
    except (KeyError, TypeError, ValueError) as err:
        raise InputError(path, f"renderer config is damaged ({err})") from None
    old = replace(rcfg.generator)
    if grow and not rcfg.generator.local_enhancer:
        rcfg.generator.local_enhancer = True
        gen = build_generator(rcfg.generator)
        load_into(generator_core(gen)[0].global_net, tensors, path)
        return gen, rcfg
    if label_mode is not None and label_mode != rcfg.label_mode:
        rcfg.label_mode = label_mode
        rcfg.generator.label_channels = label_channels(label_mode)
    if composite is not None:
        rcfg.generator.background_size = rcfg.size
    set_given(rcfg.generator, composite=composite, texture_channels=texture_channels, fine_skip=fine_skip)
    try:
        gen = build_generator(rcfg.generator)
    except ValueError as err:
        raise InputError(path, str(err)) from None
    if rcfg.generator == old:
        load_into(gen, tensors, path)
    else:
        carry_over(tensors, old, gen, rcfg.generator, path)
    return gen, rcfg


def factorize_input_convs(full: torch.nn.Module, low: torch.nn.Module) -> None:
    """Copy ``full`` into ``low``, whose input KxK convs are a 1x1 conv to rank r then a KxK
    conv: the truncated SVD of each weight (C_out*K*K x C_in) gives the closest such pair (the
    1x1 conv commutes with the padding, so at full rank the network is unchanged)."""
    src = full.state_dict()
    own = low.state_dict()
    with torch.no_grad():
        for name, dst in own.items():
            if name in src:
                dst.copy_(src[name])
        for name, mod in low.named_modules():
            if not (isinstance(mod, torch.nn.Sequential) and len(mod) == 2 and isinstance(mod[0], torch.nn.Conv2d)
                    and mod[0].kernel_size == (1, 1) and f"{name}.weight" in src):
                continue
            w = src[f"{name}.weight"].float()                       # (out, in, k, k)
            out_c, in_c, kh, kw = w.shape
            u, sv, vt = torch.linalg.svd(w.permute(0, 2, 3, 1).reshape(-1, in_c), full_matrices=False)
            r = mod[0].out_channels
            own[f"{name}.0.weight"].copy_(vt[:r].reshape(r, in_c, 1, 1))
            own[f"{name}.1.weight"].copy_((u[:, :r] * sv[:r]).reshape(out_c, kh, kw, r).permute(0, 3, 1, 2))
            own[f"{name}.1.bias"].copy_(src[f"{name}.bias"])
    low.load_state_dict(own)


ALPHA_BIAS = 2.0   # a carried-over network starts opaque (alpha 0.98): it still draws the whole frame


def carry_over(tensors: dict[str, torch.Tensor], old: GeneratorConfig, gen: torch.nn.Module,
               new: GeneratorConfig, path) -> None:
    """Load a generator's weights into one with more label channels, a body texture and/or a
    composite output.

    The input convs keep their weights on the old label channels (the stick figure comes
    first in every richer mode), on the previous frame and on the old texture channels; new
    input channels start at zero, so the network computes what it did until training makes
    use of them. A new alpha output starts at zero weight and bias ``ALPHA_BIAS``; a new fine
    skip at zero. Anything else must match."""
    if (old.label_channels > new.label_channels or old.texture_channels not in (0, new.texture_channels)
            or (old.composite and not new.composite) or (old.fine_skip and not new.fine_skip)):
        raise InputError(path, "can only add label channels, texture, a composite output or a fine skip "
                               "to a trained renderer")
    prefix, old_prefix = core_prefix(new), core_prefix(old)
    own = gen.state_dict()
    src = {prefix + k[len(old_prefix):]: v for k, v in tensors.items() if k.startswith(old_prefix)}
    wrappers = {"background": "background", texture_key(new): texture_key(old)}   # their own tensors
    for name, old_name in wrappers.items():
        if old_name in tensors and name in own:
            src[name] = tensors[old_name]
    skip = {k for k in own if k.startswith(prefix + "skip.")} if new.fine_skip and not old.fine_skip else set()
    missing = sorted(k for k in own if k not in src and k not in wrappers and k not in skip)
    if missing:
        raise InputError(path, f"weights do not fit the model: missing {missing[:3]}")
    lo, ln, prev = old.label_channels, new.label_channels, old.output_channels
    with torch.no_grad():
        for name, dst in own.items():
            if name in skip:
                dst.zero_()
            if name not in src:
                continue
            t = src[name].to(dst.dtype)
            if t.shape == dst.shape:
                dst.copy_(t)
            elif t.dim() == 4 and t.shape[0] == dst.shape[0]:           # an input conv: new input channels
                dst.zero_()
                dst[:, :lo] = t[:, :lo]
                dst[:, ln:ln + prev] = t[:, lo:lo + prev]
                dst[:, ln + prev:ln + prev + old.texture_channels] = t[:, lo + prev:]
            elif t.shape[1:] == dst.shape[1:] and t.shape[0] + 1 == dst.shape[0]:   # output conv: + alpha
                dst.zero_()
                dst[:-1] = t
                if t.dim() == 1:
                    dst[-1] = ALPHA_BIAS
            else:
                raise InputError(path, f"weights do not fit the model: {name} has shape {tuple(t.shape)}, "
                                       f"model wants {tuple(dst.shape)}")
    gen.load_state_dict(own)


def export(gen: torch.nn.Module, rcfg: RendererConfig, data: DancerFrames, path: str | Path,
           dtype: torch.dtype | None = None, training: dict | None = None) -> None:
    """The weights file the Renderer loads: G, its config, the dancer's pose stats."""
    dancer = {"pose_stats": PoseStats.of(data.poses).to_dict(), "label_mode": rcfg.label_mode,
              "size": rcfg.size, "source": str(data.folder), "appearance": data.meta.get("appearance")}
    save_weights(path, gen.state_dict(), KIND, rcfg.to_dict(), extra={"dancer": dancer, "training": training or {}},
                 dtype=dtype)


@torch.no_grad()
def generate_sequence(gen, labels: torch.Tensor, gcfg: GeneratorConfig,
                      plates: torch.Tensor | None = None) -> torch.Tensor:
    """Frames (T, 3, S, S) made one by one, each from the previous generated frame
    (``plates``: each frame's view of the room, for a moving crop)."""
    out, prev = [], None
    for t in range(labels.shape[0]):
        lab = labels[t:t + 1].contiguous(memory_format=torch.channels_last)
        set_plate(gen, None if plates is None else _resize(plates[t:t + 1], lab.shape[-1]))
        prev = gen(generator_input(lab, prev, gcfg))
        out.append(prev)
    set_plate(gen, None)
    return torch.cat(out)


def evaluate(gen, data: DancerFrames, idx: np.ndarray, gcfg: GeneratorConfig, size: int) -> tuple[float, float]:
    if len(idx) == 0:
        return float("nan"), float("nan")
    labels, images = data.batch(idx[idx > 0])
    labels, images = _resize(labels[:, 1], size), _resize(images[:, 1], size)
    was = gen.training
    gen.eval()
    fake = generate_sequence(gen, labels, gcfg, data.plate_batch(idx[idx > 0]))
    gen.train(was)
    return float(ssim(fake, images)), float(psnr(fake, images))


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    return x if x.shape[-1] == size else F.interpolate(x, size=(size, size), mode="area")


def save_samples(path: Path, gen, data: DancerFrames, idx: np.ndarray, gcfg: GeneratorConfig, size: int) -> None:
    """A grid: one row per sample, label | generated | real."""
    labels, images = data.batch(idx)
    labels, images = _resize(labels.flatten(0, 1), size), _resize(images.flatten(0, 1), size)
    was = gen.training
    gen.eval()
    with torch.no_grad():
        plates = data.plate_batch(np.stack([idx - 1, idx], 1))     # the frames data.batch pairs
        plates = None if plates is None else plates.flatten(0, 1)
        fake = torch.cat([generate_sequence(gen, labels[i:i + 2], gcfg, None if plates is None else plates[i:i + 2])[1:]
                          for i in range(0, len(labels), 2)])
    gen.train(was)
    rows = [torch.cat([labels[2 * i + 1, :3], fake[i], images[2 * i + 1]], 2) for i in range(len(fake))]
    grid = ((torch.cat(rows, 1) + 1) * 127.5).clamp(0, 255).byte().permute(1, 2, 0).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))


# --- the loop ---------------------------------------------------------------------------------

def train(data_dir: str | Path, run_dir: str | Path, cfg: TrainConfig, init: str | Path | None = None,
          resume: bool = False, vgg_weights: str | Path | None = None, label_mode: str | None = None,
          progress: bool = True, grow: bool = False, composite: bool | None = None,
          texture_channels: int | None = None, input_rank: int | None = None,
          fine_skip: bool | None = None) -> Path:
    """``label_mode``, ``composite``, ``texture_channels``, ``fine_skip``: None keeps the init file's (from
    scratch: "rgb" and ``cfg.generator``'s); given with ``init``, the file's weights are carried over."""
    from tqdm import tqdm
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    dist = distributed.init(device="cpu")     # torchrun: one rank per process, gloo; else a single process
    per_rank = distributed.split_batch(cfg.batch_size, dist)

    if init is not None:                       # fine-tune: architecture and label mode from the file
        gen, init_cfg = load_init(init, grow, label_mode, composite, texture_channels, input_rank, fine_skip)
        cfg.generator, label_mode = init_cfg.generator, init_cfg.label_mode
    else:
        label_mode = label_mode or "rgb"
        cfg.generator.label_channels = label_channels(label_mode)
        set_given(cfg.generator, composite=composite, texture_channels=texture_channels,
                  input_rank=input_rank, fine_skip=fine_skip)
        cfg.generator.background_size = cfg.size
        try:
            gen = build_generator(cfg.generator)
        except ValueError as err:
            raise InputError(None, str(err)) from None
    rcfg = RendererConfig(cfg.generator, cfg.size, label_mode)
    data = DancerFrames(data_dir, cfg.size, label_mode, cfg.losses.figure_dilate)
    if cfg.generator.composite:                # a new dancer's room (a resumed run loads its own below)
        if cfg.generator.background_size != cfg.size:
            raise InputError(init, f"the renderer's background plate is {cfg.generator.background_size} px, "
                                   f"training asks for --size {cfg.size}")
        plate = torch.from_numpy(data.background()).permute(2, 0, 1)[None].float() / 127.5 - 1
        with torch.no_grad():
            gen.background.copy_(plate)
    if cfg.generator.composite and data.plates is not None:
        gen.background.requires_grad_(False)   # each frame brings its own view of the room
    train_ends, val_idx = data.split(cfg.val_fraction)
    if len(train_ends) < cfg.batch_size:
        raise InputError(data_dir, f"too few frames to train on ({len(train_ends)} pairs)")
    n_frozen = freeze(gen, tuple(cfg.freeze)) if cfg.freeze else 0

    lc = cfg.losses
    vgg = None
    if vgg_weights is not None:
        vgg, lc.vgg = VGGLoss(VGG19Features.from_file(vgg_weights)), True
    cin = cfg.generator.label_channels + cfg.generator.output_channels
    d_image = MultiscaleDiscriminator(DiscriminatorConfig(**{**asdict(cfg.discriminator), "input_channels": cin}))
    d_temporal = MultiscaleDiscriminator(DiscriminatorConfig(**{**asdict(cfg.discriminator), "input_channels": 2 * cin}))
    for m in (gen, d_image, d_temporal):
        m.to(memory_format=torch.channels_last).train()
    # Adam moves each weight ~lr a step: a texture starting as faint noise would need thousands
    # of steps to become a pattern at the network's lr, so it gets its own, larger one.
    texture = [p for n, p in gen.named_parameters() if n.endswith("texture") and p.requires_grad]
    rest = [p for n, p in gen.named_parameters() if not n.endswith("texture") and p.requires_grad]
    opt_g = torch.optim.Adam([{"params": rest, "lr_scale": 1.0}, {"params": texture, "lr_scale": cfg.texture_lr_scale}],
                             lr=cfg.lr, betas=(cfg.beta1, 0.999))
    opt_d = torch.optim.Adam(list(d_image.parameters()) + list(d_temporal.parameters()), lr=cfg.lr,
                             betas=(cfg.beta1, 0.999))
    models = {"G": gen, "D": d_image, "Dt": d_temporal}
    optims, scheds = {"G": opt_g, "D": opt_d}, None

    step = 0
    if resume:
        got = load_checkpoint(run_dir, models, optims, scheds)
        step = got[0] if got else 0
    (run_dir / "config.json").write_text(json.dumps({"train": asdict(cfg), "renderer": rcfg.to_dict(),
                                                      "init": str(init) if init else None,
                                                      "frozen_tensors": n_frozen}, indent=1, default=str))
    # DDP wants one forward per backward: both frames of a pair go through one module call.
    # A local enhancer leaves its global net's output layer unused.
    g_net = distributed.wrap_model(FramePair(gen, cfg.generator), dist,
                                   find_unused_parameters=cfg.generator.local_enhancer)
    d_net, dt_net = (distributed.wrap_model(m, dist) for m in (d_image, d_temporal))
    log = CsvLog(run_dir / "log.csv", LOG_FIELDS, enabled=dist.is_main)
    if resume and step:
        log.rewind(step)
    sample_idx = np.linspace(1, max(1, len(data.images) - 1), 4).astype(int)
    sample_idx = np.stack([sample_idx - 1, sample_idx], 1).ravel()
    ends_per_epoch = len(train_ends) // cfg.batch_size
    stop = StopFlag()
    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, desc="renderer", unit="step")
    t_start, t_last, imgs = time.time(), time.time(), 0
    gcfg = cfg.generator
    clock = time.process_time if cfg.budget_clock == "cpu" else time.time
    budget_end = clock() + cfg.budget_s if cfg.budget_s > 0 else float("inf")

    while step < cfg.steps:
        # Data order comes only from (seed, epoch); resuming mid-epoch continues the same order.
        epoch, k = divmod(step, ends_per_epoch)
        order = torch.randperm(len(train_ends), generator=torch.Generator().manual_seed(cfg.seed + epoch))
        ends = train_ends[order[k * cfg.batch_size:(k + 1) * cfg.batch_size].numpy()]
        ends = ends[dist.rank * per_rank:(dist.rank + 1) * per_rank]   # this rank's share of the global batch
        labels, images = data.batch(ends)
        masks = data.figure_masks(ends)
        pair = np.stack([ends - 1, ends], 1)
        plates = data.plate_batch(pair)
        parts = data.part_masks(pair) if lc.part_weight and masks is not None else None
        size = cfg.size // 2 if step < cfg.progressive_steps else cfg.size
        b = labels.shape[0]
        labels = _resize(labels.flatten(0, 1), size).unflatten(0, (b, 2)).contiguous()
        images = _resize(images.flatten(0, 1), size).unflatten(0, (b, 2)).contiguous()
        if masks is not None:
            masks = (_resize(masks.flatten(0, 1), size) > 0).float().unflatten(0, (b, 2))
            masks = torch.cat([masks[:, 0], masks[:, 1]])
            if parts is not None:   # head and hands weigh (1 + part_weight) times the rest of the figure
                parts = (_resize(parts.flatten(0, 1), size) > 0).float().unflatten(0, (b, 2))
                masks = masks * (1 + lc.part_weight * torch.cat([parts[:, 0], parts[:, 1]]))
        if plates is not None:
            plates = _resize(plates.flatten(0, 1), size).unflatten(0, (b, 2))
            plates = [plates[:, 0].contiguous(), plates[:, 1].contiguous()]
        lr = cfg.lr * min(1.0, max(0.0, (cfg.steps - step) / max(1.0, cfg.steps * (1 - cfg.decay_from))))
        for opt in (opt_g, opt_d):
            for group in opt.param_groups:
                group["lr"] = lr * group.get("lr_scale", 1.0)
        cl = lambda x: x.contiguous(memory_format=torch.channels_last)  # noqa: E731
        l0, l1, r0, r1 = cl(labels[:, 0]), cl(labels[:, 1]), cl(images[:, 0]), cl(images[:, 1])

        # Generator: two consecutive frames, the second conditioned on the first generated one.
        f0, f1 = g_net(l0, l1, *(plates or (None, None)))
        fake, real, lab = torch.cat([f0, f1]), torch.cat([r0, r1]), torch.cat([l0, l1])
        terms = reconstruction_loss(fake, real, lc, vgg, masks)
        adversarial = lc.gan and step >= lc.gan_start
        if adversarial:
            d_image.requires_grad_(False)
            d_temporal.requires_grad_(False)
            pred_fake = d_image(torch.cat([lab, fake], 1))
            terms["gan"] = lc.gan_weight * lsgan_loss(pred_fake, True)
            pair_fake = torch.cat([l0, l1, f0, f1], 1)
            pair_real = torch.cat([l0, l1, r0, r1], 1)
            if lc.temporal_gan:
                pred_tfake = d_temporal(pair_fake)
                terms["temporal"] = lc.temporal_weight * lsgan_loss(pred_tfake, True)
            if lc.feature_matching:
                with torch.no_grad():
                    pred_real = d_image(torch.cat([lab, real], 1))
                terms["fm"] = lc.feature_matching_weight * feature_matching_loss(pred_fake, pred_real)
        loss_g = sum(terms.values())
        opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        opt_g.step()

        # Discriminators: real pairs vs the generated ones (detached).
        loss_d = torch.zeros(())
        if adversarial:
            d_image.requires_grad_(True)
            d_temporal.requires_grad_(True)
            fake_d = torch.cat([lab, fake.detach()], 1)
            loss_d = 0.5 * (lsgan_loss(d_net(fake_d), False) + lsgan_loss(d_net(torch.cat([lab, real], 1)), True))
            if lc.temporal_gan:
                loss_d = loss_d + 0.5 * (lsgan_loss(dt_net(pair_fake.detach()), False)
                                         + lsgan_loss(dt_net(pair_real), True))
            opt_d.zero_grad(set_to_none=True)
            loss_d.backward()
            opt_d.step()
        step += 1
        imgs += 2 * b
        bar.update(1)

        row = None
        out_of_time = distributed.any_rank(clock() >= budget_end, dist)
        stopping = distributed.any_rank(stop.requested, dist)   # all ranks stop at the same step
        last = step == cfg.steps or out_of_time
        if step % cfg.log_every == 0 or last:
            now = time.time()
            with torch.no_grad():
                row = {"step": step, "size": size, "seconds": round(now - t_start, 1),
                       "img_per_s": round(imgs / max(now - t_last, 1e-6), 2), "lr": lr,
                       "loss_g": float(loss_g.detach()), "loss_d": float(loss_d.detach()),
                       "train_ssim": float(ssim(fake, real)), "train_psnr": float(psnr(fake, real))}
            for key, name in (("l1", "l1"), ("figure", "figure"), ("ssim", "ssim_loss"), ("vgg", "vgg"), ("gan", "gan"), ("fm", "fm"),
                              ("temporal", "temporal")):
                if key in terms:
                    row[name] = float(terms[key].detach())
            for key in ("loss_g", "loss_d", "train_ssim", "train_psnr", "l1", "figure", "ssim_loss", "vgg", "gan", "fm", "temporal"):
                if key in row:   # the mean over ranks = the global batch's value (equal shares)
                    row[key] = float(distributed.all_reduce_mean(torch.tensor(row[key]), dist))
            t_last, imgs = now, 0
            bar.set_postfix(loss=f"{row['loss_g']:.3f}", ssim=f"{row['train_ssim']:.3f}")
        if (step % cfg.val_every == 0 or last) and dist.is_main:
            row = row or {"step": step, "size": size, "seconds": round(time.time() - t_start, 1)}
            row["val_ssim"], row["val_psnr"] = evaluate(gen, data, val_idx, gcfg, cfg.size)
        if row is not None:
            log.write(row)
        if (step % cfg.sample_every == 0 or last) and dist.is_main:
            save_samples(run_dir / "samples" / f"step_{step:06d}.png", gen, data, sample_idx, gcfg, size)
        if step % cfg.save_every == 0 or last or stopping:
            save_checkpoint(run_dir, step, models, optims, scheds, extra={"epoch": epoch})   # every rank
            if dist.is_main:
                export(gen, rcfg, data, run_dir / WEIGHTS_NAME,
                       training={"step": step, "init": str(init) if init else None})
        if out_of_time or stopping:
            break
    bar.close()
    log.close()
    stop.restore()
    if step and dist.is_main and not (run_dir / WEIGHTS_NAME).exists():
        export(gen, rcfg, data, run_dir / WEIGHTS_NAME, training={"step": step})
    return run_dir / WEIGHTS_NAME
