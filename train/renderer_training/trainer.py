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
from copy import deepcopy
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from generator.contract.errors import InputError
from renderer.networks import RendererNetConfig, build_net, net_input
from train.renderer_training.discriminators import DiscriminatorConfig, MultiscaleDiscriminator
from renderer.render import RendererConfig
import train.run.distributed as distributed
from train.run.loop import TrainingRun, linear_decay, seed_everything, set_lr
from train.renderer_training.losses import (
    LossConfig,
    VGG19Features,
    VGGLoss,
    feature_matching_loss,
    lsgan_loss,
    psnr,
    reconstruction_loss,
    ssim,
    ssim_loss,
)
from train.renderer_training.data import DancerFrames, resize_to, view_pair
from train.renderer_training.export import export
from train.renderer_training.samples import evaluate, save_samples, set_plate
from train.renderer_training.surgery import NetChanges, freeze, load_init

WEIGHTS_NAME = "renderer.safetensors"
EXEMPLAR_WINDOW_SHARE = 0.05  # the exclusion window is at most this share of the training frames
PRESETS = {"realtime": dict(ngf=8, ngf_local=8), "quality": dict(ngf=24, ngf_local=16)}  # widths (preset())
TERM_COLUMNS = (
    ("l1", "l1"),
    ("figure", "figure"),
    ("figure_ssim", "figure_ssim"),
    ("ssim", "ssim_loss"),
    ("vgg", "vgg"),
    ("gan", "gan"),
    ("face", "face"),
    ("face_gan", "face_gan"),
    ("fm", "fm"),
    ("temporal", "temporal"),
)  # reconstruction_loss's terms -> log columns
MEAN_OVER_RANKS = (
    "loss_g",
    "loss_d",
    "train_ssim",
    "train_psnr",
    "l1",
    "figure",
    "figure_ssim",
    "ssim_loss",
    "vgg",
    "gan",
    "fm",
    "temporal",
    "face",
    "face_gan",
)
LOG_FIELDS = [
    "step",
    "size",
    "seconds",
    "img_per_s",
    "lr",
    "loss_g",
    "l1",
    "figure",
    "figure_ssim",
    "ssim_loss",
    "vgg",
    "gan",
    "fm",
    "temporal",
    "face",
    "face_gan",
    "loss_d",
    "train_ssim",
    "train_psnr",
    "val_ssim",
    "val_psnr",
]


def preset(name: str) -> tuple[RendererNetConfig, NetChanges]:
    """A renderer architecture to train from scratch, chosen by measurement (docs/own_dancer.md):
    "realtime" is the shipped default dancer's (>= 25 fps at 256 px on 2 CPU cores); "quality"
    is wider, for offline rendering or a GPU. Both draw over the room (composite), see the
    body-frame fields with a body texture, and take a warped exemplar of the dancer."""
    if name not in PRESETS:
        raise InputError(None, f"unknown renderer preset {name!r} (choose from {', '.join(PRESETS)})")
    net = RendererNetConfig(**PRESETS[name], local_enhancer=True, fine_skip=True, input_rank=8)
    return net, NetChanges(label_mode="fields", composite=True, texture_channels=4, exemplars=True)


