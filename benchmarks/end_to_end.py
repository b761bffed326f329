"""End-to-end speed and memory: wall time per stage, real-time factor and peak RSS for
songs of several lengths, fp32 vs bf16. Each case runs in a fresh process so its peak RSS
is its own.

    python benchmarks/end_to_end.py                      # 30 s, 60 s, 5 min; fp32 and bf16
    python benchmarks/end_to_end.py --lengths 60,600 --precisions fp32 [--dancer fast]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the packages, in a checkout not installed

SHARED_MUSIC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "music"


def make_song(seconds: float, path: Path) -> str:
    """A song of the given length: the real songs in shared/data played one after another
    when present, else the project's own procedural music."""
    import soundfile as sf
    from generator.contract.constants import SAMPLE_RATE

    songs = sorted(SHARED_MUSIC.glob("*.ogg")) if SHARED_MUSIC.is_dir() else []
    n = int(seconds * SAMPLE_RATE)
    if songs:
        import soxr

        parts, have = [], 0
        while have < n:
            for s in songs:
                y, sr = sf.read(str(s), dtype="float32", always_2d=True)
                y = soxr.resample(y.mean(1), sr, SAMPLE_RATE)
                parts.append(y)
                have += len(y)
                if have >= n:
                    break
        y, source = np.concatenate(parts)[:n], "shared/data/music, concatenated"
    else:
        from train.data.synthetic.music import make_song as synth

        y, source = synth(seed=0, seconds=seconds).samples[:n], "procedural"
    sf.write(str(path), y, SAMPLE_RATE)
    return source


def run_one(song: str, precision: str, out: str, dancer: str | None = None) -> dict:
    from renderer import Pipeline

    t0 = time.perf_counter()
    pipe = Pipeline.from_pretrained(dancer=dancer, precision=precision)
    load = time.perf_counter() - t0
    result = pipe(song, style="popping", seed=0)
    result.save(out)
    stats = dict(result.timings.seconds)
    stats["load models"] = load
    stats["total"] = time.perf_counter() - t0
    stats["duration"] = result.music.duration
    stats["frames"] = result.n_frames
    stats["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    stats["plan"] = pipe.renderer.tune().reason()  # what the renderer ran as (auto: measured or cached)
    return stats


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lengths", default="30,60,300", help="song lengths in seconds")
    p.add_argument("--precisions", default="auto,fp32,bf16")
    p.add_argument("--dancer", default=None, help="renderer weights or a shipped name (default, fast)")
    p.add_argument("--one", nargs=3, metavar=("SONG", "PRECISION", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(*args.one, dancer=args.dancer)))
        return
    import torch

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seconds in [float(s) for s in args.lengths.split(",")]:
            song = Path(tmp) / f"song_{int(seconds)}.wav"
            source = make_song(seconds, song)
            for precision in args.precisions.split(","):
                out = Path(tmp) / f"out_{int(seconds)}_{precision}.mp4"
                cmd = [sys.executable, __file__, "--one", str(song), precision, str(out)]
                r = subprocess.run(
                    cmd + (["--dancer", args.dancer] if args.dancer else []), capture_output=True, text=True, check=True
                )
                stats = json.loads(r.stdout.strip().splitlines()[-1])
                stats.update(seconds=seconds, precision=precision, source=source)
                rows.append(stats)
                print(f"done {seconds:g} s {precision}: {stats['total']:.1f} s", file=sys.stderr)
    from renderer.autotune import cpu_model

    print(
        f"\nmachine: {cpu_model()}, {torch.get_num_threads()} threads, CPU capability "
        f"{torch.backends.cpu.get_cpu_capability()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    head = [
        "song s",
        "prec",
        "features",
        "generation",
        "rendering",
        "encoding",
        "load",
        "total s",
        "RTF",
        "peak RSS MB",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print(
            f"| {r['seconds']:g} | {r['precision']} | {r.get('features', 0):.1f} | {r.get('generation', 0):.1f} | "
            f"{r.get('rendering', 0):.1f} | {r.get('encoding', 0):.1f} | {r['load models']:.1f} | {r['total']:.1f} | "
            f"{r['total'] / r['duration']:.2f} | {r['peak_rss_mb']:.0f} |"
        )
    for prec in dict.fromkeys(r["precision"] for r in rows):
        print(f"\n{prec}: ran as " + next(r["plan"] for r in rows if r["precision"] == prec))


if __name__ == "__main__":
    main()
