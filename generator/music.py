"""Music in: decoding, loudness normalisation and the (T, 36) per-video-frame features.

Frame t covers [t/fps, (t+1)/fps). Every librosa analysis runs with hop = one video frame
and is centred on the middle of its frame. Long songs are analysed in chunks so memory
stays flat; only the onset envelope (one float a frame) is global, for beat tracking.
"""
from __future__ import annotations

import contextlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .constants import BEAT, FPS, HOP_LENGTH, MIN_SECONDS, N_FEATURES, SAMPLE_RATE
from .errors import InputError

os.environ.setdefault("NUMBA_CACHE_DIR", str(Path.home() / ".cache" / "dance2video" / "numba"))

TARGET_RMS = 0.1          # loudness normalisation target (about -20 dBFS), as the paper's ffmpeg step
SILENCE_RMS = 1e-4        # quieter than this over the whole song is "silent"
CHUNK_SECONDS = 60.0      # analysis chunk; context on each side keeps chunk seams exact
CONTEXT_SECONDS = 3.0
# The contract's hop 735 = 3*5*7^2 has no factor 2, so librosa's CQT cannot halve the rate
# octave by octave (4.5 s a minute of music). Chroma therefore runs at fps*768 Hz with a hop
# of 768: the same frame grid, ten times faster.
CQT_HOP = 768
PITCH_FMIN, PITCH_FMAX = 65.0, 2093.0   # C2..C7


@dataclass
class Music:
    samples: np.ndarray        # mono float32 at ``sample_rate``, loudness-normalised
    sample_rate: int = SAMPLE_RATE
    source: str = "<array>"
    gain: float = 1.0          # factor applied by the loudness normalisation

    @property
    def duration(self) -> float:
        return len(self.samples) / self.sample_rate

    def n_frames(self, fps: float = FPS) -> int:
        """Number of video frames of this song: the video is exactly as long as the music."""
        return max(1, int(round(self.duration * fps)))


@contextlib.contextmanager
def _quiet_stderr():
    """libsndfile's mp3 decoder prints resync notes straight to fd 2; keep errors one line."""
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _decode_soundfile(path: Path) -> tuple[np.ndarray, int] | None:
    with _quiet_stderr():
        return _decode_soundfile_loud(path)


def _decode_soundfile_loud(path: Path) -> tuple[np.ndarray, int] | None:
    import soundfile as sf
    import soxr
    try:
        info = sf.info(str(path))
    except (sf.LibsndfileError, RuntimeError, TypeError):
        return None
    if info.frames == 0 or info.samplerate <= 0:
        return None
    stream = soxr.ResampleStream(info.samplerate, SAMPLE_RATE, 1, dtype="float32") \
        if info.samplerate != SAMPLE_RATE else None
    parts = []
    try:
        for block in sf.blocks(str(path), blocksize=1 << 18, dtype="float32", always_2d=True):
            mono = block.mean(axis=1)
            parts.append(stream.resample_chunk(mono) if stream is not None else mono)
        if stream is not None:
            parts.append(stream.resample_chunk(np.zeros(0, np.float32), last=True))
    except (sf.LibsndfileError, RuntimeError) as err:
        raise InputError(path, f"audio file is damaged ({err})") from None
    return (np.concatenate(parts) if parts else np.zeros(0, np.float32)), SAMPLE_RATE


def _decode_pyav(path: Path) -> np.ndarray:
    import av
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError, UnicodeDecodeError) as err:
        raise InputError(path, f"not a readable audio file ({err.__class__.__name__})") from None
    with container:
        if not container.streams.audio:
            raise InputError(path, "file has no audio stream")
        resampler = av.AudioResampler(format="flt", layout="mono", rate=SAMPLE_RATE)
        parts = []
        try:
            for frame in container.decode(audio=0):
                for out in resampler.resample(frame):
                    parts.append(out.to_ndarray().reshape(-1))
            for out in resampler.resample(None):
                parts.append(out.to_ndarray().reshape(-1))
        except (av.error.FFmpegError, ValueError) as err:
            if not parts:
                raise InputError(path, f"audio stream cannot be decoded ({err.__class__.__name__})") from None
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)


