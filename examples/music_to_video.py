"""Music to video with the Python API: a song in, an mp4 of the default dancer out.

python examples/music_to_video.py SONG -o out.mp4 --style locking --seed 0
"""

import argparse
from importlib import resources

from renderer import Pipeline


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("song", nargs="?", help="audio file (default: the shipped demo song)")
    p.add_argument("-o", "--output", default="music_to_video.mp4")
    p.add_argument("--style", default="locking")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    song = args.song or resources.files("renderer") / "assets" / "demo_song.ogg"

    pipe = Pipeline.from_pretrained()  # shipped generator + drawn dancer
    result = pipe(song, style=args.style, seed=args.seed)
    result.save(args.output)  # H.264 + AAC with the song
    print(f"{args.output}: {result.n_frames} frames at {result.fps:g} fps, styles known: {pipe.styles}")


if __name__ == "__main__":
    main()
