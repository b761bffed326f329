"""Run the whole job on the shipped models and the shipped demo song: no arguments needed.

The demo song (renderer/assets/demo_song.ogg) was made by this project's own procedural
music generator; the video shows the default drawn dancer dancing to it.
"""

from __future__ import annotations

from importlib import resources


def add_arguments(p):
    p.add_argument(
        "-o",
        "--output",
        default="dance2video_demo.mp4",
        metavar="OUT.mp4",
        help="output video (default: dance2video_demo.mp4 in the current folder)",
    )
    p.add_argument("--style", default="hiphop", help="style name or mix (default: hiphop)")
    p.add_argument(
        "--preview",
        choices=("none", "skeleton", "side-by-side"),
        default="side-by-side",
        help="show the skeleton beside the dancer (default side-by-side)",
    )
    from renderer.app.commands import common

    common.add_quiet_arg(p)


def run(args):
    from renderer.app.commands import common
    from renderer.app.commands.make import make_video
    from renderer.app.pipeline import Pipeline, demo_song

    common.check_output(args.output)
    with common.progress(args) as progress:
        progress.stage("loading the models")
        pipe = Pipeline.from_pretrained()
        with resources.as_file(demo_song()) as song:
            make_video(pipe, song, args.output, args.style, seed=0, preview=args.preview, progress=progress)
