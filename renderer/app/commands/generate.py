"""Generate dance poses for a song (a 21-joint pose .npz), optionally with a skeleton preview video."""

from __future__ import annotations

import time

from renderer.app.commands import common


def add_arguments(p):
    p.add_argument("music", help="audio file")
    p.add_argument("-o", "--output", required=True, metavar="POSES.npz", help="output pose sequence")
    common.add_style_args(p)
    p.add_argument(
        "--preview-video",
        metavar="SKEL.mp4",
        default=None,
        help="also write a stick-figure video of the poses with the music",
    )
    p.add_argument("--size", type=int, default=256, help="pose frame size in pixels (default 256)")


def write_skeleton_video(path, poses, music):
    from renderer.labelmap import draw_skeleton
    from renderer.video import VideoWriter

    with VideoWriter(path, poses.fps, poses.size, music=music) as w:
        for kp, cf in zip(poses.keypoints, poses.confidence):
            w.write(draw_skeleton(kp, cf, poses.size))


def run(args):
    from generator.contract.errors import InputError
    from generator.music import load_music, music_features
    from generator.sampling import DanceGenerator
    from renderer.app.pipeline import style_from_file

    if not 16 <= args.size <= 2048:
        raise InputError(None, f"--size must be between 16 and 2048, got {args.size}")
    started = time.perf_counter()
    common.check_number("--seed", args.seed, 0, 2**63 - 1)
    common.check_output(args.output, (".npz",), inputs=common.inputs_of(args))
    if args.preview_video:
        common.check_output(args.preview_video, inputs=common.inputs_of(args) + (args.output,))
    music = load_music(args.music)
    gen = DanceGenerator.from_pretrained(args.generator)
    poses = gen.generate(
        music_features(music), style=style_from_file(args.style), seed=args.seed, size=(args.size, args.size)
    )
    poses.save(args.output)
    if args.preview_video:
        write_skeleton_video(args.preview_video, poses, music)
    print(common.summary(args.output, music.duration, len(poses), started))
