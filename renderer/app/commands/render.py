"""Render a pose sequence (.npz) as a video of the dancer, with a song if given."""

from __future__ import annotations

import time

from renderer.app.commands import common


def add_arguments(p):
    p.add_argument("poses", metavar="POSES.npz", help="21-joint pose sequence")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mp4", help="output video")
    p.add_argument("--music", default=None, help="song to mux in (cut or padded to the poses' length)")
    common.add_render_args(p)
    common.add_quiet_arg(p)


def run(args):
    from generator.music import load_music
    from generator.contract.poses import PoseSequence
    from renderer.app.pipeline import DanceResult, Timings
    from renderer.render import Renderer

    started = time.perf_counter()
    common.check_number("--size", args.size, 16, 2048)
    common.check_output(args.output, inputs=common.inputs_of(args))
    with common.progress(args) as progress:
        progress.stage("reading the poses and the song")
        poses = PoseSequence.load(args.poses)
        music = load_music(args.music) if args.music else None
        progress.stage("loading the dancer")
        renderer = Renderer.from_pretrained(args.dancer, device=args.device, precision=args.precision)
        size = int(args.size or renderer.size)
        result = DanceResult(music, poses, renderer.normalize_poses(poses), renderer, size, args.preview, Timings())
        common.save_with_progress(result, args.output, progress)
    print(common.summary(args.output, poses.duration, len(poses), started, result.timings))
