"""Generator speed, memory and seams: prints a table.

  python benchmarks/generator_speed.py [--weights W.safetensors] [--features F.npz | --data SYNTH_DIR]
                                 [--minutes 10] [--threads 2]

Times ``DanceGenerator.generate`` on 60 s of music features (real time factor = music
seconds / generation seconds), measures peak memory of 1-minute and N-minute generations in
fresh subprocesses (flat means the same), and the joint jumps at clip hand-overs of the long
one. Features: a .npz, else the first song of a synthetic set, else the shipped demo song,
tiled to length.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def source_features(args) -> np.ndarray:
    from generator.music import load_features, load_music, music_features

    if args.features:
        return load_features(args.features)
    index = Path(args.data) / "index.json"
    if index.is_file():
        item = json.loads(index.read_text())["items"][0]
        return load_features(Path(args.data) / item["features"])
    demo = sorted((ROOT / "renderer" / "assets").glob("*.ogg")) + sorted((ROOT / "renderer" / "assets").glob("*.wav"))
    if demo:
        return music_features(load_music(demo[0]))
    rng = np.random.default_rng(0)
    return rng.normal(0, 1, (30 * 30, 36)).astype(np.float32)


def tiled(feats: np.ndarray, frames: int) -> np.ndarray:
    reps = int(np.ceil(frames / len(feats)))
    return np.concatenate([feats] * reps)[:frames]


def frame_motion(kp: np.ndarray) -> np.ndarray:
    """Largest joint displacement from each frame to the next."""
    return np.linalg.norm(np.diff(kp, axis=0), axis=-1).max(-1)


def child(args) -> None:
    """Generate once and print JSON: peak RSS and seam statistics (run in a fresh process)."""
    import resource
    import torch

    torch.set_num_threads(args.threads)
    from generator.sampling import DanceGenerator

    gen = DanceGenerator.from_pretrained(args.weights)
    feats = tiled(source_features(args), int(args.child_seconds * 30))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    seq = gen.generate(feats, style="popping", seed=0)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kp, seams = seq.keypoints, np.asarray(seq.meta["seams"], int)
    motion = frame_motion(kp)
    handover = np.concatenate([motion[seams - 1], motion[seams]]) if len(seams) else np.zeros(1)
    fade = np.zeros(len(motion), bool)
    for s in seams:
        fade[s - 1 : s + gen.overlap] = True
    print(
        json.dumps(
            {
                "seconds": seconds,
                "rss_before_mb": before / 1024,
                "rss_peak_mb": peak / 1024,
                "frames": len(kp),
                "seams": len(seams),
                "median_motion": float(np.median(motion)),
                "handover_max": float(handover.max()),
                "fade_max": float(motion[fade].max()) if fade.any() else 0.0,
                "p99_motion_elsewhere": float(np.percentile(motion[~fade], 99)),
            }
        )
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--weights", default=None, help="generator file (default: the shipped one)")
    p.add_argument("--features", default=None, help="music features .npz to use")
    p.add_argument("--data", default="/work/data/synth", help="synthetic set to take a song from")
    p.add_argument("--minutes", type=float, default=10.0, help="length of the long generation")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--child-seconds", type=float, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child_seconds is not None:
        return child(args)
    import torch

    torch.set_num_threads(args.threads)
    from generator.sampling import DanceGenerator

    gen = DanceGenerator.from_pretrained(args.weights)
    feats = tiled(source_features(args), 60 * 30)
    gen.generate(feats[:300], style="popping")  # warm-up
    times = []
    for r in range(args.repeats):
        t0 = time.perf_counter()
        gen.generate(feats, style="popping", seed=r)
        times.append(time.perf_counter() - t0)
    best = min(times)
    rows = [("generate 60 s (features given)", f"{best * 1000:.0f} ms", f"{60 / best:.0f}x real time")]
    runs = {}
    for seconds in (60.0, args.minutes * 60):
        cmd = (
            [
                sys.executable,
                __file__,
                "--child-seconds",
                str(seconds),
                "--threads",
                str(args.threads),
                "--data",
                args.data,
            ]
            + (["--weights", args.weights] if args.weights else [])
            + (["--features", args.features] if args.features else [])
        )
        out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        runs[seconds] = json.loads(out)
    short, long = runs[60.0], runs[args.minutes * 60]
    rows.append(
        (
            "peak RSS, 1 min song",
            f"{short['rss_peak_mb']:.0f} MB",
            f"+{short['rss_peak_mb'] - short['rss_before_mb']:.0f} MB during generate",
        )
    )
    rows.append(
        (
            f"peak RSS, {args.minutes:g} min song",
            f"{long['rss_peak_mb']:.0f} MB",
            f"+{long['rss_peak_mb'] - long['rss_before_mb']:.0f} MB during generate",
        )
    )
    rows.append(
        (
            f"generate {args.minutes:g} min",
            f"{long['seconds']:.1f} s",
            f"{args.minutes * 60 / long['seconds']:.0f}x real time, {long['seams']} seams",
        )
    )
    med = long["median_motion"]
    rows.append(
        (
            "seam: largest hand-over jump",
            f"{long['handover_max']:.2f} px",
            f"{long['handover_max'] / med:.2f}x median frame motion ({med:.2f} px)",
        )
    )
    rows.append(
        (
            "seam: largest jump inside fades",
            f"{long['fade_max']:.2f} px",
            f"p99 of motion elsewhere {long['p99_motion_elsewhere']:.2f} px",
        )
    )
    width = max(len(r[0]) for r in rows)
    print(f"generator: {gen.source} (window {gen.cfg.window} frames, {args.threads} threads)")
    for name, value, note in rows:
        print(f"{name:<{width}}  {value:>10}  {note}")


if __name__ == "__main__":
    main()
