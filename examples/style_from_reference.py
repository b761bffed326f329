"""Take the style from a reference dance clip (a pose .npz or a video of a dancer) and
dance a song in it.

    python examples/style_from_reference.py REF.npz SONG -o out.mp4
"""

import argparse
from importlib import resources

import numpy as np

from generator import PoseSequence
from renderer import Pipeline
from renderer.app.pipeline import style_from_file


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("reference", help="reference dance: pose .npz or a dancer video")
    p.add_argument("song", nargs="?", help="audio file (default: the shipped demo song)")
    p.add_argument("-o", "--output", default="style_from_reference.mp4")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    song = args.song or resources.files("renderer") / "assets" / "demo_song.ogg"

    pipe = Pipeline.from_pretrained()
    reference = style_from_file(args.reference)  # PoseSequence from .npz or from video
    assert isinstance(reference, PoseSequence)
    result = pipe(song, style=reference, seed=args.seed)
    result.save(args.output)
    # Where the reference's style embedding lies among the named styles' embeddings.
    ref = pipe.generator.style_embedding(reference)
    dist = {name: float(np.linalg.norm(ref - pipe.generator.style_embedding(name))) for name in pipe.styles}
    print(
        f"{args.output}: reference {args.reference} is closest to {min(dist, key=dist.get)} "
        f"(embedding distances: {', '.join(f'{n} {d:.2f}' for n, d in sorted(dist.items(), key=lambda x: x[1]))})"
    )


if __name__ == "__main__":
    main()
