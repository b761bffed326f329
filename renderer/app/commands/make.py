"""Make a video of the dancer dancing to a song (music in, mp4 with the song out).

Stages: music features -> dance poses in the chosen style -> poses mapped into the
dancer's frame -> frames rendered one by one -> H.264 + AAC mp4, as long as the song.
"""

from __future__ import annotations

import contextlib
import time

from generator.contract.constants import FPS

from renderer.app.commands import common


def add_arguments(p):
    p.add_argument("music", help="audio file (wav, flac, ogg, mp3, m4a, or a video with sound)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mp4", help="output video")
    common.add_style_args(p)
    common.add_render_args(p)
    p.add_argument("--fps", type=float, default=FPS, help=f"video frame rate (default {FPS})")
    p.add_argument("--poses-out", metavar="P.npz", default=None, help="also save the generated poses")
    p.add_argument(
        "--room",
        metavar="DANCER_DIR",
        default=None,
        help="place the dancer back in the full frame of its room (the dancer folder that "
        "'dance2video-train prepare' wrote); default: dancer-centred frames",
    )
    common.add_quiet_arg(p)


def make_video(
    pipe, music, output, style, seed, size=None, fps=FPS, preview="none", poses_out=None, room=None, progress=None
):
    """``progress``: a renderer.app.progress.Progress (default: a new one on stderr)."""
    started = time.perf_counter()
    with contextlib.ExitStack() as stack:
        if progress is None:
            progress = stack.enter_context(common.progress())
        progress.stage("music features and dance")
        result = pipe(music, style=style, seed=seed, size=size, fps=fps, preview=preview, room=room)
        common.save_with_progress(result, output, progress)
    if poses_out:  # only once the video is complete: an interrupted make leaves no side output
        result.poses.save(poses_out)
    print(common.summary(output, result.music.duration, result.n_frames, started, result.timings))
    return result


def run(args):
    from generator.music import load_music
    from renderer.app.pipeline import Pipeline

    common.check_number("--fps", args.fps, 1, 120)
    common.check_number("--seed", args.seed, 0, 2**63 - 1)
    common.check_number("--size", args.size, 16, 2048)
    common.check_output(args.output, inputs=common.inputs_of(args))
    if args.poses_out:
        common.check_output(args.poses_out, (".npz",), inputs=common.inputs_of(args) + (args.output,))
    with common.progress(args) as progress:
        progress.stage("reading the song")
        music = load_music(args.music)  # bad audio fails before the models load
        progress.stage("loading the models")
        pipe = Pipeline.from_pretrained(args.generator, args.dancer, device=args.device, precision=args.precision)
        make_video(
            pipe,
            music,
            args.output,
            args.style,
            args.seed,
            args.size,
            args.fps,
            args.preview,
            args.poses_out,
            args.room,
            progress=progress,
        )
