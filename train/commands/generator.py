"""Train the music-to-dance generator (transformer music encoder, pose VAE, style producer, Bi-LSTM).

Trains on fixed-length windows of a data set with AdamW, logs RUN_DIR/log.csv (and
TensorBoard when installed), checkpoints every --save-every steps and on Ctrl-C/SIGTERM,
and writes RUN_DIR/generator.safetensors (config, feature standardisation, per-style mean
style embeddings). --export also writes the fp16 file that ships with the package.

The architecture, the rarer loss weights and the noise and move inputs are set by a recipe
(recipes/NAME.toml, listed with their meaning in recipes/README.md); a flag given here
overrides the recipe's value.

Example:  dance2video-train generator --data data/synth -o runs/gen --steps 3000 --export gen16.safetensors
          dance2video-train generator --data DATA/set -o runs/default-generator --recipe default-generator --stage 1
"""

from __future__ import annotations

import sys


# GeneratorConfig's loss weights a run may set, each a --lambda-... flag (0 turns a term off)
LOSS_WEIGHTS = {
    "lambda_velocity": "the frame-to-frame motion L1",
    "lambda_speed": "the per-joint speed L1",
    "lambda_kinetic": "the whole-body log-speed L1 (velocity, speed and kinetic all 0 = the paper's losses only)",
    "lambda_adv": "the music- and style-conditioned sequence discriminator (0: off)",
    "lambda_style": "the contrastive style loss (Eq. 5) on the style embeddings",
    "lambda_style_cls": "the style critic's cross-entropy on the output (0: off)",
    "lambda_spread": "the L1 on each joint's range over the window (0: off)",
    "lambda_feet": "feet on the floor and standing feet still (0: off)",
    "lambda_travel": "the L1 on how far each joint gets in travel_lags frames",
    "lambda_accel": "the L1 on each joint's acceleration magnitude (0: off)",
    "lambda_spectrum": "the L1 on the log magnitude spectrum of each joint's motion (0: off)",
    "lambda_root": "the mid hip's own path in the pose L1 (1: the joints as they are; below 1 the travel is "
    "left more to the sign-free terms)",
}


def add_arguments(p) -> None:
    import argparse
    from generator.model import GeneratorConfig
    from train.run import recipes
    from train.generator_training.trainer import SOURCES, GeneratorTrainConfig

    t, m = GeneratorTrainConfig(), GeneratorConfig()
    p.add_argument("--data", required=True, metavar="DIR", help="data set folder")
    p.add_argument("-o", "--output", required=True, metavar="RUN_DIR", help="run folder (created)")
    recipes.add_recipe_arguments(p)
    p.add_argument(
        "--source",
        default="synthetic",
        choices=SOURCES,
        help="data set kind (default synthetic: a 'dance2video-train synth' folder)",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR from its checkpoint")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in a RUN_DIR that holds an earlier run (its checkpoints and log are removed)",
    )
    p.add_argument("--steps", type=int, default=t.steps, help=f"optimiser steps (default {t.steps})")
    p.add_argument("--epochs", type=int, default=None, help="stop after this many passes over the windows")
    p.add_argument("--batch-size", type=int, default=t.batch_size, help=f"windows a step (default {t.batch_size})")
    p.add_argument("--lr", type=float, default=t.lr, help=f"peak learning rate (default {t.lr})")
    p.add_argument(
        "--init",
        metavar="W.safetensors",
        default=None,
        help="start from a trained generator file (fresh optimiser): its architecture, and its loss "
        "weights where no setting changes them",
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="the paper's model and losses only (Eq. 6): none of our additions (residual initial pose, "
        "style gain, velocity/speed/kinetic/travel terms, kinematic output, discriminator)",
    )
    p.add_argument(
        "--lambda-feet",
        type=float,
        default=None,
        help=f"weight of {LOSS_WEIGHTS['lambda_feet']} (default {m.lambda_feet})",
    )
    p.add_argument(
        "--save-every", type=int, default=t.save_every, help=f"checkpoint every N steps (default {t.save_every})"
    )
    p.add_argument("--threads", type=int, default=t.threads, help=f"torch CPU threads (default {t.threads})")
    p.add_argument("--seed", type=int, default=t.seed, help=f"random seed (default {t.seed})")
    p.add_argument("--export", metavar="W.safetensors", default=None, help="also write the fp16 shipped file here")
    recipes.capture_settings(p, recipe_settings(argparse.ArgumentParser(add_help=False), m))


