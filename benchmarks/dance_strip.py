"""A contact strip of a dance to a real song: does the whole body dance (steps, travel,
bounce) or stand planted waving its arms?

Rows: the generator in each style and, below each, a real dancer of that style (the
generator learns from real dancers; the rule choreographer is no longer its teacher). Each
row is a strip of skeletons every ``--step`` s in the same fixed frame (so travel shows as the
figure moving across tiles), with a ghost of the first pose, and the beat-by-beat path of the
mid hip and ankles drawn under it.

The real row (``train.data.real_motion``, projected from the front into the generator's own pixel
layout) is, for a ballroom dance (cha-cha, rumba, waltz), the held-out ballroom sequence of
that dance with the most motion; with ``--ballroom-own-music`` (the default) the generated row
then dances to that sequence's own stretch of its song, so both rows share the music. For
any other style it is the real clip of that style with the most motion, not a G1 robot clip
where another exists (AIST++ for hiphop and jazz, CMU for modern), danced to no music. A
style the library lacks under its own name is looked up under the name that replaced it
(``generator.style.STYLE_ALIASES``: popping -> hiphop, locking -> jazz, anime -> modern);
one found under neither gets its generated row only. Rows start at ``--start`` s, or at the
clip's start where it is too short for that.

    python benchmarks/dance_strip.py [--song ../shared/data/music/supertux_chipdisko.ogg]
        [--start 20] [--tiles 10] [--step 0.4] [--seeds 0] [--styles hiphop,waltz]
        [--data ../shared/data] [--weights FILE] [--no-ballroom-own-music]
        [--out docs/img/dance_strip_real.png]

``--seeds 0,2`` draws a row for each seed (even seeds: the same side leads), to see whether
two seeds dance two dances.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the packages, in a checkout not installed

from generator import DanceGenerator, load_music, music_features  # noqa: E402
from generator.contract.errors import InputError  # noqa: E402
from generator.contract.files import atomic_path  # noqa: E402
from generator.contract.skeleton import J  # noqa: E402
from generator.style import STYLE_ALIASES  # noqa: E402
from renderer.labelmap import draw_skeleton  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SIZE = 160
FRAME = (256, 256)  # the pixel frame poses are made in; tiles draw it at SIZE
FPS = 30.0
BALLROOM = ("cha-cha", "rumba", "waltz")


def strip(kp: np.ndarray, fps: float, start: float, tiles: int, step: float, label: str) -> np.ndarray:
    cf = np.ones(kp.shape[1], np.float32)
    scale = SIZE / FRAME[1]
    first = min(int(start * fps), len(kp) - 1)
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
            pts = (kp[first : t + 1, j] * scale).astype(np.int32)
            if len(pts) > 1:
                cv2.polylines(tile, [pts.reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
        cv2.putText(tile, f"{t / fps:.1f}s", (4, SIZE - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(tile, (0, 0), (SIZE - 1, SIZE - 1), (180, 180, 180), 1)
        cells.append(tile)
    row = np.concatenate(cells, axis=1)
    band = np.full((18, row.shape[1], 3), 255, np.uint8)
    cv2.putText(band, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, row], axis=0)


def row_start(n_frames: int, start: float, tiles: int, step: float, fps: float = FPS) -> float:
    """``start``, or 0 where a clip of ``n_frames`` is too short to show every tile from it."""
    need = int(start * fps) + int(round((tiles - 1) * step * fps))
    return start if need < n_frames else 0.0


def motion_amount(motion) -> float:
    """Mean joint speed of a real clip in body heights a second (scale-free, any source)."""
    from train.data.real_motion import body_height

    j = motion.joints
    return float(np.linalg.norm(np.diff(j, axis=0), axis=-1).mean() * motion.fps / max(body_height(j), 1e-9))


def load_real(data: Path, log=print) -> list:
    """The held-out ballroom sequences and every other (non-ballroom) real clip, at FPS; [] where
    ``data`` holds none."""
    from train.data.real_motion import HELD_OUT_BALLROOM, SOURCES, load_ballroom_motion, real_motion_library, resample

    clips = []
    if (data / "dance_with_music").is_dir():
        clips += [resample(m, FPS) for m in load_ballroom_motion(data / "dance_with_music", list(HELD_OUT_BALLROOM))]
    others = tuple(s for s in SOURCES if s != "ballroom")
    try:
        clips += real_motion_library(data, sources=others)
    except InputError as err:
        if not clips:
            log(f"no real rows: {err}")
    return clips


def pick_real(clips: list, style: str):
    """The real clip for a generator style: of that style (or the style its name was replaced
    by), the one with the most motion, a G1 robot clip only where nothing else has the style."""
    for name in (style, STYLE_ALIASES.get(style)):
        mine = [m for m in clips if name and m.style == name]
        human = [m for m in mine if m.source != "g1"]
        if human or mine:
            return max(human or mine, key=motion_amount)
    return None


def real_poses(motion, layout: dict, start: float, tiles: int, step: float) -> tuple[np.ndarray, float]:
    """(keypoints (T, 21, 2) in FRAME pixels, the start shown): projected from the front with the
    generator's layout (body height; the clip's median mid hip at the layout's centre), then
    moved sideways so the mid hip's median x over the shown tiles is the centre's, so a dancer
    that travels over a long clip (the ballroom) is in frame where it is shown, as the generated
    dancer is. Heights stay as projected: the floor where the layout puts it, jumps as rises."""
    from train.data.real_motion import project

    poses = project(motion, 0.0, FPS, FRAME, centre=tuple(layout["centre"]), height=float(layout["height"]))
    kp = poses.keypoints.copy()
    shown = row_start(len(kp), start, tiles, step)
    a = int(shown * FPS)
    b = min(len(kp), a + int(round((tiles - 1) * step * FPS)) + 1)
    centre = np.asarray(layout["centre"], np.float32) * np.asarray(FRAME, np.float32)
    kp[..., 0] += centre[0] - np.median(kp[a:b, J["mid_hip"], 0])
    return kp, shown


def own_music(motion, n_frames: int):
    """Music features of the stretch of a ballroom sequence's own song that it covers."""
    from train.data.real_motion import music_segment

    return music_segment(load_music(motion.music), motion.music_offset_s, n_frames / FPS)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--song", default=str(REPO.parent / "shared" / "data" / "music" / "supertux_chipdisko.ogg"))
    p.add_argument(
        "--data",
        default=str(REPO.parent / "shared" / "data"),
        help="the real motion (dance_with_music/, real_motion/); default ../shared/data",
    )
    p.add_argument("--weights", default=None, help="generator file (default: the shipped one)")
    p.add_argument("--styles", default=None, help="comma-separated generator styles (default: all it knows)")
    p.add_argument(
        "--ballroom-own-music",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a ballroom style's generated row dances to its real sequence's own music (default on)",
    )
    p.add_argument("--start", type=float, default=20.0)
    p.add_argument("--tiles", type=int, default=10)
    p.add_argument("--step", type=float, default=0.4)
    p.add_argument("--seeds", default="0", help="comma-separated generator seeds, a row each (default 0)")
    p.add_argument("--out", default=str(REPO / "docs" / "img" / "dance_strip_real.png"))
    args = p.parse_args(argv)
    gen = DanceGenerator.from_pretrained(args.weights)
    styles = [s.strip() for s in args.styles.split(",") if s.strip()] if args.styles else gen.styles
    unknown = [s for s in styles if s not in gen.styles]
    if unknown:
        raise SystemExit(f"unknown style(s) {', '.join(unknown)}; the generator knows {', '.join(gen.styles)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    clips = load_real(Path(args.data))
    song = Path(args.song)
    song_feats = None
    rows = []
    for style in styles:
        real = pick_real(clips, style)
        ballroom = real is not None and real.source == "ballroom"
        real_kp, real_start = (
            real_poses(real, gen.layout, args.start, args.tiles, args.step) if real is not None else (None, 0.0)
        )
        feats, music_name = None, song.stem
        if ballroom and args.ballroom_own_music and real.music is not None:
            feats = own_music(real, len(real_kp))
            music_name = f"{real.name.split('/')[-1]}'s own music"
        if feats is None:
            if not song.is_file():
                print(f"skipped {style}: no song at {song}")
                continue
            if song_feats is None:
                song_feats = music_features(load_music(song))
            feats, music_name = song_feats, song.stem
        for seed in seeds:
            kp = gen.generate(feats, style=style, seed=seed, size=FRAME).keypoints
            start = row_start(len(kp), args.start, args.tiles, args.step)
            label = f"generated, {style} ({music_name})" + (f", seed {seed}" if len(seeds) > 1 else "")
            rows.append(strip(kp, FPS, start, args.tiles, args.step, label))
        if real is not None:
            if ballroom:
                heard = f"{real.music.name} from {real.music_offset_s:.1f} s" if real.music else "real, no music"
            else:
                heard = "real, no music"
            label = f"real {real.style}: {real.name} ({heard})"
            rows.append(strip(real_kp, FPS, real_start, args.tiles, args.step, label))
    if not rows:
        print("skipped: nothing to draw")
        return
    image = np.concatenate(rows, axis=0)
    with atomic_path(args.out, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise SystemExit(f"{args.out}: could not write the PNG")
    print(f"{args.out}: {image.shape[1]}x{image.shape[0]}")


if __name__ == "__main__":
    main()
