"""Peak memory of the whole job (song -> features -> dance -> frames -> mp4) against song length,
on the shipped models: each song in a fresh process, its peak RSS read by the kernel.

    python benchmarks/memory.py                         # 1 and 10 min songs (~12 min on 2 cores)
    python benchmarks/memory.py --lengths 60 600 --render-seconds 20   # whole songs analysed and
                                                        # danced, only the first 20 s rendered

The song is the shipped demo song looped to length (real music, so features and beats are
realistic). Frames are rendered and encoded one at a time, so memory should stay flat: what
grows with the song is the song itself (kept for muxing), its features and the poses.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def looped_song(seconds: float, path: Path) -> Path:
    import numpy as np
    import soundfile as sf
    from renderer.app.pipeline import demo_song
    from importlib import resources

    with resources.as_file(demo_song()) as song:
        y, rate = sf.read(str(song), dtype="float32", always_2d=True)
    n = int(seconds * rate)
    sf.write(path, np.resize(y, (n, y.shape[1])) if len(y) < n else y[:n], rate)
    return path


def child(song: str, out: str, render_seconds: float | None, dancer: str | None) -> None:
    from renderer import Pipeline

    t0 = time.perf_counter()
    pipe = Pipeline.from_pretrained(dancer=dancer)
    load = time.perf_counter() - t0
    music, poses = pipe.generate(song, style="popping", seed=0)
    if render_seconds:
        poses = poses.slice(0, min(len(poses), int(render_seconds * poses.fps)))
    result = pipe.result(music, poses)
    result.save(out)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        json.dumps(
            {
                "peak_rss_mb": peak,
                "frames": len(poses),
                "music_s": music.duration,
                "load_s": load,
                "wall_s": time.perf_counter() - t0,
                "stages": result.timings.seconds,
            }
        )
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lengths", type=float, nargs="+", default=[60, 600], help="song lengths in seconds")
    p.add_argument(
        "--render-seconds",
        type=float,
        default=None,
        help="render only this much of each song (features and dance still cover all of it)",
    )
    p.add_argument("--dancer", default=None, help="renderer weights or 'fast' (default: the shipped default)")
    p.add_argument("--child", nargs=2, metavar=("SONG", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        child(*args.child, args.render_seconds, args.dancer)
        return 0
    from renderer.autotune import cpu_model

    print(
        f"CPU {cpu_model()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; dancer {args.dancer or 'default'}"
        + (f"; first {args.render_seconds:g} s rendered" if args.render_seconds else "; whole songs rendered")
    )
    print(
        "\n| song | frames rendered | wall | rendering | encoding | peak RSS | vs the first |\n|---|---|---|---|---|---|---|"
    )
    first = None
    with tempfile.TemporaryDirectory() as tmp:
        for seconds in args.lengths:
            song = looped_song(seconds, Path(tmp) / f"song{seconds:g}.wav")
            cmd = [sys.executable, __file__, "--child", str(song), str(Path(tmp) / "out.mp4")]
            if args.render_seconds:
                cmd += ["--render-seconds", str(args.render_seconds)]
            if args.dancer:
                cmd += ["--dancer", args.dancer]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode:
                print(r.stderr, file=sys.stderr)
                return 1
            res = json.loads(r.stdout.strip().splitlines()[-1])
            first = first or res["peak_rss_mb"]
            st = res["stages"]
            print(
                f"| {seconds / 60:g} min | {res['frames']} | {res['wall_s']:.1f} s | {st.get('rendering', 0):.1f} s | "
                f"{st.get('encoding', 0):.1f} s | {res['peak_rss_mb']:.0f} MB | "
                f"{res['peak_rss_mb'] - first:+.0f} MB |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
