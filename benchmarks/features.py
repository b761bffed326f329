"""Speed and memory of `dance2video features` (decode + (T, 36) features + beats).

    python benchmarks/features.py                 # 60 s and 10 min synthetic songs + real songs
    python benchmarks/features.py --hour          # also a 1 h song (slow: ~1 min of CPU)
    python benchmarks/features.py --compare-librosa   # also the librosa implementation, and the
                                                      # largest difference between the two

Cold = a fresh `python -m renderer.app.cli features` process (interpreter start and imports
included); its CPU time and peak RSS come from os.wait4. Warm = load_music +
music_features again in this process. RTF = song seconds per wall second. The machine
is shared, so CPU seconds are the steadier number; wall is what a user waits.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from generator import music  # noqa: E402
from generator.contract.constants import SAMPLE_RATE  # noqa: E402

REAL_SONGS = Path(__file__).resolve().parents[2] / "shared" / "data" / "music"


def synth_song(seconds: float, bpm: float = 124.0, seed: int = 0, sr: int = SAMPLE_RATE):
    """Drums (kick on beats, snare on 2 and 4, eighth hi-hats), a bass line and chords.
    Returns (samples float32, beat times)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * sr)
    y = np.zeros(n + sr, np.float32)
    beat = 60.0 / bpm
    t = np.arange(int(0.2 * sr)) / sr
    kick = np.sin(2 * np.pi * (50 * t + 350 * 0.03 * (1 - np.exp(-t / 0.03)))) * np.exp(-t / 0.08)
    snare = rng.normal(0, 1, len(t)) * np.exp(-t / 0.05) * 0.5
    hat = np.diff(rng.normal(0, 1, int(0.04 * sr) + 1)) * np.exp(-np.arange(int(0.04 * sr)) / (0.008 * sr)) * 0.15
    beats = np.arange(0.0, seconds - 0.2, beat)
    for k, b in enumerate(beats):
        i = int(b * sr)
        y[i : i + len(kick)] += kick
        if k % 2 == 1:
            y[i : i + len(snare)] += snare
        for h in (i, i + int(beat * sr / 2)):
            y[h : h + len(hat)] += hat
    roots = [55.0, 43.65, 65.41, 49.0]  # A1 F1 C2 G1, one per bar
    bar = int(4 * beat * sr)
    tt = np.arange(bar) / sr
    env = np.minimum(1, tt / 0.01) * np.exp(-tt / (2 * beat))
    for j, start in enumerate(range(0, n, bar)):
        f = roots[j % 4]
        seg = 0.3 * np.sin(2 * np.pi * f * tt) + 0.08 * sum(np.sin(2 * np.pi * f * 4 * r * tt) for r in (1, 1.26, 1.5))
        y[start : start + bar] += (seg * env)[: len(y) - start]
    return (0.3 * y[:n]).astype(np.float32), beats


def write_wav(path: Path, y: np.ndarray) -> None:
    import soundfile as sf

    sf.write(str(path), y, SAMPLE_RATE, subtype="PCM_16")


# The child reports its own high-water mark: ru_maxrss would include the forked copy of
# this (large) benchmark process, since it survives execve.
_COLD = (
    "import sys\nfrom renderer.app.cli import main\ncode = main(sys.argv[1:])\n"
    "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')]\n"
    "print('VMHWM', hwm[0].split()[1] if hwm else 0, file=sys.stderr)\nsys.exit(code)"
)


