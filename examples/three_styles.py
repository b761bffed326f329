"""The same music danced in three styles, side by side in one video.

python examples/three_styles.py SONG -o three_styles.mp4
"""

import argparse
from importlib import resources

import numpy as np

from generator import load_music
from renderer import Pipeline
from renderer.video import VideoWriter


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("song", nargs="?", help="audio file (default: the shipped demo song)")
    p.add_argument("-o", "--output", default="three_styles.mp4")
    p.add_argument("--styles", default="popping,locking,anime")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    music = load_music(args.song or resources.files("renderer") / "assets" / "demo_song.ogg")

    pipe = Pipeline.from_pretrained()
    results = [pipe(music, style=s, seed=args.seed) for s in args.styles.split(",")]
    size = results[0].size
    with VideoWriter(args.output, results[0].fps, (size * len(results), size), music=music) as out:
        for frames in zip(*(r.frames() for r in results)):  # all streams advance together
            out.write(np.concatenate(frames, axis=1))
    print(f"{args.output}: {args.styles} side by side, {results[0].n_frames} frames")


if __name__ == "__main__":
    main()
