"""Build the real-music training set: recorded songs from Debian game-music packages
(``train/corpus/real_music.json`` lists each with its licence), danced by the rule choreographer
in every style by several dancers: by default real dancers' clips retimed onto each song's
beats (``train.corpus.motion_graph`` over ``train.data.real_motion``), plus the ballroom mocap with its
own music; ``--teacher rule`` for the rule choreographer instead.

  DIR/corpus/songs/*.ogg, corpus.json   the songs (rebuilt from apt, or from --debs)
  DIR/set/index.json, features/, dances/ the data set for `dance2video-train generator --data DIR/set`

The songs of ../shared/data/music are excluded: they are the real-song validation set.

Example:  dance2video-train corpus --out data/real --motion-root ../shared/data --seeds 2
"""

from __future__ import annotations

import sys
import time
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("--out", "-o", required=True, metavar="DIR", help="new folder for the corpus and the data set")
    p.add_argument("--debs", metavar="DIR", help="folder of already downloaded .deb files (default: apt-get download)")
    p.add_argument("--corpus", metavar="DIR", help="an existing corpus folder: only write the data set")
    p.add_argument("--seeds", type=int, default=2, help="dancers per song and style (default 2)")
    p.add_argument(
        "--teacher",
        choices=("real", "rule"),
        default="real",
        help="who dances the songs: real motion retimed to the beat (default) or the rule choreographer",
    )
    p.add_argument(
        "--motion-root",
        metavar="DIR",
        default="../shared/data",
        help="folder holding real_motion/ and dance_with_music/ (default ../shared/data)",
    )
    p.add_argument("--max-seconds", type=float, default=240.0, help="cut songs to this length (default 240)")
    p.add_argument(
        "--street-calm-share",
        type=float,
        default=None,
        metavar="F",
        help="share of the least energetic hiphop and jazz segments the real teacher never draws (default 0.7; 0: all)",
    )


def run(args) -> int:
    from generator.contract.errors import InputError
    from train.corpus.real_music import build_corpus, write_real_set

    if not 1 <= args.seeds <= 16:
        raise InputError(None, f"--seeds must be between 1 and 16, got {args.seeds}")
    if not 10 <= args.max_seconds <= 3600:
        raise InputError(None, f"--max-seconds must be between 10 and 3600, got {args.max_seconds:g}")
    out = Path(args.out)
    start = time.time()
    log = lambda msg: print(msg, file=sys.stderr)
    if args.corpus:
        corpus = Path(args.corpus)
        out.mkdir(parents=True, exist_ok=True)
    else:
        out.mkdir(parents=True, exist_ok=True)
        corpus = out / "corpus"
        index = build_corpus(corpus, args.debs, log=log)
        log(f"{corpus}: {len(index['songs'])} songs, {index['minutes']} min")
    graph = None
    if args.street_calm_share is not None:
        if not 0.0 <= args.street_calm_share < 1.0:
            raise InputError(None, f"--street-calm-share must be in [0, 1), got {args.street_calm_share:g}")
        from train.corpus.motion_graph import MotionGraphConfig

        graph = MotionGraphConfig(calm_share={s: args.street_calm_share for s in MotionGraphConfig().calm_share})
    data = write_real_set(
        corpus,
        out / "set",
        seeds=args.seeds,
        max_seconds=args.max_seconds,
        teacher=args.teacher,
        motion_root=args.motion_root,
        graph=graph,
        log=log,
    )
    splits = [i["split"] for i in data["items"]]
    log(
        f"{out / 'set'}: {splits.count('train')} train / {splits.count('val')} val dances in {time.time() - start:.0f} s"
    )
    return 0
