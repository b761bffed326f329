"""Train the dancer renderer (pix2pixHD + EDN) on a dancer folder, or fine-tune one (--init).

From scratch:  dance2video-train renderer --data DANCER_DIR -o RUN_DIR [--steps N] [--size 256]
Fine-tune:     dance2video-train renderer --data NEW_DANCER -o RUN_DIR --init W.safetensors
               (lower learning rate and a short schedule by default; --freeze encoder ...)
The run folder gets renderer.safetensors (the latest weights), log.csv, samples/*.png
(label | generated | real) and a checkpoint; --resume continues it exactly.
Recipe:        dance2video-train renderer --data DANCER_DIR -o RUN_DIR --recipe person-quick
               (recipes/NAME.toml sets widths, loss weights and schedule, listed in
               recipes/README.md; a flag given here overrides the recipe's value)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from generator.contract.errors import InputError
from renderer.labelmap import LABEL_MODES

FINE_TUNE_LR = 5e-5
FINE_TUNE_STEPS = 1000


def add_arguments(p) -> None:
    # Defaults come from the dataclasses the trainer takes, so the CLI and the API agree.
    from renderer.networks import RendererNetConfig
    from train.renderer_training.discriminators import DiscriminatorConfig
    from train.run import recipes
    from train.renderer_training.losses import LossConfig
    from train.renderer_training import PRESETS, RendererTrainConfig

    t, n, d, lc = RendererTrainConfig(), RendererNetConfig(), DiscriminatorConfig(), LossConfig()
    p.add_argument("--data", required=True, help="dancer folder (frames/, poses.npz, meta.json)")
    p.add_argument("-o", "--out", required=True, help="run folder")
    recipes.add_recipe_arguments(p)
    p.add_argument("--init", help="renderer weights to fine-tune from (.safetensors)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in a run folder that holds an earlier run (its checkpoints and log are removed)",
    )
    p.add_argument("--steps", type=int, help=f"training steps (default {t.steps}, fine-tuning {FINE_TUNE_STEPS})")
    p.add_argument("--size", type=int, default=t.size, help=f"training image size (square, default {t.size})")
    p.add_argument("--lr", type=float, help=f"learning rate (default {t.lr:g}, fine-tuning {FINE_TUNE_LR:g})")
    p.add_argument(
        "--preset",
        choices=list(PRESETS),
        help="from scratch: a measured architecture (realtime: the shipped dancer's, >= 25 fps at "
        "256 px on 2 cores; quality: wider, for offline rendering or a GPU), with exemplars, "
        "body texture and the room; not with --init or the architecture settings",
    )
    p.add_argument(
        "--label-mode",
        choices=list(LABEL_MODES),
        help="label map kind (from scratch default rgb; with --init: the file's, and another one "
        "carries the file's weights over to the richer input)",
    )
    p.add_argument(
        "--composite",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="draw the dancer over a learned plate of the room, set from the folder's "
        "background.png (with --init: the file's choice unless given)",
    )
    p.add_argument(
        "--exemplars",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also condition on a real frame of the dancer warped part by part onto each pose "
        "(a bank of exemplar_count training frames, stored in the weights; needs the "
        "folder's masks/ for a real person; with --init: the file's choice unless given)",
    )
    p.add_argument(
        "--face-window",
        type=float,
        default=None,
        help="add EDN's face enhancer: a residual generator (and, with the GANs, a discriminator) "
        "on a window around the head of this share of the frame side (0.19 holds the head of a "
        "zoomed crop; needs fields labels and the room, as the presets have; 0: none)",
    )
    p.add_argument(
        "--input-rank",
        type=int,
        help="factorise the first convs as a 1x1 conv to this many channels + the KxK conv "
        "(with --init: from the file's weights by truncated SVD; 0 = full)",
    )
    p.add_argument(
        "--freeze",
        nargs="*",
        default=list(t.freeze),
        help="network parts to freeze: encoder bottleneck decoder or parameter-name prefixes",
    )
    p.add_argument("--no-gan", action="store_true", help="L1 + SSIM (+ VGG) only")
    p.add_argument(
        "--vgg-weights",
        help="local VGG19 weights (.safetensors, torchvision names) for the perceptual loss; never downloaded",
    )
    p.add_argument(
        "--max-minutes",
        type=float,
        default=0,
        help="stop and save after this long (0: no limit; a recipe's cpu_clock counts CPU time)",
    )
    p.add_argument("--seed", type=int, default=t.seed)
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's)")
    p.add_argument("--export-fp16", help="also write the final weights as fp16 here (for shipping)")
    recipes.capture_settings(p, recipe_settings(argparse.ArgumentParser(add_help=False), t, n, d, lc))


def recipe_settings(r, t, n, d, lc):
    """The settings a recipe sets and no flag shows (widths, loss weights, the schedule's
    details), declared as flags of a parser that is never shown."""
    r.add_argument(
        "--batch-size", type=int, default=t.batch_size, help=f"frame pairs per step (default {t.batch_size})"
    )
    r.add_argument("--progressive-steps", type=int, default=t.progressive_steps, help="first steps at half size")
    r.add_argument(
        "--decay-from",
        type=float,
        default=t.decay_from,
        help=f"share of the steps after which the learning rate falls linearly to 0 (default "
        f"{t.decay_from:g}; 1: constant, the schedule of a run stopped before its decay)",
    )
    r.add_argument(
        "--texture-lr-scale",
        type=float,
        default=t.texture_lr_scale,
        help=f"the body texture's learning rate in units of lr (default {t.texture_lr_scale:g})",
    )
    r.add_argument(
        "--texture-channels",
        type=int,
        help="channels of a learned texture in the body frame (needs label_mode fields; "
        "0 = none; with init: the file's unless given)",
    )
    r.add_argument(
        "--exemplar-count",
        type=int,
        default=t.exemplar_count,
        help=f"exemplar bank size (default {t.exemplar_count}; each frame adds size x size x 4 bytes "
        "to the weights file)",
    )
    r.add_argument(
        "--exemplar-window",
        type=float,
        default=t.exemplar_window_s,
        help=f"seconds: in training a frame's exemplar is never this close to it in time, so the "
        f"network learns to mend a warp from another pose (default {t.exemplar_window_s:g})",
    )
    r.add_argument(
        "--augment",
        type=float,
        default=t.augment,
        help="see each frame pair through a random view: mirrored (sides swapped), zoomed up to "
        "8 %%, turned up to 4 degrees, shifted up to 5 %%, all times this (default 0: off; "
        "1 for a real person's few hundred frames)",
    )
    r.add_argument(
        "--fine-skip",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="local enhancer: a 1x1 conv from its first full-resolution features to its output "
        "conv (with init: the file's choice unless given; added at zero weight)",
    )
    r.add_argument("--ngf", type=int, default=n.ngf, help=f"network base width (default {n.ngf})")
    r.add_argument("--n-downsample", type=int, default=n.n_downsample)
    r.add_argument("--n-blocks", type=int, default=n.n_blocks)
    r.add_argument(
        "--outer-kernel", type=int, default=n.outer_kernel, help=f"first/last conv kernel (default {n.outer_kernel})"
    )
    r.add_argument("--upsample", choices=["transpose", "resize"], default=n.upsample)
    r.add_argument(
        "--local-enhancer",
        action="store_true",
        help="with init of a global generator trained at half size: add pix2pixHD's 2x local "
        "enhancer and train both at size; without init: build one from scratch",
    )
    r.add_argument("--ngf-local", type=int, default=n.ngf_local, help=f"local enhancer width (default {n.ngf_local})")
    r.add_argument("--ndf", type=int, default=d.ndf, help=f"discriminator base width (default {d.ndf})")
    r.add_argument("--num-d", type=int, default=d.num_d, help=f"discriminator scales (default {d.num_d})")
    r.add_argument("--gan-start", type=int, default=lc.gan_start, help="step at which the GAN losses switch on")
    r.add_argument("--no-temporal", action="store_true", help="no temporal discriminator")
    r.add_argument("--no-feature-matching", action="store_true", help="no discriminator feature matching")
    r.add_argument("--l1-weight", type=float, default=lc.l1_weight, help=f"frame L1 (default {lc.l1_weight:g})")
    r.add_argument(
        "--ssim-weight", type=float, default=lc.ssim_weight, help=f"frame 1 - SSIM (default {lc.ssim_weight:g})"
    )
    r.add_argument(
        "--figure-weight",
        type=float,
        default=lc.figure_weight,
        help="extra L1 on the dancer's pixels (masks/ of the folder, dilated 5 px); 0 turns it off",
    )
    r.add_argument(
        "--figure-mse-weight",
        type=float,
        default=lc.figure_mse_weight,
        help="also squared error on the dancer's pixels (what figure PSNR measures; default 0: off)",
    )
    r.add_argument(
        "--figure-ssim-weight",
        type=float,
        default=lc.figure_ssim_weight,
        help="also 1 - SSIM averaged over the dancer's pixels (what body-crop SSIM measures; default 0: off)",
    )
    r.add_argument(
        "--face-weight",
        type=float,
        default=lc.face_weight,
        help=f"L1 + (1 - SSIM) on the face window, with face_window (default {lc.face_weight:g})",
    )
    r.add_argument(
        "--part-weight",
        type=float,
        default=lc.part_weight,
        help="head and hands count 1 + this times the rest of the figure in the figure loss "
        "(a real person is recognised by them; default 0: off)",
    )
    r.add_argument("--save-every", type=int, default=t.save_every, help="checkpoint every N steps")
    r.add_argument("--sample-every", type=int, default=t.sample_every, help="sample grid every N steps")
    r.add_argument("--val-every", type=int, default=t.val_every, help="validate every N steps")
    r.add_argument("--cpu-clock", action="store_true", help="max_minutes counts this process's CPU time")
    return r


def run(args) -> int:
    from renderer.networks import RendererNetConfig
    from train.renderer_training.discriminators import DiscriminatorConfig
    from train.renderer_training.losses import LossConfig
    from train.run.checkpoint import prepare_run_dir, stopped_status
    from train.renderer_training import RendererTrainConfig, WEIGHTS_NAME, train
    from train.renderer_training.surgery import NetChanges
    from renderer.render import DEFAULT_WEIGHTS
    from train.run import recipes

    recipe, stage = recipes.apply(args, "renderer", "out", WEIGHTS_NAME, DEFAULT_WEIGHTS)
    if args.part_weight < 0:
        raise InputError(None, f"--part-weight must be 0 or more, got {args.part_weight}")
    for name in ("steps", "size", "batch_size", "save_every", "sample_every", "val_every", "exemplar_count"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise InputError(None, f"--{name.replace('_', '-')} must be positive, got {value}")
    if not Path(args.data).is_dir():
        raise InputError(args.data, "dancer folder not found")
    if (
        args.resume
        and not (Path(args.out) / "checkpoint.safetensors").exists()
        and not (Path(args.out) / "checkpoint.prev.safetensors").exists()
    ):
        raise InputError(args.out, "--resume given, but the run folder has no checkpoint")
    fine_tune = args.init is not None
    if args.preset:
        n = RendererNetConfig()
        given = [
            f"--{k.replace('_', '-')}"
            for k, default in (
                ("ngf", n.ngf),
                ("ngf_local", n.ngf_local),
                ("n_downsample", n.n_downsample),
                ("n_blocks", n.n_blocks),
                ("outer_kernel", n.outer_kernel),
                ("upsample", n.upsample),
                ("local_enhancer", False),
                ("label_mode", None),
                ("composite", None),
                ("texture_channels", None),
                ("input_rank", None),
                ("fine_skip", None),
                ("exemplars", None),
            )
            if getattr(args, k) != default
        ]
        if fine_tune or given:
            raise InputError(None, f"--preset sets the architecture from scratch: drop {' '.join(given or ['--init'])}")
    prepare_run_dir(args.out, args.resume, args.overwrite)
    cfg = RendererTrainConfig(
        size=args.size,
        batch_size=args.batch_size,
        steps=args.steps or (FINE_TUNE_STEPS if fine_tune else RendererTrainConfig.steps),
        lr=args.lr or (FINE_TUNE_LR if fine_tune else RendererTrainConfig.lr),
        progressive_steps=args.progressive_steps,
        decay_from=args.decay_from,
        texture_lr_scale=args.texture_lr_scale,
        seed=args.seed,
        freeze=tuple(args.freeze),
        budget_s=60 * args.max_minutes,
        budget_clock="cpu" if args.cpu_clock else "wall",
        save_every=args.save_every,
        sample_every=args.sample_every,
        val_every=args.val_every,
        threads=args.threads,
        exemplar_count=args.exemplar_count,
        exemplar_window_s=args.exemplar_window,
        augment=args.augment,
        changes=NetChanges(
            label_mode=args.label_mode,
            composite=args.composite,
            texture_channels=args.texture_channels,
            input_rank=args.input_rank,
            fine_skip=args.fine_skip,
            grow=args.local_enhancer,
            exemplars=args.exemplars,
            face_window=args.face_window,
        ),
        net=RendererNetConfig(
            ngf=args.ngf,
            n_downsample=args.n_downsample,
            n_blocks=args.n_blocks,
            outer_kernel=args.outer_kernel,
            upsample=args.upsample,
            local_enhancer=args.local_enhancer and not fine_tune,
            ngf_local=args.ngf_local,
        ),
        discriminator=DiscriminatorConfig(ndf=args.ndf, num_d=args.num_d),
        losses=LossConfig(
            gan=not args.no_gan,
            gan_start=args.gan_start,
            temporal_gan=not args.no_temporal,
            feature_matching=not args.no_feature_matching,
            l1_weight=args.l1_weight,
            ssim_weight=args.ssim_weight,
            figure=max(args.figure_weight, args.figure_mse_weight, args.figure_ssim_weight) > 0,
            figure_weight=args.figure_weight,
            figure_mse_weight=args.figure_mse_weight,
            figure_ssim_weight=args.figure_ssim_weight,
            part_weight=args.part_weight,
            face_weight=args.face_weight,
        ),
    )
    if args.preset:
        from train.renderer_training import preset

        cfg.net, cfg.changes = preset(args.preset)
        cfg.changes.face_window = args.face_window
    path = train(
        args.data,
        args.out,
        cfg,
        init=args.init,
        resume=args.resume,
        vgg_weights=args.vgg_weights,
        progress=None,
        recipe=recipe.stamp(stage) if recipe else None,
    )  # None: a bar on a terminal, else lines
    if args.export_fp16:
        from generator.contract.weights import load_weights, save_weights
        from renderer.render import KIND

        tensors, config, extra = load_weights(path, KIND)
        save_weights(args.export_fp16, tensors, KIND, config, extra=extra, dtype=torch.float16)
    print(Path(args.out) / WEIGHTS_NAME)
    return stopped_status()
