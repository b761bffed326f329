"""Make the synthetic music-to-dance data set and a drawn dancer folder.

Writes procedural songs (with their ground-truth beats), their music features, one
rule-based dance per song per style (popping, locking, anime) with a train/val split, and
a dancer folder (frames, person masks, poses, background) of one drawn dancer:

  DIR/index.json  songs/  features/  dances/  dancer/

Example:  dance2video-train synth --out data/synth --songs 24 --seconds 30 --dancer-frames 1500
"""

from __future__ import annotations

import sys
import time


def add_arguments(p) -> None:
    from train.data.synthetic.appearance import APPEARANCES
    from train.data.synthetic.dataset import SynthConfig

    c = SynthConfig()
    p.add_argument("--out", "-o", required=True, metavar="DIR", help="folder to write (must be new, or an earlier set)")
    p.add_argument(
        "--songs", type=int, default=c.songs, help=f"number of songs (default {c.songs}); each gets 3 dances"
    )
    p.add_argument(
        "--seconds", type=float, default=c.seconds, help=f"length of each song in seconds (default {c.seconds:g})"
    )
    p.add_argument(
        "--dancer-frames",
        type=int,
        default=c.dancer_frames,
        help=f"frames in the dancer folder (default {c.dancer_frames}; 0 = no dancer folder)",
    )
    p.add_argument(
        "--dancer",
        default=c.dancer,
        choices=sorted(APPEARANCES),
        help=f"appearance of the drawn dancer (default {c.dancer})",
    )
    p.add_argument(
        "--size", type=int, default=c.size, help=f"frame size of dances and dancer frames (default {c.size})"
    )
    p.add_argument("--seed", type=int, default=c.seed, help=f"random seed: same seed, same data set (default {c.seed})")


def run(args) -> int:
    from train.data.synthetic.dataset import SynthConfig, make_synthetic_set

    cfg = SynthConfig(
        songs=args.songs,
        seconds=args.seconds,
        dancer_frames=args.dancer_frames,
        dancer=args.dancer,
        seed=args.seed,
        size=args.size,
    )
    start = time.time()
    index = make_synthetic_set(args.out, cfg, progress=sys.stderr.isatty())
    splits = [i["split"] for i in index["items"]]
    print(
        f"{args.out}: {cfg.songs} songs x {len(index['styles'])} styles "
        f"({splits.count('train')} train / {splits.count('val')} val dances), "
        f"dancer '{cfg.dancer}' {cfg.dancer_frames} frames, in {time.time() - start:.0f} s",
        file=sys.stderr,
    )
    return 0
