"""Regenerate docs/img/demo_strip.png from the shipped models: `dance2video demo`'s job (the
shipped demo song, style popping, seed 0, side-by-side preview) and four of its frames in a
2x2 grid (stick figure | rendered dancer). Rerun after retraining either model.

    python benchmarks/demo_strip.py [--out docs/img/demo_strip.png] [--times 2 5 8 11]
"""

from __future__ import annotations

import argparse
import sys
import time
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the packages, in a checkout not installed

from generator.contract.files import atomic_path
from renderer import Pipeline


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "img" / "demo_strip.png"))
    p.add_argument("--times", type=float, nargs=4, default=[2.0, 5.0, 8.0, 11.0], help="seconds of the 4 frames")
    p.add_argument("--style", default="popping")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    started = time.perf_counter()
    pipe = Pipeline.from_pretrained()
    with resources.as_file(resources.files("renderer") / "assets" / "demo_song.ogg") as song:
        result = pipe(song, style=args.style, seed=args.seed, preview="side-by-side")
    wanted = {min(int(round(t * result.fps)), result.n_frames - 1): i for i, t in enumerate(args.times)}
    picked = [None] * 4
    for t, frame in enumerate(result.frames()):  # the temporal chain needs every frame before
        if t in wanted:
            picked[wanted[t]] = frame
        if all(f is not None for f in picked):
            break
    grid = np.concatenate([np.concatenate(picked[:2], axis=1), np.concatenate(picked[2:], axis=1)], axis=0)
    with atomic_path(args.out, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)):
            raise SystemExit(f"{args.out}: could not write the PNG")
    print(
        f"{args.out}: {grid.shape[1]}x{grid.shape[0]}, frames {sorted(wanted)} of {result.n_frames} "
        f"(style {args.style}, seed {args.seed}), {time.perf_counter() - started:.1f} s"
    )


if __name__ == "__main__":
    main()