def recipe_settings(r, m):
    """The settings a recipe sets and no flag shows (the model's architecture, its rarer loss
    terms, the noise and move inputs), declared as flags of a parser that is never shown."""
    r.add_argument(
        "--fresh-decoder",
        action="store_true",
        help="with init: the Bi-LSTM decoder starts afresh, the music encoder, pose VAE and style "
        "producer from the file (a trained decoder learns a new input such as moves slowly)",
    )
    r.add_argument(
        "--refit-moves",
        action="store_true",
        help="with init: fit the move vocabulary anew to this data set (the file's moves are another data set's)",
    )
    r.add_argument("--window", type=int, default=None, help=f"frames a window / generated clip (default {m.window})")
    r.add_argument("--d-model", type=int, default=None, help=f"model width (default {m.d_model})")
    r.add_argument("--no-contrastive", action="store_true", help="leave out the contrastive style loss (Eq. 5)")
    for name, what in LOSS_WEIGHTS.items():
        if name != "lambda_feet":
            r.add_argument(
                "--" + name.replace("_", "-"),
                type=float,
                default=None,
                help=f"weight of {what} (default {getattr(m, name)})",
            )
    r.add_argument(
        "--kinetic-eps",
        type=float,
        default=None,
        help=f"body heights a frame below which the kinetic term counts the body as stopped (default {m.kinetic_eps})",
    )
    r.add_argument(
        "--travel-lags",
        type=int,
        nargs="+",
        default=None,
        metavar="FRAMES",
        help=f"the travel term's lags in frames (default {' '.join(map(str, m.travel_lags))})",
    )
    r.add_argument(
        "--kinematic",
        action="store_true",
        help="output the mid hip and bone directions, joints by forward kinematics (rigid limbs)",
    )
    r.add_argument(
        "--z-noise",
        type=int,
        default=m.z_noise,
        help=f"width of the move vocabulary's guide input to the decoder (default {m.z_noise}: none)",
    )
    r.add_argument(
        "--noise-spans", type=int, default=None, help="spans of a clip, each danced to a move of its own (default 1)"
    )
    r.add_argument(
        "--lambda-prior",
        type=float,
        default=None,
        help="weight of the whole-body speed, travel, spread and spectrum terms on the dance of moves "
        "drawn from the prior too (default 0)",
    )
    r.add_argument(
        "--moves",
        type=int,
        default=None,
        help="a move vocabulary of this many codes, one drawn for each span (needs z_noise and "
        "noise_spans > 1; default 0: off)",
    )
    r.add_argument(
        "--lambda-moves",
        type=float,
        default=None,
        help=f"weight of the move prior's cross-entropy (default {m.lambda_moves})",
    )
    r.add_argument(
        "--lambda-follow",
        type=float,
        default=None,
        help="weight of the L1 between a prior draw's body shape and its drawn moves' centroids (default 0)",
    )
    r.add_argument(
        "--home-pull",
        type=float,
        default=None,
        help="long-term generation: the fraction of the hips' sideways offset from where the song began "
        "that each clip takes back home, while it moves (0: clips chain freely and the hips "
        "random-walk over a song; default 0, or the init file's)",
    )
    r.add_argument(
        "--critics-judge",
        choices=("prior", "target"),
        default="prior",
        help="with moves: the critics judge the dance of moves drawn from the prior (default: what "
        "generation dances) or of the target's own moves",
    )
    return r


