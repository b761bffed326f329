"""A contact strip of a dance to a real song: does the whole body dance (steps, travel,
bounce) or stand planted waving its arms?

Rows: the shipped generator in each style and, below each, the rule choreographer of the
same song (what it learned from). Each row is a strip of skeletons every ``--step`` s in
the same fixed frame (so travel shows as the figure moving across tiles), with a ghost of
the first pose, and the beat-by-beat path of the mid hip and ankles drawn under it.

    python benchmarks/dance_strip.py [--song ../shared/data/music/supertux_chipdisko.ogg]
        [--start 20] [--tiles 10] [--step 0.4] [--seeds 0] [--out docs/img/dance_strip_real.png]

``--seeds 0,2`` draws a row for each seed (even seeds: the same side leads), to see whether
two seeds dance two dances.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # the packages, in a checkout not installed

from generator import DanceGenerator, load_music, music_features  # noqa: E402
from generator.contract.files import atomic_path  # noqa: E402
from generator.contract.skeleton import J  # noqa: E402
from renderer.labelmap import draw_skeleton  # noqa: E402
from train.synthetic.choreography import choreograph  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SIZE = 160


def strip(kp: np.ndarray, fps: float, start: float, tiles: int, step: float, label: str) -> np.ndarray:
    cf = np.ones(kp.shape[1], np.float32)
    scale = SIZE / 256
    first = int(start * fps)
    cells = []
    for i in range(tiles):
        t = min(first + int(round(i * step * fps)), len(kp) - 1)
        tile = np.full((SIZE, SIZE, 3), 255, np.uint8)
        ghost = draw_skeleton(kp[first] * scale, cf, (SIZE, SIZE))
        tile = np.where(ghost.any(-1, keepdims=True), (0.85 * 255 + 0.15 * ghost).astype(np.uint8), tile)
        drawn = draw_skeleton(kp[t] * scale, cf, (SIZE, SIZE))
        tile = np.where(drawn.any(-1, keepdims=True), drawn, tile)
        # the path of the hip and ankles up to this tile
        for j, colour in ((J["mid_hip"], (0, 0, 0)), (J["r_ankle"], (200, 0, 0)), (J["l_ankle"], (0, 0, 200))):
            pts = (kp[first:t + 1, j] * scale).astype(np.int32)
            if len(pts) > 1:
                cv2.polylines(tile, [pts.reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
        cv2.putText(tile, f"{t / fps:.1f}s", (4, SIZE - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(tile, (0, 0), (SIZE - 1, SIZE - 1), (180, 180, 180), 1)
        cells.append(tile)
    row = np.concatenate(cells, axis=1)
    band = np.full((18, row.shape[1], 3), 255, np.uint8)
    cv2.putText(band, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, row], axis=0)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--song", default=str(REPO.parent / "shared" / "data" / "music" / "supertux_chipdisko.ogg"))
    p.add_argument("--weights", default=None, help="generator file (default: the shipped one)")
    p.add_argument("--start", type=float, default=20.0)
    p.add_argument("--tiles", type=int, default=10)
    p.add_argument("--step", type=float, default=0.4)
    p.add_argument("--seeds", default="0", help="comma-separated generator seeds, a row each (default 0)")
    p.add_argument("--out", default=str(REPO / "docs" / "img" / "dance_strip_real.png"))
    args = p.parse_args(argv)
    if not Path(args.song).is_file():
        print(f"skipped: no song at {args.song}")
        return
    feats = music_features(load_music(args.song))
    gen = DanceGenerator.from_pretrained(args.weights)
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    for style in gen.styles:
        for seed in seeds:
            kp = gen.generate(feats, style=style, seed=seed).keypoints
            label = f"generated, {style} ({Path(args.song).stem})" + (f", seed {seed}" if len(seeds) > 1 else "")
            rows.append(strip(kp, 30.0, args.start, args.tiles, args.step, label))
        if style in ("popping", "locking", "anime"):
            rule = choreograph(feats, style, seed=0).keypoints
            rows.append(strip(rule, 30.0, args.start, args.tiles, args.step, f"rule choreographer, {style}"))
    image = np.concatenate(rows, axis=0)
    with atomic_path(args.out, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise SystemExit(f"{args.out}: could not write the PNG")
    print(f"{args.out}: {image.shape[1]}x{image.shape[0]}")


if __name__ == "__main__":
    main()
