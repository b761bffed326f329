"""Evaluate generators and baselines on held-out songs: Table 1 and Figures 3-4 as report.md.

Scores the real dances, the paper's model (--generator, and --generator-no-contrastive for
the ablation), and baselines trained here on the same training dances with the same step
budget (LSTM of Shlizerman et al. 2018, MelodyNet of Tang et al. 2018, the synthetic world's
rule-based choreographer). DATA is a synthetic set (its val split is held out) or the
ballroom mocap folder (its own song-level train/test split). Writes REPORT_DIR/report.md,
scores.json, style_judge.safetensors and PNG figures.

Example:
  dance2video-train evaluate --generator runs/gen/generator.safetensors --data data/synth \\
      -o docs/evaluation/synthetic --baselines all --songs 20
"""

from __future__ import annotations

import shlex
import sys


def add_arguments(p) -> None:
    from train.evaluation.evaluate import EvalConfig

    c = EvalConfig()
    p.add_argument(
        "--generator",
        default=None,
        metavar="W",
        help="generator .safetensors to judge ('default' = the shipped one; omit for none)",
    )
    p.add_argument(
        "--generator-no-contrastive",
        default=None,
        metavar="W",
        help="the same model trained with --no-contrastive (Fig. 3a and its own row)",
    )
    p.add_argument(
        "--generator-paper",
        default=None,
        metavar="W",
        help="also score a generator trained with the paper's losses and architecture only (--paper)",
    )
    p.add_argument("--data", required=True, metavar="DIR", help="synthetic set folder or ballroom mocap folder")
    p.add_argument("-o", "--out", required=True, metavar="REPORT_DIR", help="folder to write (replaced)")
    p.add_argument("--baselines", default="all", help="all | none | comma list of lstm,melodynet,rule (default all)")
    p.add_argument("--songs", type=int, default=c.songs, help=f"held-out dances scored (default {c.songs}; 0 = all)")
    p.add_argument(
        "--seconds",
        type=float,
        default=c.seconds,
        help=f"each held-out dance cut to S s (default {c.seconds:g}; 0 = whole)",
    )
    p.add_argument(
        "--baseline-steps",
        type=int,
        default=c.baseline_steps,
        help=f"training steps of every baseline (default {c.baseline_steps})",
    )
    p.add_argument(
        "--judge-steps",
        type=int,
        default=c.judge_steps,
        help=f"training steps of the style judge (default {c.judge_steps})",
    )
    p.add_argument(
        "--baseline-store",
        default=None,
        metavar="DIR",
        help="keep trained baselines here and reuse them when data, budget and seed match",
    )
    p.add_argument("--judge", default=None, metavar="W", help="reuse a style_judge.safetensors from an earlier report")
    p.add_argument(
        "--diversity-songs",
        type=int,
        default=c.diversity_songs,
        help=f"songs danced from many initial poses (default {c.diversity_songs})",
    )
    p.add_argument(
        "--diversity-poses",
        type=int,
        default=c.diversity_poses,
        help=f"initial poses per diversity song (default {c.diversity_poses})",
    )
    p.add_argument(
        "--tolerance", type=float, default=c.tolerance, help=f"beat hit tolerance in seconds (default {c.tolerance:g})"
    )
    p.add_argument(
        "--sigma", type=float, default=c.sigma, help=f"Beat Align Score sigma in seconds (default {c.sigma:g})"
    )
    p.add_argument("--cache", default=None, metavar="DIR", help="cache for ballroom music features")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (default 1: small LSTMs run faster on one thread on a shared CPU)",
    )
    p.add_argument(
        "--note",
        action="append",
        default=[],
        metavar="TEXT",
        help="a line for the report's notes, e.g. which training step a generator file is from (repeatable)",
    )
    p.add_argument("--seed", type=int, default=c.seed)


def command_line(args) -> str:
    """The command as typed, rebuilt from the parsed options (non-defaults only)."""
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    defaults = vars(p.parse_args(["--data", "D", "-o", "O"]))
    parts = ["dance2video-train", "evaluate"]
    for key, value in vars(args).items():
        if key in defaults and (key in ("data", "out") or value != defaults[key]):
            flag = "-o" if key == "out" else "--" + key.replace("_", "-")
            for v in value if isinstance(value, list) else [value]:
                parts += [flag, shlex.quote(str(v))]
    return " ".join(parts)


def run(args) -> int:
    import torch

    from generator.contract.errors import InputError
    from train.evaluation.evaluate import BASELINES, EvalConfig
    from train.evaluation.evaluate_report import run_evaluation

    torch.set_num_threads(max(1, args.threads))
    if args.baselines == "all":
        baselines = BASELINES
    elif args.baselines == "none":
        baselines = ()
    else:
        baselines = tuple(b.strip() for b in args.baselines.split(",") if b.strip())
        unknown = set(baselines) - set(BASELINES)
        if unknown:
            raise InputError(None, f"unknown baseline(s) {sorted(unknown)}; known: {', '.join(BASELINES)}")
    for name, v in (
        ("--songs", args.songs),
        ("--baseline-steps", args.baseline_steps),
        ("--judge-steps", args.judge_steps),
        ("--diversity-poses", args.diversity_poses),
    ):
        if v < 0 or (v == 0 and name != "--songs"):
            raise InputError(None, f"{name} must be positive, got {v}")
    cfg = EvalConfig(
        songs=args.songs or None,
        seconds=args.seconds or None,
        tolerance=args.tolerance,
        sigma=args.sigma,
        diversity_songs=args.diversity_songs,
        diversity_poses=args.diversity_poses,
        baselines=baselines,
        baseline_steps=args.baseline_steps,
        judge_steps=args.judge_steps,
        seed=args.seed,
    )
    command = command_line(args)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    run_evaluation(
        args.data,
        args.out,
        cfg,
        args.generator,
        args.generator_no_contrastive,
        args.judge,
        args.cache,
        command,
        log,
        args.baseline_store,
        args.note,
        generator_paper=args.generator_paper,
    )
    return 0