def load_music(path: str | os.PathLike, min_seconds: float = MIN_SECONDS) -> Music:
    """Decode any common audio (wav, flac, ogg, mp3, m4a/aac, or a video's sound track) to
    mono ``SAMPLE_RATE`` float32, RMS-normalised. Raises ``InputError`` for unreadable,
    empty, NaN, silent or too-short audio."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "audio file not found")
    if path.stat().st_size == 0:
        raise InputError(path, "audio file is empty (0 bytes)")
    decoded = _decode_soundfile(path)
    y = decoded[0] if decoded is not None else _decode_pyav(path)
    return music_from_array(y, SAMPLE_RATE, source=str(path), min_seconds=min_seconds)


def music_from_array(samples: np.ndarray, sample_rate: int, source: str = "<array>",
                     min_seconds: float = MIN_SECONDS) -> Music:
    """Wrap raw samples ((N,) or (N, channels)) as ``Music``, with the same checks as files."""
    y = np.asarray(samples, np.float32)
    if y.ndim == 2:
        y = y.mean(axis=1)
    if y.ndim != 1:
        raise InputError(source, f"audio must be 1-D or (samples, channels), got shape {y.shape}")
    if y.size == 0:
        raise InputError(source, "audio holds no samples")
    if not np.isfinite(y).all():
        raise InputError(source, "audio contains NaN or infinite samples")
    if sample_rate != SAMPLE_RATE:
        import soxr
        y = soxr.resample(y, sample_rate, SAMPLE_RATE).astype(np.float32)
    seconds = len(y) / SAMPLE_RATE
    if seconds < min_seconds:
        raise InputError(source, f"audio is too short ({seconds:.2f} s; at least {min_seconds:g} s needed)")
    rms = float(np.sqrt(np.mean(np.square(y, dtype=np.float64))))
    if rms < SILENCE_RMS:
        raise InputError(source, f"audio is silent (RMS {rms:.1e})")
    gain = TARGET_RMS / rms
    y *= gain
    return Music(y, SAMPLE_RATE, source, gain)


def _chunk_features(y: np.ndarray, y_cqt: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame-local features of ``n`` frames; frame k of ``y`` is centred at sample k*hop."""
    import librosa
    sr, hop = SAMPLE_RATE, HOP_LENGTH
    out = np.zeros((n, N_FEATURES), np.float32)

    def fit(a):  # librosa gives 1 + len//hop frames; keep exactly n
        a = a[..., :n]
        if a.shape[-1] < n:
            a = np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, n - a.shape[-1])], mode="edge")
        return a

    mel = librosa.feature.melspectrogram(y=y, sr=sr, n_fft=2048, hop_length=hop, n_mels=128)
    log_mel = librosa.power_to_db(mel, ref=1.0, amin=1e-10, top_db=None)
    out[:, 0:20] = fit(librosa.feature.mfcc(S=log_mel, sr=sr, n_mfcc=20)).T
    cqt = np.abs(librosa.cqt(y=y_cqt, sr=FPS * CQT_HOP, hop_length=CQT_HOP, fmin=librosa.note_to_hz("C1"),
                             n_bins=84, bins_per_octave=12))
    out[:, 20:32] = fit(librosa.feature.chroma_cqt(C=cqt, sr=FPS * CQT_HOP, hop_length=CQT_HOP,
                                                   bins_per_octave=12, n_chroma=12)).T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f0 = librosa.yin(y, fmin=PITCH_FMIN, fmax=PITCH_FMAX, sr=sr, frame_length=2048, hop_length=hop)
    out[:, 32] = fit(librosa.hz_to_midi(np.clip(f0, PITCH_FMIN, PITCH_FMAX))) / 127.0
    out[:, 33] = fit(librosa.feature.rms(y=y, frame_length=2048, hop_length=hop)[0])
    onset = fit(librosa.onset.onset_strength(S=log_mel, sr=sr, hop_length=hop))
    out[:, 34] = onset
    return out, onset