def cold_run(audio: Path, out: Path) -> dict:
    """A fresh CLI process: wall, CPU (os.wait4) and peak RSS (VmHWM) of that process alone."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", _COLD, "features", str(audio), "-o", str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    stdout = proc.stdout.read().decode()
    stderr = proc.stderr.read().decode()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"features failed on {audio}: {stderr.strip()}")
    hwm = [line.split()[1] for line in stderr.splitlines() if line.startswith("VMHWM")]
    return {
        "wall": wall,
        "cpu": usage.ru_utime + usage.ru_stime,
        "rss_mb": int(hwm[0]) / 1024 if hwm else float("nan"),
        "stdout": stdout.strip(),
    }


def warm_run(audio: Path, repeats: int = 2, impl=None) -> dict:
    """In this process, after a first run: best wall/CPU of ``repeats``, tracemalloc peak."""
    impl = impl or music.music_features
    impl(music.load_music(audio))
    best = None
    for _ in range(repeats):
        tracemalloc.start()
        t0, c0 = time.perf_counter(), time.process_time()
        m = music.load_music(audio)
        feats = impl(m)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        del m
        if best is None or wall < best["wall"]:
            best = {"wall": wall, "cpu": cpu, "traced_mb": peak, "features": feats}
    return best


def beat_accuracy(beat_times: np.ndarray, truth: np.ndarray, tol: float = 0.07) -> float:
    """F-measure of detected beats against the true ones (within ``tol`` seconds)."""
    if len(beat_times) == 0 or len(truth) == 0:
        return 0.0
    hits = sum(np.min(np.abs(truth - b)) <= tol for b in beat_times)
    p, r = hits / len(beat_times), hits / len(truth)
    return 0.0 if hits == 0 else 2 * p * r / (p + r)


def librosa_features(m: music.Music) -> np.ndarray:
    """The previous implementation (librosa 0.11 calls, same chunking), for --compare-librosa."""
    os.environ.setdefault("NUMBA_CACHE_DIR", str(Path.home() / ".cache" / "dance2video" / "numba"))
    import warnings
    import librosa
    import soxr
    from generator.contract.constants import HOP_LENGTH as hop, N_FEATURES, FPS

    T = m.n_frames()
    feats = np.zeros((T, N_FEATURES), np.float32)
    for start, stop, a, b, seg in music._segments(m, FPS):
        n = b - a
        fit = lambda x: np.pad(x[..., :n], [(0, 0)] * (x.ndim - 1) + [(0, max(0, n - x.shape[-1]))], mode="edge")  # noqa: E731
        mel = librosa.feature.melspectrogram(y=seg, sr=SAMPLE_RATE, n_fft=2048, hop_length=hop, n_mels=128)
        log_mel = librosa.power_to_db(mel, ref=1.0, amin=1e-10, top_db=None)
        out = np.zeros((n, N_FEATURES), np.float32)
        out[:, 0:20] = fit(librosa.feature.mfcc(S=log_mel, sr=SAMPLE_RATE, n_mfcc=20)).T
        y_cqt = soxr.resample(m.samples[a * hop : b * hop + hop], SAMPLE_RATE, FPS * music.CQT_HOP)
        y_cqt = y_cqt.astype(np.float32)[music.CQT_HOP // 2 :]
        cqt = np.abs(
            librosa.cqt(
                y=y_cqt,
                sr=FPS * music.CQT_HOP,
                hop_length=music.CQT_HOP,
                fmin=librosa.note_to_hz("C1"),
                n_bins=84,
                bins_per_octave=12,
            )
        )
        out[:, 20:32] = fit(
            librosa.feature.chroma_cqt(
                C=cqt, sr=FPS * music.CQT_HOP, hop_length=music.CQT_HOP, bins_per_octave=12, n_chroma=12
            )
        ).T
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f0 = librosa.yin(
                seg, fmin=music.PITCH_FMIN, fmax=music.PITCH_FMAX, sr=SAMPLE_RATE, frame_length=2048, hop_length=hop
            )
        out[:, 32] = fit(librosa.hz_to_midi(np.clip(f0, music.PITCH_FMIN, music.PITCH_FMAX))) / 127.0
        out[:, 33] = fit(librosa.feature.rms(y=seg, frame_length=2048, hop_length=hop)[0])
        out[:, 34] = fit(librosa.onset.onset_strength(S=log_mel, sr=SAMPLE_RATE, hop_length=hop))
        feats[start:stop] = out[start - a : stop - a]
    _, frames = librosa.beat.beat_track(onset_envelope=feats[:, 34], sr=SAMPLE_RATE, hop_length=hop)
    feats[np.asarray(frames, int), 35] = 1.0
    return feats


def row(name, seconds, cold, warm):
    return (
        f"{name:<24} {seconds:>7.0f} {cold['wall']:>7.2f} {cold['cpu']:>7.2f} {cold['rss_mb']:>7.0f} "
        f"{warm['wall']:>7.2f} {warm['cpu']:>7.2f} {seconds / warm['wall']:>7.0f} {seconds / warm['cpu']:>7.0f} "
        f"{warm['traced_mb']:>7.0f}"
    )


HEADER = (
    f"{'input':<24} {'song s':>7} {'cold s':>7} {'cold cpu':>7} {'RSS MB':>7} {'warm s':>7} "
    f"{'warm cpu':>7} {'RTF':>7} {'RTF cpu':>7} {'heap MB':>7}"
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hour", action="store_true", help="also a 1 h song (cold process only)")
    ap.add_argument("--compare-librosa", action="store_true", help="also time and diff the librosa version")
    ap.add_argument("--songs", type=Path, default=REAL_SONGS, help="folder of real songs (skipped if absent)")
    args = ap.parse_args(argv)
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        out = tmp / "f.npz"
        print(HEADER)
        truths = {}
        for name, seconds in (("synthetic 60 s", 60), ("synthetic 10 min", 600)):
            y, truth = synth_song(seconds, seed=seconds)
            path = tmp / f"{seconds}.wav"
            write_wav(path, y)
            truths[name] = (path, truth)
            cold = cold_run(path, out)
            warm = warm_run(path)
            print(row(name, seconds, cold, warm), flush=True)
        if args.hour:
            y, _ = synth_song(3600, seed=1)
            path = tmp / "hour.wav"
            write_wav(path, y)
            del y
            cold = cold_run(path, out)
            print(
                f"{'synthetic 1 h (cold only)':<24} {3600:>7} {cold['wall']:>7.2f} {cold['cpu']:>7.2f} "
                f"{cold['rss_mb']:>7.0f}   -> RTF {3600 / cold['wall']:.0f} wall, {3600 / cold['cpu']:.0f} CPU",
                flush=True,
            )
        print("\nbeats on the synthetic songs (true tempo 124 BPM):")
        for name, (path, truth) in truths.items():
            tempo, beats = music.tempo_and_beats(music.load_music(path))
            print(
                f"  {name:<18} tempo {tempo:6.1f} BPM, {len(beats)} beats for {len(truth)} true, "
                f"F-measure (70 ms) {beat_accuracy(beats, truth):.3f}"
            )
        songs = sorted(args.songs.glob("*.ogg")) if args.songs.is_dir() else []
        if songs:
            print(f"\nreal songs ({args.songs}):")
            print(f"  {'song':<32} {'s':>6} {'tempo':>7} {'beats':>6} {'cold s':>7} {'cold cpu':>8} {'warm s':>7}")
            for song in songs:
                cold = cold_run(song, out)
                warm = warm_run(song, repeats=1)
                tempo, beats = music.track_beats(warm["features"][:, 34])
                secs = len(warm["features"]) / 30
                print(
                    f"  {song.name:<32} {secs:>6.1f} {tempo:>7.1f} {len(beats):>6} {cold['wall']:>7.2f} "
                    f"{cold['cpu']:>8.2f} {warm['wall']:>7.2f}",
                    flush=True,
                )
        if args.compare_librosa:
            print("\nlibrosa implementation (previous code), warm, and largest |difference| per feature group:")
            for name, (path, _) in truths.items():
                ours = warm_run(path, repeats=1)
                ref = warm_run(path, repeats=1, impl=librosa_features)
                seconds = len(ours["features"]) / 30
                d = np.abs(ours["features"] - ref["features"])
                print(
                    f"  {name:<18} librosa warm {ref['wall']:.2f} s wall {ref['cpu']:.2f} s CPU, "
                    f"ours {ours['wall']:.2f} s wall {ours['cpu']:.2f} s CPU; max diff MFCC "
                    f"{d[:, :20].max():.1e}, chroma {d[:, 20:32].max():.1e}, pitch {d[:, 32].max():.1e}, "
                    f"RMS {d[:, 33].max():.1e}, onset {d[:, 34].max():.1e}, beat flags differing "
                    f"{int(d[:, 35].sum())}"
                )
    print(f"\nthis process peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