def run(args) -> int:
    from generator.contract.errors import InputError
    from generator.model import GeneratorConfig
    from train.run.checkpoint import prepare_run_dir, stopped_status
    from train.generator_training.trainer import GeneratorTrainConfig, init_config, train
    from dataclasses import replace
    from generator.sampling import DEFAULT_WEIGHTS
    from train.run import recipes
    from train.generator_training.trainer import WEIGHTS_NAME

    recipe, stage = recipes.apply(args, "generator", "output", WEIGHTS_NAME, DEFAULT_WEIGHTS)
    if args.refit_moves and args.init is None:
        raise InputError(None, "--refit-moves needs --init (without it the moves are fitted anyway)")
    if args.fresh_decoder and args.init is None:
        raise InputError(None, "--fresh-decoder needs --init (the file the other parts come from)")
    if args.init is not None:
        given = [
            flag
            for flag, value in (
                ("--window", args.window),
                ("--d-model", args.d_model),
                ("--kinematic", args.kinematic or None),
                ("--paper", args.paper or None),
            )
            if value is not None
        ]
        if given:
            raise InputError(None, f"{', '.join(given)}: the architecture comes from --init {args.init}")
        base = init_config(args.init)
    else:
        base = GeneratorConfig()
    args.window = base.window if args.window is None else args.window
    args.d_model = base.d_model if args.d_model is None else args.d_model
    for name in ("steps", "batch_size", "window", "d_model", "save_every", "threads"):
        if getattr(args, name) < 1:
            raise InputError(None, f"--{name.replace('_', '-')} must be at least 1")
    if args.d_model % 4:
        raise InputError(None, "--d-model must be a multiple of 4 (attention heads)")
    tcfg = GeneratorTrainConfig(
        steps=args.steps,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        save_every=args.save_every,
        eval_every=args.save_every,
        contrastive=not args.no_contrastive,
        seed=args.seed,
        threads=args.threads,
        critics_judge=args.critics_judge,
    )
    if args.travel_lags is not None and any(lag < 1 for lag in args.travel_lags):
        raise InputError(None, "--travel-lags must be at least 1 frame")
    if args.kinetic_eps is not None and not args.kinetic_eps > 0:
        raise InputError(None, "--kinetic-eps must be above 0")
    if args.home_pull is not None and not 0 <= args.home_pull <= 1:
        raise InputError(None, "--home-pull must be between 0 and 1")
    if args.noise_spans is not None and args.noise_spans < 1:
        raise InputError(None, "--noise-spans must be at least 1")
    moves = base.moves if args.moves is None else args.moves
    if (moves > 0) != (max(args.z_noise, base.z_noise) > 0):
        raise InputError(
            None,
            "--moves and --z-noise go together: a move vocabulary's guide (--z-noise N) "
            "needs --moves N, and --moves a guide",
        )
    if moves > 0 and (args.noise_spans or base.noise_spans) < 2:
        raise InputError(None, "--moves needs --noise-spans of 2 or more")
    given = {
        name: getattr(args, name)
        for name in (
            *LOSS_WEIGHTS,
            "kinetic_eps",
            "noise_spans",
            "lambda_prior",
            "moves",
            "lambda_moves",
            "lambda_follow",
            "home_pull",
        )
        if getattr(args, name) is not None
    }
    if args.travel_lags is not None:
        given["travel_lags"] = tuple(args.travel_lags)
    if args.paper:
        mcfg = GeneratorConfig(
            window=args.window,
            d_model=args.d_model,
            residual_init=False,
            style_gain=0.0,
            lambda_velocity=0.0,
            lambda_speed=0.0,
            lambda_kinetic=0.0,
        )
    else:
        mcfg = replace(
            base,
            window=args.window,
            d_model=args.d_model,
            kinematic=args.kinematic or base.kinematic,
            z_noise=max(args.z_noise, base.z_noise),
            **given,
        )
    prepare_run_dir(args.output, args.resume, args.overwrite)
    path = train(
        args.data,
        args.output,
        tcfg,
        mcfg,
        source=args.source,
        resume=args.resume,
        export=args.export,
        init=args.init,
        fresh_decoder=args.fresh_decoder,
        refit_moves=args.refit_moves,
        recipe=recipe.stamp(stage) if recipe else None,
    )
    print(f"{path}" + (f" (fp16: {args.export})" if args.export else ""), file=sys.stderr)
    return stopped_status()
