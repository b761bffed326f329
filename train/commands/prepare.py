"""Make a dancer folder (frames, poses, background) from a video of one dancer.

Finds the dancer's pose in every frame with MediaPipe (or reads an OpenPose BODY_25 JSON
folder), keeps one person when several are visible, fills short gaps, leaves out long
gaps and poor poses, smooths jitter, crops one box around the dancer resized to --size,
and writes DANCER_DIR/{frames/, poses.npz, meta.json, background.png[, masks/]}.

Example:  dance2video-train prepare my_dance.mp4 -o dancers/me
"""

from __future__ import annotations

import sys

from generator.contract.errors import InputError


def add_arguments(p) -> None:
    from train.data.prepare import PrepareConfig

    c = PrepareConfig()
    p.add_argument("video", help="the dancer's video (any format FFmpeg reads)")
    p.add_argument("-o", "--out", required=True, metavar="DANCER_DIR", help="dancer folder to write")
    p.add_argument(
        "--openpose-json",
        metavar="DIR",
        help="OpenPose BODY_25 output for this video (one *_keypoints.json a frame) instead of running MediaPipe",
    )
    p.add_argument("--size", type=int, default=c.size, help=f"output frame size in pixels (square; default {c.size})")
    p.add_argument(
        "--max-gap",
        type=int,
        default=c.max_gap,
        help="fill detection gaps up to this many frames by interpolation, with lower confidence "
        f"(default {c.max_gap})",
    )
    p.add_argument(
        "--crop",
        choices=("zoom", "auto", "fixed", "follow"),
        default=c.crop_mode,
        help="zoom (default): a box that follows the dancer and zooms so the figure fills it, "
        "smoothed; fixed: one box for the video; follow: a box of constant size that "
        "follows; auto: fixed or follow",
    )
    p.add_argument(
        "--no-stabilise",
        dest="stabilise",
        action="store_false",
        help="leave the camera's own motion in (default: a drifting or shaking camera is held still, "
        "so the room's plate is sharp and lines up with every frame)",
    )
    p.add_argument("--max-frames", type=int, default=c.max_frames, help="use only the first N frames")


def run(args) -> int:
    from train.data.prepare import PrepareConfig, prepare_dancer

    if args.size < 16 or args.size > 4096:
        raise InputError(None, f"--size must be between 16 and 4096, got {args.size}")
    if args.max_gap < 0:
        raise InputError(None, f"--max-gap must be 0 or more, got {args.max_gap}")
    cfg = PrepareConfig(
        size=args.size, max_gap=args.max_gap, crop_mode=args.crop, max_frames=args.max_frames, stabilise=args.stabilise
    )
    meta = prepare_dancer(args.video, args.out, openpose_json=args.openpose_json, config=cfg)
    left = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in meta["frames_left_out"].items() if v) or "none"
    print(
        f"{args.out}: {meta['frames_kept']} of {meta['frames_total']} frames kept "
        f"({meta['frames_filled']} gap-filled; left out: {left}); crop {meta['crop_mode']} "
        f"{[round(v) for v in meta['crop_box']]}; camera {meta['camera']}"
        + (f" (moved up to {meta['largest_motion_px']} px)" if meta["camera"] == "stabilised" else "")
        + f"; {meta['seconds']['total']:.1f} s",
        file=sys.stderr,
    )
    return 0
