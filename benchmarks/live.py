"""Live dancing at real speed: latency, frame rate held, drops, and the live dance against the
offline dance of the same song (BAS, its half-beat control, and motion).

    python benchmarks/live.py --music SONG --seconds 60 [--style hiphop] [--dancer fast]

The song is fed at its own speed through ``dance2video live``'s session (features, dance,
rendering and H.264 encoding into a throw-away mp4). Latency: from the music of a frame's
start playing to the frame leaving the encoder. The motion columns are the live dance's over
the offline dance's (1 = the same); BAS is against the beats tracked on the whole song.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MOTION = ("hip", "wrists", "ankles", "spread")


def compare(song: str, seconds: float, style: str, dancer: str | None, seed: int = 0) -> dict:
    import soundfile as sf
    from generator.music import music_features, load_music
    from generator.sampling import DanceGenerator
    from renderer.app.live import LiveSession
    from renderer.app.live_io import AudioStream, LiveMp4
    from renderer.render import Renderer
    from train.evaluation.motion_judge import dance_stats

    gen = DanceGenerator.from_pretrained()
    renderer = Renderer.from_pretrained(dancer, precision="fp32")
    with tempfile.TemporaryDirectory() as tmp:
        clip = os.path.join(tmp, "song.wav")
        y, sr = sf.read(song, dtype="float32", always_2d=True)
        sf.write(clip, y[: int(seconds * sr)], sr)
        audio = AudioStream(clip)
        session = LiveSession(gen, renderer, style, seed, renderer.size, keep_poses=True, say=lambda t: print(t))
        sink = LiveMp4(os.path.join(tmp, "live.mp4"), 30, (renderer.size,) * 2, audio.rate, audio.channels)
        try:
            session.run(audio, [sink])
        finally:
            sink.close()
        music = load_music(clip)
    feats = music_features(music)
    live = np.concatenate(session.poses)
    offline = gen.generate(feats, style=style, seed=seed).keypoints
    n = min(len(live), len(offline), len(feats))
    s_live, s_off = dance_stats(live[:n], feats[:n]), dance_stats(offline[:n], feats[:n])
    row = session.stats.summary(30, renderer.size)
    row.update(
        {f"bas_{k}": v for k, v in (("live", s_live["bas"]), ("control", s_live["ctl"]), ("offline", s_off["bas"]))}
    )
    row.update({k: s_live[k] / s_off[k] for k in MOTION})
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--music", required=True, nargs="+")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--style", default="hiphop")
    p.add_argument("--dancer", default=None)
    args = p.parse_args(argv)
    cpu = subprocess.run(["sh", "-c", "lscpu | grep 'Model name'"], capture_output=True, text=True).stdout.strip()
    print(f"{cpu}; {os.cpu_count()} CPUs; load {os.getloadavg()[0]:.1f}")
    cols = (
        "latency_median_s",
        "latency_p95_s",
        "latency_first_min_s",
        "latency_last_min_s",
        "fps_held",
        "size",
        "dropped",
        "frames",
        "bas_live",
        "bas_control",
        "bas_offline",
    ) + MOTION
    print("| song | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for song in args.music:
        row = compare(song, args.seconds, args.style, args.dancer)
        cells = [f"{row[c]:.2f}" if isinstance(row[c], float) else str(row[c]) for c in cols]
        print(f"| {Path(song).stem} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
