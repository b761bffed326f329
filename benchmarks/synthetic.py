"""Speed of the synthetic world: drawing dancer frames, making songs, choreographing.

    python benchmarks/synthetic.py [--frames 1000] [--size 256]

Goal (issue 3): 1,000 dancer frames at 256x256 in at most 60 s on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the packages, in a checkout not installed

from generator.music import music_features  # noqa: E402
from train.data.synthetic.choreography import choreograph  # noqa: E402
from train.data.synthetic.dancer import APPEARANCES, draw_dancer  # noqa: E402
from train.data.synthetic.music import make_song  # noqa: E402


def timed(fn, *args, **kw):
    start = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=30.0, help="song length for the song/dance rows")
    args = parser.parse_args()
    size = (args.size, args.size)
    rows = []
    song, t_song = timed(make_song, 0, args.seconds)
    rows.append((f"make_song ({args.seconds:g} s of music)", t_song, ""))
    features, t_feat = timed(music_features, song.music())
    rows.append(("music_features of that song", t_feat, ""))
    dance, t_dance = timed(choreograph, features, "locking", 0, size)
    rows.append((f"choreograph ({len(dance)} frames)", t_dance, ""))
    kp = np.concatenate([dance.keypoints] * (args.frames // len(dance) + 1))[: args.frames]
    names = list(APPEARANCES)
    start = time.perf_counter()
    for t in range(args.frames):
        draw_dancer(kp[t], None, names[t % len(names)], size, return_mask=True)
    t_draw = time.perf_counter() - start
    rows.append(
        (
            f"draw_dancer x {args.frames} at {args.size}x{args.size} (+ mask)",
            t_draw,
            f"{1000 * t_draw / args.frames:.1f} ms/frame; goal <= 60 s per 1000",
        )
    )
    width = max(len(r[0]) for r in rows)
    print(f"{'what':<{width}}  {'seconds':>8}  notes")
    for what, sec, note in rows:
        print(f"{what:<{width}}  {sec:8.2f}  {note}")


if __name__ == "__main__":
    main()