def music_features(music: Music, fps: float = FPS) -> np.ndarray:
    """(T, 36) float32 features, T = ``music.n_frames(fps)``. Columns: 0-19 MFCC, 20-31 chroma
    CQT, 32 pitch (MIDI/127, YIN), 33 RMS, 34 onset strength, 35 beat flag (1 where a
    tracked beat falls in the frame's interval)."""
    if abs(fps - FPS) > 1e-6:
        raise ValueError(f"features are defined at {FPS} fps (hop {HOP_LENGTH} at {SAMPLE_RATE} Hz), got {fps}")
    import soxr
    y = music.samples
    T = music.n_frames(fps)
    hop = HOP_LENGTH
    chunk = int(CHUNK_SECONDS * fps)
    ctx = int(CONTEXT_SECONDS * fps)
    feats = np.zeros((T, N_FEATURES), np.float32)
    for start in range(0, T, chunk):
        stop = min(T, start + chunk)
        a = max(0, start - ctx)
        b = min(T, stop + ctx)
        # Centre frame k on (k + 0.5)/fps: start the analysis half a hop into the frame.
        lo = a * hop + hop // 2
        seg = y[lo: b * hop + hop // 2]
        if len(seg) < hop:
            seg = np.pad(seg, (0, hop - len(seg)))
        seg_cqt = soxr.resample(y[a * hop: b * hop + hop], SAMPLE_RATE, fps * CQT_HOP).astype(np.float32)
        seg_cqt = seg_cqt[CQT_HOP // 2:]
        part, _ = _chunk_features(seg, seg_cqt, b - a)
        feats[start:stop] = part[start - a: stop - a]
    feats[:, BEAT] = beat_flags(feats[:, 34], T, fps)
    return feats


def track_beats(onset_envelope: np.ndarray, fps: float = FPS) -> tuple[float, np.ndarray]:
    """(tempo in BPM, beat times in seconds) from a per-frame onset envelope."""
    import librosa
    if len(onset_envelope) < 2 or not np.any(onset_envelope > 0):
        return 0.0, np.zeros(0)
    tempo, frames = librosa.beat.beat_track(onset_envelope=np.asarray(onset_envelope, np.float32),
                                            sr=SAMPLE_RATE, hop_length=HOP_LENGTH, units="frames")
    # Envelope frame k is centred on the middle of video frame k.
    times = (np.asarray(frames, np.float64) + 0.5) / fps
    return float(np.atleast_1d(tempo)[0]), times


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
    """Tempo (BPM) and beat times (s) of a song."""
    import librosa
    y = music.samples[HOP_LENGTH // 2:]
    onset = librosa.onset.onset_strength(y=y, sr=SAMPLE_RATE, hop_length=HOP_LENGTH)[: music.n_frames(fps)]
    return track_beats(onset, fps)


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
    from .errors import atomic_path
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, features=features.astype(np.float32), fps=np.float64(fps),
                            sample_rate=np.int64(SAMPLE_RATE), hop_length=np.int64(HOP_LENGTH),
                            beats=beats_from_features(features, fps), source=np.asarray(music.source),
                            duration=np.float64(music.duration))


def load_features(path: str | os.PathLike) -> np.ndarray:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            f = z["features"]
    except (OSError, ValueError, KeyError, EOFError) as err:
        raise InputError(path, f"not a readable features .npz ({type(err).__name__})") from None
    if f.ndim != 2 or f.shape[1] != N_FEATURES or not np.isfinite(f).all():
        raise InputError(path, f"features must be finite (T, {N_FEATURES}), got {f.shape}")
    return f.astype(np.float32)
