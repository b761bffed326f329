"""Music features: the (T, 36) per-video-frame features of decoded music (``generator.audio``).

Frame t covers [t/fps, (t+1)/fps). Every analysis (librosa's algorithms, reimplemented in
``generator.spectral`` and ``generator.beats`` so that nothing compiles at run time) runs
with hop = one video frame and is centred on the middle of its frame. Long songs are
analysed in chunks so memory stays flat; only the onset envelope (one float a frame) is
global, for beat tracking. Decoding's names (``load_music``, ``Music``, ...) are imported
here too, where callers have always found them.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from generator import spectral
from generator.audio import (
    SILENCE_RMS,  # noqa: F401
    TARGET_RMS,  # noqa: F401
    AudioSource,  # noqa: F401
    Music,
    load_music,  # noqa: F401
    music_from_array,  # noqa: F401
    open_audio,  # noqa: F401
)
from generator.contract.constants import BEAT, CHROMA, FPS, HOP_LENGTH, MFCC, N_FEATURES, ONSET, PITCH, RMS, SAMPLE_RATE
from generator.contract.errors import InputError

CHUNK_SECONDS = 60.0  # analysis chunk; context on each side keeps chunk seams exact
CONTEXT_SECONDS = 3.0
# The contract's hop 735 = 3*5*7^2 has no factor 2, so a CQT cannot halve the rate octave
# by octave (librosa took 4.5 s a minute of music). Chroma therefore runs at fps*768 Hz
# with a hop of 768 = 3*2^8: the same frame grid, ten times faster.
CQT_HOP = 768
CQT_FMIN = 32.703195662574764  # C1
PITCH_FMIN, PITCH_FMAX = 65.0, 2093.0  # C2..C7
N_FFT = 2048
N_MELS = 128


def _chunk_features(y: np.ndarray, y_cqt: np.ndarray, n: int) -> np.ndarray:
    """Frame-local features of ``n`` frames; frame k of ``y`` is centred at sample k*hop
    (and at sample k*CQT_HOP of ``y_cqt``). Column 35 (beat) is left 0."""
    sr, hop = SAMPLE_RATE, HOP_LENGTH
    out = np.zeros((n, N_FEATURES), np.float32)

    def fit(a):  # an analysis gives 1 + len//hop frames; keep exactly n
        a = a[..., :n]
        if a.shape[-1] < n:
            a = np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, n - a.shape[-1])], mode="edge")
        return a

    mel = _mel_basis() @ spectral.power_spectrogram(y, N_FFT, hop)
    log_mel = spectral.power_to_db(mel)
    out[:, MFCC] = fit(_dct_basis() @ log_mel).T
    cqt = spectral.cqt_magnitude(y_cqt, FPS * CQT_HOP, CQT_HOP, fmin=CQT_FMIN, n_bins=84, bins_per_octave=12)
    out[:, CHROMA] = fit(spectral.chroma_from_cqt(cqt)).T
    f0 = spectral.yin(y, fmin=PITCH_FMIN, fmax=PITCH_FMAX, sr=sr, frame_length=N_FFT, hop=hop)
    out[:, PITCH] = fit(hz_to_midi(np.clip(f0, PITCH_FMIN, PITCH_FMAX))) / 127.0
    out[:, RMS] = fit(spectral.rms(y, frame_length=N_FFT, hop=hop))
    out[:, ONSET] = fit(spectral.onset_strength(log_mel, n_fft=N_FFT, hop=hop))
    return out


def hz_to_midi(f):
    return 12.0 * np.log2(np.asarray(f, np.float64) / 440.0) + 69.0


@functools.lru_cache(maxsize=1)
def _mel_basis() -> np.ndarray:
    return spectral.mel_filterbank(SAMPLE_RATE, N_FFT, n_mels=N_MELS)


@functools.lru_cache(maxsize=1)
def _dct_basis() -> np.ndarray:
    return spectral.dct_matrix(20, N_MELS)


def _segments(music: Music, fps: float):
    """Yield (start, stop, a, seg) per analysis chunk: output frames [start, stop) are rows
    [start - a, stop - a) of the analysis of ``seg``, whose frame k is centred on
    (a + k + 0.5)/fps s. CONTEXT_SECONDS of audio either side keep the seams exact."""
    if abs(fps - FPS) > 1e-6:
        raise ValueError(f"features are defined at {FPS} fps (hop {HOP_LENGTH} at {SAMPLE_RATE} Hz), got {fps}")
    y, hop = music.samples, HOP_LENGTH
    T = music.n_frames(fps)
    chunk, ctx = int(CHUNK_SECONDS * fps), int(CONTEXT_SECONDS * fps)
    for start in range(0, T, chunk):
        stop = min(T, start + chunk)
        a, b = max(0, start - ctx), min(T, stop + ctx)
        seg = y[a * hop + hop // 2 : b * hop + hop // 2]  # half a hop in: frames centred mid-frame
        if len(seg) < hop:
            seg = np.pad(seg, (0, hop - len(seg)))
        yield start, stop, a, b, seg


def music_features(music: Music, fps: float = FPS) -> np.ndarray:
    """(T, 36) float32 features, T = ``music.n_frames(fps)``. Columns: 0-19 MFCC, 20-31 chroma
    CQT, 32 pitch (MIDI/127, YIN), 33 RMS, 34 onset strength, 35 beat flag (1 where a
    tracked beat falls in the frame's interval)."""
    import soxr

    y, hop = music.samples, HOP_LENGTH
    T = music.n_frames(fps)
    feats = np.zeros((T, N_FEATURES), np.float32)
    for start, stop, a, b, seg in _segments(music, fps):
        # a*hop samples at SAMPLE_RATE are exactly a*CQT_HOP at fps*CQT_HOP: the same grid.
        seg_cqt = soxr.resample(y[a * hop : b * hop + hop], SAMPLE_RATE, FPS * CQT_HOP).astype(np.float32)
        part = _chunk_features(seg, seg_cqt[CQT_HOP // 2 :], b - a)
        feats[start:stop] = part[start - a : stop - a]
    feats[:, BEAT] = beat_flags(feats[:, ONSET], T, fps)
    return feats


def onset_envelope(music: Music, fps: float = FPS) -> np.ndarray:
    """Column 34 of ``music_features`` alone (T,), for tempo and beats at a fifth of the cost."""
    T = music.n_frames(fps)
    out = np.zeros(T, np.float32)
    for start, stop, a, b, seg in _segments(music, fps):
        log_mel = spectral.power_to_db(_mel_basis() @ spectral.power_spectrogram(seg, N_FFT, HOP_LENGTH))
        env = spectral.onset_strength(log_mel, n_fft=N_FFT, hop=HOP_LENGTH)[: b - a]
        env = np.pad(env, (0, b - a - len(env)), mode="edge")
        out[start:stop] = env[start - a : stop - a]
    return out


def track_beats(onset_envelope: np.ndarray, fps: float = FPS) -> tuple[float, np.ndarray]:
    """(tempo in BPM, beat times in seconds) from a per-frame onset envelope.

    The tracker's tempo is a whole number of frames per beat (120 or 128.6 BPM at 30 fps,
    nothing between); the tempo returned is refined from the tracked beats themselves."""
    from generator.beats import beat_track, tempo_from_beats

    tempo, frames = beat_track(np.asarray(onset_envelope, np.float32), frame_rate=fps)
    # Envelope frame k is centred on the middle of video frame k.
    times = (np.asarray(frames, np.float64) + 0.5) / fps
    return tempo_from_beats(times, tempo), times


def beat_flags(onset_envelope: np.ndarray, n_frames: int, fps: float = FPS) -> np.ndarray:
    _, times = track_beats(onset_envelope, fps)
    flags = np.zeros(n_frames, np.float32)
    idx = np.floor(times * fps).astype(int)
    flags[idx[(idx >= 0) & (idx < n_frames)]] = 1.0
    return flags


def beats_from_features(features: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Beat times (s) encoded in the beat-flag column: the middle of each flagged frame."""
    return (np.flatnonzero(np.asarray(features)[:, BEAT] > 0.5) + 0.5) / fps


def tempo_and_beats(music: Music, fps: float = FPS) -> tuple[float, np.ndarray]:
    """Tempo (BPM) and beat times (s) of a song (the beats the features flag)."""
    return track_beats(onset_envelope(music, fps), fps)


@dataclass
class FeatureStats:
    """Per-feature standardisation (mean, std over training frames), saved with a model.
    The beat flag is left as 0/1."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, features: list[np.ndarray]) -> "FeatureStats":
        allf = np.concatenate([np.asarray(f, np.float64) for f in features], axis=0)
        mean, std = allf.mean(0), allf.std(0)
        mean[BEAT], std[BEAT] = 0.0, 1.0
        return cls(mean.astype(np.float32), np.maximum(std, 1e-5).astype(np.float32))

    def apply(self, features: np.ndarray) -> np.ndarray:
        return ((np.asarray(features, np.float32) - self.mean) / self.std).astype(np.float32)

    def to_tensors(self, prefix: str = "feature_stats.") -> dict:
        import torch

        return {prefix + "mean": torch.from_numpy(self.mean), prefix + "std": torch.from_numpy(self.std)}

    @classmethod
    def from_tensors(cls, tensors: dict, prefix: str = "feature_stats.") -> "FeatureStats":
        return cls(tensors[prefix + "mean"].float().numpy(), tensors[prefix + "std"].float().numpy())


def save_features(path: str | os.PathLike, features: np.ndarray, music: Music, fps: float = FPS) -> None:
    from generator.contract.files import atomic_path

    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(
            tmp,
            features=features.astype(np.float32),
            fps=np.float64(fps),
            sample_rate=np.int64(SAMPLE_RATE),
            hop_length=np.int64(HOP_LENGTH),
            beats=beats_from_features(features, fps),
            source=np.asarray(music.source),
            duration=np.float64(music.duration),
        )


def load_features(path: str | os.PathLike) -> np.ndarray:
    from generator.contract.poses import read_npz  # the same checked .npz reader (no huge allocations from headers)

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "features file not found")
    f = read_npz(path, "features .npz").get("features")
    if f is None:
        raise InputError(path, "not a features .npz: no 'features' array")
    if f.dtype.kind != "f" or f.ndim != 2 or f.shape[1] != N_FEATURES or not np.isfinite(f).all():
        raise InputError(path, f"features must be finite (T, {N_FEATURES}), got {f.shape}")
    return f.astype(np.float32)