@dataclass
class RendererTrainConfig:
    size: int = 256
    steps: int = 4000
    batch_size: int = 2  # pairs per step (each pair = 2 generated frames)
    lr: float = 2e-4
    beta1: float = 0.5
    decay_from: float = 0.6  # linear lr decay to 0 over the last 40% of the steps
    progressive_steps: int = 0  # this many first steps at half size (coarse to fine)
    seed: int = 0
    save_every: int = 250
    sample_every: int = 250
    log_every: int = 10
    val_every: int = 250
    val_fraction: float = 0.05  # the last frames of the folder, never trained on
    freeze: tuple[str, ...] = ()  # "encoder", "bottleneck", "decoder" or parameter-name prefixes
    texture_lr_scale: float = 50.0  # the body texture's learning rate, in units of lr
    budget_s: float = 0.0  # stop (and save) after this many seconds; 0 = no limit
    budget_clock: str = "wall"  # "wall" or "cpu" (this process's CPU time: fair on a shared machine)
    threads: int | None = None  # torch CPU threads (None: torch's default)
    exemplar_count: int = 64  # with exemplar channels: bank frames chosen from the training frames
    exemplar_window_s: float = 1.0  # a training frame's exemplar is never this close to it in time
    # (at most EXEMPLAR_WINDOW_SHARE of the training frames)
    augment: float = 0.0  # > 0: each pair through a random mirror / zoom / turn / shift (1: full)
    net: RendererNetConfig = field(default_factory=RendererNetConfig)  # from scratch; with init, the file's
    changes: NetChanges = field(default_factory=NetChanges)  # architecture options given for this run
    discriminator: DiscriminatorConfig = field(default_factory=DiscriminatorConfig)
    losses: LossConfig = field(default_factory=LossConfig)


