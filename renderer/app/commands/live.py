"""Dance to music as it plays: a file at its own speed, or standard input ('-').

The dancer follows the music about 0.3 s behind it (the music heard after a frame before it
is danced, and the time to draw it). Output: an mp4 written as it goes (with the music; it
plays as far as it got, also after Ctrl-C), or with '-o -' a YUV4MPEG2 stream on standard
output, each frame flushed as it is made:

    dance2video live song.mp3 -o live.mp4
    ffmpeg -re -i http://stream -f wav - | dance2video live - -o - | ffplay -
    arecord -f S16_LE -r 44100 -c 2 | dance2video live - --rate 44100 --channels 2 -o live.mp4

Where the machine cannot draw every frame in time it lowers the size, then the frame rate,
and says so. Ctrl-C ends it (exit status 130) with the mp4 so far playable.
"""

from __future__ import annotations

import json
import sys

from generator.contract.constants import FPS

from renderer.app.commands import common


def add_arguments(p):
    p.add_argument(
        "music",
        nargs="?",
        default="-",
        help="audio file played at its own speed, or '-' (default) for standard input: "
        "anything FFmpeg decodes (wav, ogg, mp3...) or raw 16-bit PCM with --rate",
    )
    p.add_argument(
        "-o",
        "--output",
        default="live.mp4",
        metavar="OUT.mp4",
        help="mp4 written as it goes (default live.mp4), or '-' for a YUV4MPEG2 stream on stdout",
    )
    common.add_style_args(p)
    p.add_argument(
        "--dancer",
        metavar="W.safetensors",
        default=None,
        help="renderer weights of a dancer, or 'default' / 'fast' (the shipped ones)",
    )
    p.add_argument("--size", type=int, default=None, help="frame size in pixels (default: the dancer's, 256)")
    p.add_argument("--fps", type=float, default=FPS, help=f"frame rate, {FPS} or a divisor of it (default {FPS})")
    p.add_argument("--rate", type=int, default=None, help="standard input is raw signed 16-bit PCM at this rate")
    p.add_argument("--channels", type=int, default=None, help="channels of the raw PCM (default 1)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this much music")
    p.add_argument(
        "--no-pace",
        action="store_true",
        help="take standard input as fast as it comes (by default it is played at its own speed)",
    )
    p.add_argument(
        "--stats-out", metavar="STATS.json", default=None, help="write latency, frames and drops as JSON at the end"
    )
    common.add_quiet_arg(p)


def run(args):
    from renderer.app.live_io import AudioStream, LiveMp4, Y4mOut

    common.check_number("--fps", args.fps, 1, FPS)
    common.check_number("--seed", args.seed, 0, 2**63 - 1)
    common.check_number("--size", args.size, 32, 2048)
    common.check_number("--seconds", args.seconds, 0.1, 24 * 3600)
    common.check_number("--rate", args.rate, 1000, 768000)
    to_stdout = args.output == "-"
    if not to_stdout:
        common.check_output(args.output, inputs=common.inputs_of(args))
    if args.music == "-" and to_stdout is False and sys.stdin.isatty():
        from generator.contract.errors import InputError

        raise InputError("<stdin>", "standard input is a terminal; pipe audio in, or name a file")
    audio = AudioStream(args.music, args.rate, args.channels, pace=not (args.no_pace and args.music == "-"))
    say = (lambda text: None) if args.quiet else None
    from generator.sampling import DanceGenerator
    from renderer.app.live import LiveSession
    from renderer.app.pipeline import style_from_file
    from renderer.render import Renderer

    gen = DanceGenerator.from_pretrained(args.generator)
    renderer = Renderer.from_pretrained(args.dancer, precision="fp32")
    size = int(args.size or renderer.size)
    session = LiveSession(gen, renderer, style_from_file(args.style), args.seed, size, args.fps, say=say)
    sink = (
        Y4mOut(sys.stdout.buffer, args.fps, (size, size))
        if to_stdout
        else LiveMp4(args.output, args.fps, (size, size), audio.rate, audio.channels)
    )
    interrupted = False
    try:
        session.run(audio, [sink], seconds=args.seconds)
    except KeyboardInterrupt:
        interrupted = True
    except BrokenPipeError:
        pass  # the program reading the stream has gone: stop quietly
    finally:
        try:
            sink.close()
        except BrokenPipeError:
            pass
    stats = session.stats.summary(args.fps, size)
    for note in session.stats.notes:
        print(f"dance2video live: {note}", file=sys.stderr)
    if args.stats_out:
        with open(args.stats_out, "w") as f:
            json.dump(stats, f, indent=1)
    if not args.quiet:
        where = "stdout" if to_stdout else args.output
        print(
            f"{where}: {stats['music_s']:.1f} s of music, {stats['frames']} frames at {stats['fps_held']:g} fps, "
            f"{stats['size']} px, latency median {stats['latency_median_s']:.2f} s, p95 "
            f"{stats['latency_p95_s']:.2f} s, {stats['dropped']} dropped",
            file=sys.stderr,
        )
    if interrupted:
        raise KeyboardInterrupt
