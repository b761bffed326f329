"""Render a pose sequence (.npz) as a video of the dancer, with a song if given."""
from __future__ import annotations

import time

from renderer.app.commands import common


def add_arguments(p):
    p.add_argument("poses", metavar="POSES.npz", help="21-joint pose sequence")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mp4", help="output video")
    p.add_argument("--music", default=None, help="song to mux in (cut or padded to the poses' length)")
    common.add_render_args(p)


def run(args):
    from generator.music import load_music
    from generator.contract.poses import PoseSequence
    from renderer.app.pipeline import DanceResult, Timings
    from renderer.render import Renderer
    started = time.perf_counter()
    common.check_number("--size", args.size, 16, 2048)
    common.check_output(args.output, inputs=(args.poses, args.music))
    poses = PoseSequence.load(args.poses)
    music = load_music(args.music) if args.music else None
    renderer = Renderer.from_pretrained(args.dancer, device=args.device, precision=args.precision)
    size = int(args.size or renderer.size)
    result = DanceResult(music, poses, renderer.normalize_poses(poses), renderer, size, args.preview, Timings())
    with common.progress(len(poses), "rendering") as bar:
        result.save(args.output, progress=bar.update)
    print(common.summary(args.output, poses.duration, len(poses), started, result.timings))