class FramePair(torch.nn.Module):
    """Frames t-1 (from a blank previous frame) and t (from the generated t-1), as EDN trains."""

    def __init__(self, gen: torch.nn.Module, cfg: RendererNetConfig):
        super().__init__()
        self.gen, self.cfg = gen, cfg

    def forward(
        self,
        label0: torch.Tensor,
        label1: torch.Tensor,
        plate0: torch.Tensor | None = None,
        plate1: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        set_plate(self.gen, plate0)
        f0 = self.gen(net_input(label0, None, self.cfg))
        set_plate(self.gen, plate1)
        f1 = self.gen(net_input(label1, f0, self.cfg))
        set_plate(self.gen, None)
        return f0, f1


def train(
    data_dir: str | Path,
    run_dir: str | Path,
    cfg: RendererTrainConfig,
    init: str | Path | None = None,
    resume: bool = False,
    vgg_weights: str | Path | None = None,
    progress: bool | None = None,
    recipe: dict | None = None,
) -> Path:
    """Train on a dancer folder (from ``init`` weights: fine-tune); returns RUN_DIR/renderer.safetensors.
    ``cfg`` is not changed: the network this run trains is saved in RUN_DIR/config.json. ``recipe``:
    the recipe name, hash and stage that the weights' metadata records."""
    cfg = deepcopy(cfg)
    if not 0 <= cfg.augment <= 2:
        raise InputError(None, f"augment must be between 0 and 2, got {cfg.augment}")
    if not 0 <= cfg.exemplar_window_s < 1e6:
        raise InputError(None, f"the exemplar window must be 0 s or more, got {cfg.exemplar_window_s}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(cfg.seed, cfg.threads)
    dist = distributed.init(device="cpu")  # torchrun: one rank per process, gloo; else a single process
    per_rank = distributed.split_batch(cfg.batch_size, dist)

    # --- the network --------------------------------------------------------------------------
    if init is not None:  # fine-tune: architecture and label mode from the file
        gen, file_cfg = load_init(init, cfg.changes)
        rcfg = RendererConfig(file_cfg.net, cfg.size, file_cfg.label_mode)  # the size is this run's
    else:
        label_mode = cfg.changes.label_mode or "rgb"
        net_cfg = replace(replace(cfg.changes, label_mode=label_mode).apply(cfg.net), background_size=cfg.size)
        try:
            gen = build_net(net_cfg)
        except ValueError as err:
            raise InputError(None, str(err)) from None
        rcfg = RendererConfig(net_cfg, cfg.size, label_mode)
    ncfg = rcfg.net

    # --- data ---------------------------------------------------------------------------------
    data = DancerFrames(data_dir, cfg.size, rcfg.label_mode, cfg.losses.figure_dilate)
    if ncfg.composite:  # a new dancer's room (a resumed run loads its own below)
        if ncfg.background_size != cfg.size:
            raise InputError(
                init,
                f"the renderer's background plate is {ncfg.background_size} px, training asks for --size {cfg.size}",
            )
        plate = torch.from_numpy(data.background()).permute(2, 0, 1)[None].float() / 127.5 - 1
        with torch.no_grad():
            gen.background.copy_(plate)
    if ncfg.composite and (data.plates is not None or cfg.augment):
        gen.background.requires_grad_(False)  # each frame brings its own view of the room
    train_ends, val_idx = data.split(cfg.val_fraction)
    if len(train_ends) < cfg.batch_size:
        raise InputError(data_dir, f"too few frames to train on ({len(train_ends)} pairs)")
    if ncfg.exemplar_channels:  # chosen from the training frames only
        n_train = int(train_ends.max()) + 1
        data.build_bank(
            cfg.exemplar_count, np.arange(n_train), exemplar_window(cfg.exemplar_window_s, data.poses.fps, n_train)
        )
    n_frozen = freeze(gen, tuple(cfg.freeze)) if cfg.freeze else 0

    # --- losses, discriminators, optimisers -----------------------------------------------------
    lc = cfg.losses
    vgg = None
    if vgg_weights is not None:
        vgg, lc.vgg = VGGLoss(VGG19Features.from_file(vgg_weights)), True
    cin = ncfg.label_channels + ncfg.output_channels
    d_image = MultiscaleDiscriminator(DiscriminatorConfig(**{**asdict(cfg.discriminator), "input_channels": cin}))
    d_temporal = MultiscaleDiscriminator(
        DiscriminatorConfig(**{**asdict(cfg.discriminator), "input_channels": 2 * cin})
    )
    face = getattr(gen, "face", None)  # EDN's face enhancer, with its own discriminator on the window
    d_face = (
        None
        if face is None
        else MultiscaleDiscriminator(
            DiscriminatorConfig(
                input_channels=cin,
                ndf=cfg.discriminator.ndf,
                n_layers=2,
                num_d=1,
                max_channels=cfg.discriminator.max_channels,
            )
        )
    )
    for m in (gen, d_image, d_temporal, d_face):
        if m is not None:
            m.to(memory_format=torch.channels_last).train()
    # Adam moves each weight ~lr a step: a texture starting as faint noise would need thousands
    # of steps to become a pattern at the network's lr, so it gets its own, larger one.
    texture = [p for n, p in gen.named_parameters() if n.endswith("texture") and p.requires_grad]
    rest = [p for n, p in gen.named_parameters() if not n.endswith("texture") and p.requires_grad]
    opt_g = torch.optim.Adam(
        [{"params": rest, "lr_scale": 1.0}, {"params": texture, "lr_scale": cfg.texture_lr_scale}],
        lr=cfg.lr,
        betas=(cfg.beta1, 0.999),
    )
    discriminators = {"D": d_image, "Dt": d_temporal, **({"Df": d_face} if d_face is not None else {})}
    opt_d = torch.optim.Adam(
        [p for d in discriminators.values() for p in d.parameters()], lr=cfg.lr, betas=(cfg.beta1, 0.999)
    )
    run = TrainingRun(
        run_dir,
        cfg.steps,
        {"G": gen, **discriminators},
        {"G": opt_g, "D": opt_d},
        LOG_FIELDS,
        save_every=cfg.save_every,
        dist=dist,
        desc="renderer",
        progress=progress,
        budget_s=cfg.budget_s,
        clock=cfg.budget_clock,
        extra={"epoch": 0},
        write_weights=lambda step: export(
            gen,
            rcfg,
            data,
            run_dir / WEIGHTS_NAME,
            training={"step": step, "init": str(init) if init else None, **({"recipe": recipe} if recipe else {})},
        ),
    )
    step = run.resume() if resume else 0
    (run_dir / "config.json").write_text(
        json.dumps(
            {
                "train": asdict(cfg),
                "renderer": rcfg.to_dict(),
                "init": str(init) if init else None,
                "frozen_tensors": n_frozen,
            },
            indent=1,
            default=str,
        )
    )
    # DDP wants one forward per backward: both frames of a pair go through one module call.
    # A local enhancer leaves its global net's output layer unused.
    g_net = distributed.wrap_model(FramePair(gen, ncfg), dist, find_unused_parameters=ncfg.local_enhancer)
    d_net, dt_net = (distributed.wrap_model(m, dist) for m in (d_image, d_temporal))
    sample_idx = np.linspace(1, max(1, len(data.images) - 1), 4).astype(int)
    sample_idx = np.stack([sample_idx - 1, sample_idx], 1).ravel()
    ends_per_epoch = len(train_ends) // cfg.batch_size
    t_start, t_last, imgs = time.time(), time.time(), 0

    # --- the loop -----------------------------------------------------------------------------
    while run.keep_going(step):
        # Data order comes only from (seed, epoch); resuming mid-epoch continues the same order.
        epoch, k = divmod(step, ends_per_epoch)
        run.extra["epoch"] = epoch
        order = torch.randperm(len(train_ends), generator=torch.Generator().manual_seed(cfg.seed + epoch))
        ends = train_ends[order[k * cfg.batch_size : (k + 1) * cfg.batch_size].numpy()]
        ends = ends[dist.rank * per_rank : (dist.rank + 1) * per_rank]  # this rank's share of the global batch
        size = cfg.size // 2 if step < cfg.progressive_steps else cfg.size
        view_rng = np.random.default_rng([cfg.seed, step])  # from (seed, step): resumes exactly
        labels, images, masks, plates = _batch(data, ends, size, lc.part_weight, cfg.augment, view_rng)
        lr = cfg.lr * linear_decay(step, cfg.steps, cfg.decay_from)
        set_lr((opt_g, opt_d), lr)
        cl = lambda x: x.contiguous(memory_format=torch.channels_last)  # noqa: E731
        l0, l1, r0, r1 = cl(labels[:, 0]), cl(labels[:, 1]), cl(images[:, 0]), cl(images[:, 1])

        # Generator: two consecutive frames, the second conditioned on the first generated one.
        f0, f1 = g_net(l0, l1, *(plates or (None, None)))
        fake, real, lab = torch.cat([f0, f1]), torch.cat([r0, r1]), torch.cat([l0, l1])
        terms = reconstruction_loss(fake, real, lc, vgg, masks)
        adversarial = lc.gan and step >= lc.gan_start
        if face is not None:
            corners, _ = face.boxes(lab)
            win = face.window(size)
            lab_face, fake_face, real_face = (face.crop(t, corners, win) for t in (lab, fake, real))
            if lc.face_weight:
                terms["face"] = lc.face_weight * (
                    F.l1_loss(fake_face, real_face) + ssim_loss(fake_face, real_face, lc.ssim_window)
                )
            if adversarial:
                d_face.requires_grad_(False)
                terms["face_gan"] = lc.gan_weight * lsgan_loss(d_face(torch.cat([lab_face, fake_face], 1)), True)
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
                loss_d = loss_d + 0.5 * (
                    lsgan_loss(dt_net(pair_fake.detach()), False) + lsgan_loss(dt_net(pair_real), True)
                )
            if face is not None:
                d_face.requires_grad_(True)
                loss_d = loss_d + 0.5 * (
                    lsgan_loss(d_face(torch.cat([lab_face, fake_face.detach()], 1)), False)
                    + lsgan_loss(d_face(torch.cat([lab_face, real_face], 1)), True)
                )
            opt_d.zero_grad(set_to_none=True)
            loss_d.backward()
            opt_d.step()
        step += 1
        imgs += 2 * labels.shape[0]

        # Log every log_every steps, validate and sample every val_every / sample_every, and at the end.
        row = postfix = None
        last = step == cfg.steps
        if step % cfg.log_every == 0 or last:
            now = time.time()
            with torch.no_grad():
                row = {
                    "step": step,
                    "size": size,
                    "seconds": round(now - t_start, 1),
                    "img_per_s": round(imgs / max(now - t_last, 1e-6), 2),
                    "lr": lr,
                    "loss_g": float(loss_g.detach()),
                    "loss_d": float(loss_d.detach()),
                    "train_ssim": float(ssim(fake, real)),
                    "train_psnr": float(psnr(fake, real)),
                }
            for key, name in TERM_COLUMNS:
                if key in terms:
                    row[name] = float(terms[key].detach())
            for key in MEAN_OVER_RANKS:
                if key in row:  # the mean over ranks = the global batch's value (equal shares)
                    row[key] = float(distributed.all_reduce_mean(torch.tensor(row[key]), dist))
            t_last, imgs = now, 0
            postfix = {"loss": f"{row['loss_g']:.3f}", "ssim": f"{row['train_ssim']:.3f}"}
        if (step % cfg.val_every == 0 or last) and dist.is_main:
            row = row or {"step": step, "size": size, "seconds": round(time.time() - t_start, 1)}
            row["val_ssim"], row["val_psnr"] = evaluate(gen, data, val_idx, ncfg, cfg.size)
        if (step % cfg.sample_every == 0 or last) and dist.is_main:
            save_samples(run_dir / "samples" / f"step_{step:06d}.png", gen, data, sample_idx, ncfg, size)
        run.end_step(step, row, postfix)
    run.finish(step)
    return run_dir / WEIGHTS_NAME


def exemplar_window(seconds: float, fps: float, n_train: int) -> int:
    """Frames around a training frame that may not be its exemplar: ``seconds`` of them, but a
    short clip has few poses and a window of most of it leaves only far-off exemplars to learn
    from (measured on a 2.6 s clip: 1 s loses 1 dB against 0.1 s), so at most
    EXEMPLAR_WINDOW_SHARE of the training frames."""
    return int(round(min(seconds * fps, EXEMPLAR_WINDOW_SHARE * n_train)))


def _batch(
    data: DancerFrames,
    ends: np.ndarray,
    size: int,
    part_weight: float,
    augment: float = 0.0,
    rng: np.random.Generator | None = None,
):
    """Labels and images (B, 2, C, size, size) of the pairs ending at ``ends``, the figure masks
    of both frames stacked (2B, 1, size, size; head and hands weigh 1 + ``part_weight``), or None,
    and each frame's view of the room ([plates t-1, plates t]), or None. ``augment`` > 0: each
    pair through a random view (``view_pair``), drawn from ``rng``."""
    pair = np.stack([ends - 1, ends], 1)
    v = view_pair(data, ends, rng, augment)
    to = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    labels = torch.from_numpy(data.labels(pair, v["views"]))
    images = to(v["images"]).permute(0, 1, 4, 2, 3) / 127.5 - 1
    masks = None if v["masks"] is None else to(v["masks"]).unsqueeze(2)
    plates = None if v["plates"] is None else to(v["plates"]).movedim(-1, -3) / 127.5 - 1
    parts = (
        data.part_masks(pair, poses=(v["keypoints"], v["confidence"])) if part_weight and masks is not None else None
    )
    b = labels.shape[0]
    labels = resize_to(labels.flatten(0, 1), size).unflatten(0, (b, 2)).contiguous()
    images = resize_to(images.flatten(0, 1), size).unflatten(0, (b, 2)).contiguous()
    if masks is not None:
        masks = (resize_to(masks.flatten(0, 1), size) > 0).float().unflatten(0, (b, 2))
        masks = torch.cat([masks[:, 0], masks[:, 1]])
        if parts is not None:
            parts = (resize_to(parts.flatten(0, 1), size) > 0).float().unflatten(0, (b, 2))
            masks = masks * (1 + part_weight * torch.cat([parts[:, 0], parts[:, 1]]))
    if plates is not None:
        plates = resize_to(plates.flatten(0, 1), size).unflatten(0, (b, 2))
        plates = [plates[:, 0].contiguous(), plates[:, 1].contiguous()]
    return labels, images, masks, plates
