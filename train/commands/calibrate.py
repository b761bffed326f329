"""Calibrate a generator file to its teacher and to real dancers and write the file with it:
per style, how far its bones swing from its home pose (as far as the data set's dances of the
style range), how fast its standing feet may slide, how far the body may leave a standing
foot before it steps and how far a hovering foot is set down (as high as real dancers' feet
go; ``train.evaluation.calibrate``). The network's weights are unchanged. About three minutes.

Example:
  dance2video-train calibrate --weights runs/gen/generator.safetensors --data data/real/set \\
      --motion-root ../shared/data -o runs/gen/calibrated.safetensors
"""

from __future__ import annotations

import json
import sys


def add_arguments(p) -> None:
    from train.evaluation.calibrate import CalibrationConfig

    c = CalibrationConfig()
    p.add_argument("--weights", required=True, metavar="W", help="generator .safetensors ('default' = the shipped one)")
    p.add_argument(
        "--data", required=True, metavar="DIR", help="the data set it was trained on (its training songs are danced)"
    )
    p.add_argument(
        "--motion-root",
        default="../shared/data",
        metavar="DIR",
        help="folder holding real_motion/ and dance_with_music/ (default ../shared/data)",
    )
    p.add_argument("-o", "--out", required=True, metavar="W", help="generator file to write (may be --weights itself)")
    p.add_argument("--songs", type=int, default=c.songs, help=f"training songs danced for the fit (default {c.songs})")
    p.add_argument("--fp16", action="store_true", help="write fp16 tensors (the shipped form)")


def run(args) -> int:
    import torch

    from generator.contract.errors import InputError
    from generator.contract.poses import PoseSequence
    from generator.contract.weights import load_weights, save_weights
    from generator.music import load_features
    from generator.sampling import KIND, DanceGenerator
    from train.data.datasets import read_synthetic_index
    from train.evaluation.calibrate import CalibrationConfig, calibrate
    from train.data.real_motion import HELD_OUT_BALLROOM, real_motion_library

    if args.songs < 1:
        raise InputError(None, f"--songs must be at least 1, got {args.songs}")
    torch.set_num_threads(1)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    path = None if args.weights == "default" else args.weights
    gen = DanceGenerator.from_pretrained(path)
    root, index = read_synthetic_index(args.data)
    train_items = [it for it in index["items"] if it.get("split") == "train" and not it["song"].startswith("ballroom")]
    songs = sorted({it["features"] for it in train_items})[: args.songs]
    if not songs:
        raise InputError(root / "index.json", "no training song to dance")
    features = [load_features(root / s) for s in songs]
    teacher: dict[str, list] = {}
    for it in train_items:
        if it["features"] in songs:
            teacher.setdefault(it["style"], []).append(PoseSequence.load(root / it["dance"]).keypoints)
    motions = [m for m in real_motion_library(args.motion_root) if m.name.split("/")[-1] not in HELD_OUT_BALLROOM]
    if not motions:
        raise InputError(args.motion_root, "no real motion found (see ../shared/data/real_motion)")
    meta, report = calibrate(gen, features, motions, CalibrationConfig(songs=args.songs), log, teacher)
    tensors, config, extra = load_weights(gen.source, KIND)
    extra = {**extra, **meta, "calibration": {"songs": [s.split("/")[-1] for s in songs], "styles": report}}
    save_weights(args.out, tensors, KIND, config, extra, dtype=torch.float16 if args.fp16 else None)
    print(json.dumps(report, indent=1))
    return 0
