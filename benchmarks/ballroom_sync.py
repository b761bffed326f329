"""Do the ballroom music offsets verify? Estimate each sequence's (offset, fps) from its
kinetic beats (train.evaluation.ballroom_sync) and judge the estimate on held-out sequences.

    python benchmarks/ballroom_sync.py --data ../shared/data/dance_with_music [--seed 0]
        [--estimates-cache DIR]   # also write every sequence's estimate to DIR/ballroom_sync.json

Protocol (docs/ballroom_sync.md): per style, half the sequences (train.data.datasets.stratified_split,
test_fraction 0.5) choose the settings (motion signal x music signal x frame-rate range) by the
BAS margin of the later half of each dance fitted on its first half; the other half is judged.
A style verifies when, on its judged sequences, the later-half BAS at the first-half estimate
is >= 0.15 above both the half-beat-shifted control and random offsets (BAS over music beats,
sigma 0.1 s). The in-sample numbers (estimate vs config, shifted, random, wrong song) are
printed beside it: a search over thousands of offsets finds a high in-sample BAS in any song,
which the wrong-song column measures.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from train.evaluation.ballroom_sync import (
    SyncSettings,
    bas_at,
    estimate,
    estimate_ballroom_sync,
    judge_sequence,
    motion_track,
    music_track,
)
from train.data.datasets import ballroom_index, stratified_split

STYLES = ("cha-cha", "rumba", "waltz")
MARGIN = 0.15


def candidate_settings() -> list[SyncSettings]:
    out = []
    for motion in ("kinetic", "speed"):
        for music in ("beats", "onset"):
            out.append(SyncSettings(motion=motion, music=music))  # rate within +-10 %
            out.append(SyncSettings(motion=motion, music=music, fps_span=0.5, fps_steps=201))  # 0.61x-1.65x
    return out


def describe(s: SyncSettings) -> str:
    return f"{s.motion}/{s.music}/fps x{np.exp(-s.fps_span):.2f}-{np.exp(s.fps_span):.2f}"


def later_margin(track, music, settings) -> float:
    """BAS of the later half at the first-half estimate minus its half-beat-shifted control."""
    cut = track.frames // 2
    e = estimate(track, music, settings, frames=(0, cut))
    part = (cut / track.frames, 1.0)
    a = bas_at(track, music, e.fps, e.offset_s, part)
    b = bas_at(track, music, e.fps, e.offset_s, part, shift=0.5 * music.beat_period)
    return a - b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="../shared/data/dance_with_music")
    ap.add_argument("--seed", type=int, default=0, help="split seed (stratified_split)")
    ap.add_argument("--wrong-songs", type=int, default=3, help="wrong songs of the same style per judged dance")
    ap.add_argument("--estimates-cache", default=None, help="write every sequence's estimate (chosen settings) here")
    args = ap.parse_args(argv)

    t0 = time.time()
    seqs = ballroom_index(args.data)
    tracks = {s.name: motion_track(s) for s in seqs}
    musics = {s.name: music_track(s.folder / "audio.mp3") for s in seqs}
    print(f"loaded {len(seqs)} sequences in {time.time() - t0:.1f} s", flush=True)
    split = stratified_split([s.name for s in seqs], [s.style for s in seqs], test_fraction=0.5, seed=args.seed)
    tune = [s.name for s in seqs if split[s.name] == "train"]
    judged = [s.name for s in seqs if split[s.name] == "test"]

    print("\nsettings chosen on the tuning half (mean later-half BAS margin over the shifted control):")
    best, best_score = None, -np.inf
    for st in candidate_settings():
        t1 = time.time()
        scores = [later_margin(tracks[n], musics[n], st) for n in tune]
        score = float(np.nanmean(scores))
        print(f"  {describe(st):34s} {score:+.3f}   ({time.time() - t1:.1f} s)", flush=True)
        if score > best_score:
            best, best_score = st, score
    print(f"chosen: {describe(best)}")

    rows = []
    for i, n in enumerate(judged):
        style = tracks[n].style
        others = [m for m in sorted(musics) if tracks[m].style == style and m != n]
        rng = np.random.default_rng(args.seed + i)
        wrong = [musics[m] for m in rng.permutation(others)[: args.wrong_songs]]
        rows.append(judge_sequence(tracks[n], musics[n], best, wrong, seed=args.seed + i))
        r = rows[-1]
        print(
            f"  {n:11s} fps {r['fps']:6.3f} (loader {tracks[n].base_fps:5.2f}) offset {r['offset_s']:7.2f} s "
            f"(config {tracks[n].config_offset_s:6.2f}) conf {r['confidence']:.2f} | BAS est {r['estimated']:.2f} "
            f"shift {r['shifted']:.2f} config {r['config']:.2f} random {r['random_mean']:.2f} "
            f"wrong song {r['wrong_song']:.2f} | later half {r['later_estimated']:.2f} shift "
            f"{r['later_shifted']:.2f} random {r['later_random_mean']:.2f}",
            flush=True,
        )

    cols = [
        "ceiling",
        "estimated",
        "shifted",
        "config",
        "random_mean",
        "random_p95",
        "wrong_song",
        "later_estimated",
        "later_shifted",
        "later_random_mean",
        "confidence",
    ]
    print("\njudged half, BAS over music beats (sigma 0.1 s), mean per style:")
    print(
        "| style | n | ceiling | estimate (in-sample) | half-beat shift | config | random mean / p95 | wrong song "
        "(in-sample) | later half at first-half estimate | its shift | its random | confidence | verifies |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    verdicts = {}
    for style in STYLES:
        rs = [r for r in rows if r["style"] == style]
        if not rs:
            continue
        m = {c: float(np.nanmean([r[c] for r in rs])) for c in cols}
        ok = (
            m["later_estimated"] >= m["later_shifted"] + MARGIN
            and m["later_estimated"] >= m["later_random_mean"] + MARGIN
        )
        verdicts[style] = ok
        print(
            f"| {style} | {len(rs)} | {m['ceiling']:.2f} | {m['estimated']:.3f} | {m['shifted']:.3f} | {m['config']:.3f} | "
            f"{m['random_mean']:.3f} / {m['random_p95']:.3f} | {m['wrong_song']:.3f} | {m['later_estimated']:.3f} | "
            f"{m['later_shifted']:.3f} | {m['later_random_mean']:.3f} | {m['confidence']:.2f} | "
            f"{'yes' if ok else 'no'} |"
        )
    print(
        f"\nverified styles: {', '.join(s for s, v in verdicts.items() if v) or 'none'}; wall {time.time() - t0:.0f} s"
    )
    if args.estimates_cache:
        est = estimate_ballroom_sync(args.data, args.estimates_cache, best)
        print(f"{len(est)} estimates in {Path(args.estimates_cache) / 'ballroom_sync.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
