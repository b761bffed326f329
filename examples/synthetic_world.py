"""Look at the synthetic world: a contact sheet of the drawn dancers dancing each style,
and a short skeleton video per style with its procedural song (plus one drawn-dancer video).

    python examples/synthetic_world.py --out synthetic_world_out [--seconds 10] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from generator.music import music_features
from renderer.labelmap import draw_skeleton
from renderer.video import VideoWriter
from train.data.synthetic.choreography import choreograph
from train.data.synthetic.dancer import APPEARANCES, draw_dancer
from train.data.synthetic.moves import STYLES
from train.data.synthetic.music import make_song

SIZE = (256, 256)


def label(image: np.ndarray, text: str) -> np.ndarray:
    cv2.putText(image, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def contact_sheet(features: np.ndarray, seed: int, per_style: int = 3) -> np.ndarray:
    """Rows: appearances; columns: ``per_style`` frames of each style (the same moments)."""
    T = len(features)
    moments = np.linspace(0.15 * T, 0.85 * T, per_style).astype(int)
    rows = []
    for a, name in enumerate(APPEARANCES):
        body = APPEARANCES[name].body()
        cells = []
        for s, style in enumerate(STYLES):
            dance = choreograph(features, style, seed=seed + 10 * a + s, size=SIZE, body=body)
            for t in moments:
                cell = draw_dancer(dance.keypoints[t], dance.confidence[t], name, SIZE)
                cells.append(label(cell, f"{name} {style} t={t / dance.fps:.1f}s"))
        rows.append(np.concatenate(cells, axis=1))
    return np.concatenate(rows, axis=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="synthetic_world_out", help="folder for the pictures and videos")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the songs and videos")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    song = make_song(args.seed, args.seconds)
    music = song.music()
    features = music_features(music)
    print(f"song: {song.tempo:.1f} BPM, sections {[name for *_, name, _ in song.sections]}")
    sheet = contact_sheet(features, args.seed)
    cv2.imwrite(str(out / "contact_sheet.png"), sheet[..., ::-1])
    print(f"wrote {out / 'contact_sheet.png'} ({sheet.shape[1]}x{sheet.shape[0]})")

    for s, style in enumerate(STYLES):
        dance = choreograph(features, style, seed=args.seed + s, size=SIZE)
        beats = set(np.flatnonzero(features[:, -1] > 0.5))
        path = out / f"skeleton_{style}.mp4"
        with VideoWriter(path, fps=dance.fps, size=SIZE, music=music) as video:
            for t in range(len(dance)):
                frame = draw_skeleton(dance.keypoints[t], dance.confidence[t], SIZE)
                if t in beats:  # a dot on every music beat, to see the hits land
                    cv2.circle(frame, (240, 16), 7, (255, 255, 255), -1, cv2.LINE_AA)
                video.write(label(frame, style))
        print(f"wrote {path} ({len(dance)} frames; moves: {', '.join(dance.meta['moves'])})")

    name = list(APPEARANCES)[args.seed % len(APPEARANCES)]
    dance = choreograph(
        features, STYLES[args.seed % len(STYLES)], seed=args.seed, size=SIZE, body=APPEARANCES[name].body()
    )
    path = out / f"dancer_{name}_{dance.style}.mp4"
    with VideoWriter(path, fps=dance.fps, size=SIZE, music=music) as video:
        for kp, cf in zip(dance.keypoints, dance.confidence):
            video.write(draw_dancer(kp, cf, name, SIZE))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
