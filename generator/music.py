"""Music in: decoding, loudness normalization and the (T, 36) per-video-frame features.

Frame t covers [t/fps, (t+1)/fps). Every analysis (librosa's algorithms, reimplemented in
``generator.spectral`` and ``generator.beats`` so that nothing compiles at run time) runs
with hop = one video frame and is centred on the middle of its frame. Long songs are
analysed in chunks so memory stays flat; only the onset envelope (one float a frame) is
global, for beat tracking.
"""
from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from generator import spectral
from generator.contract.constants import (BEAT, CHROMA, FPS, HOP_LENGTH, MAX_SECONDS, MAX_SOURCE_RATE, MFCC,
                                         MIN_SECONDS, MIN_SOURCE_RATE, N_FEATURES, ONSET, PITCH, RMS,
                                         SAMPLE_RATE)
from generator.contract.errors import InputError, quiet_native_stderr

TARGET_RMS = 0.1          # loudness normalization target (about -20 dBFS), as the paper's ffmpeg step
SILENCE_RMS = 1e-4        # quieter than this over the whole song is "silent"
CHUNK_SECONDS = 60.0      # analysis chunk; context on each side keeps chunk seams exact
CONTEXT_SECONDS = 3.0
# The contract's hop 735 = 3*5*7^2 has no factor 2, so a CQT cannot halve the rate octave
# by octave (librosa took 4.5 s a minute of music). Chroma therefore runs at fps*768 Hz
# with a hop of 768 = 3*2^8: the same frame grid, ten times faster.
CQT_HOP = 768
CQT_FMIN = 32.703195662574764         # C1
PITCH_FMIN, PITCH_FMAX = 65.0, 2093.0   # C2..C7
N_FFT = 2048
N_MELS = 128


@dataclass
class Music:
    samples: np.ndarray        # mono float32 at ``sample_rate``, loudness-normalized
    sample_rate: int = SAMPLE_RATE
    source: str = "<array>"
    gain: float = 1.0          # factor applied by the loudness normalization
    channels: int = 1          # of the decoded file (at most 2): the video's sound track keeps them
    source_rate: int = SAMPLE_RATE   # the file's own sample rate
    notes: tuple = ()          # what the decoder had to say (a truncated file), one line each
    stamp: tuple | None = None       # (size, mtime_ns) of the file when decoded

    @property
    def duration(self) -> float:
        return len(self.samples) / self.sample_rate

    def n_frames(self, fps: float = FPS) -> int:
        """Number of video frames of this song: the video is exactly as long as the music."""
        return max(1, int(round(self.duration * fps)))

    def original_audio(self) -> "AudioSource | None":
        """The file's own channels at its own rate, decoded again block by block (so that a long
        song is not held twice), or None where there is no file or it changed since it was read."""
        if self.stamp is None:
            return None
        path = Path(self.source)
        try:
            if _stamp(path) != self.stamp:
                return None
            return open_audio(path)
        except (OSError, InputError):
            return None


def _stamp(path: Path) -> tuple:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


class _SampleBuffer:
    """Decoded samples appended into one preallocated float32 array (grown by half when an
    estimate was short), so a 1 h song costs its own size, not twice that in parts."""

    def __init__(self, estimate: int):
        self.data = np.empty(max(int(estimate), 1 << 16), np.float32)
        self.n = 0

    def append(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float32).reshape(-1)
        if self.n + len(x) > len(self.data):
            grown = np.empty(max(self.n + len(x), int(len(self.data) * 1.5)), np.float32)
            grown[: self.n] = self.data[: self.n]
            self.data = grown
        self.data[self.n: self.n + len(x)] = x
        self.n += len(x)

    def result(self) -> np.ndarray:
        if len(self.data) - self.n > (1 << 20):      # a poor estimate: give the slack back
            return self.data[: self.n].copy()
        return self.data[: self.n]


# A file that decodes this much shorter than its header declares is truncated (a complete
# file differs by an encoder's padding, a few ms).
TRUNCATION_SECONDS = 0.1
TRUNCATION_FRACTION = 0.01


class AudioSource:
    """An opened audio file: ``rate``, ``channels`` (at most 2; more are cut to the first two),
    ``declared_frames`` (the header's length, 0 if unknown). Iterating yields float32 blocks
    of shape (n, channels) at ``rate``, each valid until the next is read. After iterating,
    ``decoded_frames`` and ``notes`` say what was really there."""

    def __init__(self, path: Path, rate: int, channels: int, declared_frames: int, blocks, close):
        self.path, self.rate, self.channels = path, int(rate), int(channels)
        self.declared_frames = int(declared_frames)
        self.decoded_frames = 0
        self.notes: list[str] = []
        self._blocks, self._close = blocks, close
        # Checked before any sample is decoded or resampled: 441 kB of samples "at 8 Hz" would be
        # 7.6 h, 3.6 GB at SAMPLE_RATE.
        if not MIN_SOURCE_RATE <= self.rate <= MAX_SOURCE_RATE:
            close()
            raise InputError(path, f"audio sample rate {self.rate} Hz is out of range "
                                   f"[{MIN_SOURCE_RATE}, {MAX_SOURCE_RATE}]")
        if self.declared_frames > MAX_SECONDS * self.rate:
            close()
            raise InputError(path, f"audio is {self.declared_frames / self.rate:.0f} s long "
                                   f"(at most {MAX_SECONDS:.0f} s)")

    def __iter__(self):
        limit = (MAX_SECONDS + 1) * self.rate   # a header may understate the length
        for block in self._blocks:
            self.decoded_frames += len(block)
            if self.decoded_frames > limit:
                raise InputError(self.path, f"audio is longer than {MAX_SECONDS:.0f} s")
            yield block
        self._check_length()

    def _check_length(self) -> None:
        got, want = self.decoded_frames, self.declared_frames
        if want and want - got > max(TRUNCATION_SECONDS * self.rate, TRUNCATION_FRACTION * want):
            self.note(f"audio is truncated: only {got / self.rate:.2f} s decodes of the {want / self.rate:.2f} s "
                      f"its header declares; using those {got / self.rate:.2f} s")

    def note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)
            # One line on stderr where nobody configured logging (logging's last-resort handler).
            logging.getLogger("dance2video").warning("%s: %s", self.path, text)

    def close(self) -> None:
        self._close()

    def __enter__(self) -> "AudioSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _open_soundfile(path: Path) -> AudioSource | None:
    import soundfile as sf
    with quiet_native_stderr():
        try:
            f = sf.SoundFile(str(path))
        except (sf.LibsndfileError, RuntimeError, TypeError):
            return None
    if f.frames <= 0 or f.samplerate <= 0:
        f.close()
        return None
    channels = min(f.channels, 2)

    def blocks():
        # Not sf.blocks(): it reuses its buffer and, when the file is shorter than its header
        # says, yields whole blocks anyway, padding with stale samples. read(out=) returns a
        # view of the frames really read.
        out = np.empty((1 << 16, f.channels), np.float32)
        while True:
            try:
                with quiet_native_stderr():
                    got = f.read(out=out)
            except (sf.LibsndfileError, RuntimeError) as err:
                raise InputError(path, f"audio file is damaged ({err})") from None
            if len(got) == 0:
                return
            yield got[:, :channels]

    return AudioSource(path, f.samplerate, channels, f.frames, blocks(), f.close)


def _open_pyav(path: Path) -> AudioSource:
    import av
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError, UnicodeDecodeError) as err:
        raise InputError(path, f"not a readable audio file ({err.__class__.__name__})") from None
    try:
        if not container.streams.audio:
            raise InputError(path, "file has no audio stream")
        stream = container.streams.audio[0]
        rate = int(stream.codec_context.sample_rate or stream.rate or 0)
        if rate <= 0:
            raise InputError(path, "audio stream has no sample rate")
        channels = 1 if (stream.codec_context.channels or 1) == 1 else 2
        if stream.duration is not None and stream.time_base is not None:
            seconds = float(stream.duration * stream.time_base)
        else:
            seconds = float(container.duration or 0) / 1e6   # container duration is in microseconds
        declared = int(min(max(seconds, 0.0), 24 * 3600) * rate)
    except BaseException:
        container.close()
        raise

    def blocks():
        # Packed float at the stream's own rate; more than two channels are mixed to stereo.
        resampler = av.AudioResampler(format="flt", layout="mono" if channels == 1 else "stereo", rate=rate)
        try:
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    yield out.to_ndarray().reshape(-1, channels)
            for out in resampler.resample(None):
                yield out.to_ndarray().reshape(-1, channels)
        except (av.error.FFmpegError, ValueError) as err:
            if source.decoded_frames == 0:
                raise InputError(path, f"audio stream cannot be decoded ({err.__class__.__name__})") from None
            source.note(f"audio stream is damaged after {source.decoded_frames / rate:.2f} s "
                        f"({err.__class__.__name__}); using the part before it")

    source = AudioSource(path, rate, channels, declared, blocks(), container.close)
    return source


def open_audio(path: str | os.PathLike) -> AudioSource:
    """Open any common audio file (or a video's sound track) for block-wise decoding:
    libsndfile where it reads the file, FFmpeg (PyAV) otherwise. ``InputError`` if neither can."""
    path = Path(path)
    return _open_soundfile(path) or _open_pyav(path)


def _decode_mono(source: AudioSource) -> np.ndarray:
    """The source mixed to mono and resampled to SAMPLE_RATE, streamed into one buffer."""
    import soxr
    stream = soxr.ResampleStream(source.rate, SAMPLE_RATE, 1, dtype="float32") \
        if source.rate != SAMPLE_RATE else None
    buf = _SampleBuffer(source.declared_frames * SAMPLE_RATE / source.rate + SAMPLE_RATE)
    for block in source:
        mono = block.mean(axis=1, dtype=np.float32)
        buf.append(stream.resample_chunk(mono) if stream is not None else mono)
    if stream is not None:
        buf.append(stream.resample_chunk(np.zeros(0, np.float32), last=True))
    return buf.result()


def load_music(path: str | os.PathLike, min_seconds: float = MIN_SECONDS) -> Music:
    """Decode any common audio (wav, flac, ogg, mp3, m4a/aac, or a video's sound track) to
    mono ``SAMPLE_RATE`` float32, RMS-normalized. Raises ``InputError`` for unreadable,
    empty, NaN, silent or too-short audio. A file shorter than its header declares (cut
    off) is decoded as far as it goes and says so in ``Music.notes`` and on the
    ``dance2video`` logger; nothing is ever repeated to fill the gap."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "is a folder, not an audio file")
    if not path.is_file():
        raise InputError(path, "audio file not found")
    if path.stat().st_size == 0:
        raise InputError(path, "audio file is empty (0 bytes)")
    stamp = _stamp(path)
    with open_audio(path) as source:
        y = _decode_mono(source)
    music = _normalized(y, source=str(path), min_seconds=min_seconds)
    music.channels, music.source_rate = source.channels, source.rate
    music.notes, music.stamp = tuple(source.notes), stamp
    return music


def music_from_array(samples: np.ndarray, sample_rate: int, source: str = "<array>",
                     min_seconds: float = MIN_SECONDS) -> Music:
    """Wrap raw samples ((N,) or (N, channels)) as ``Music``, with the same checks as files.
    The caller's array is never modified."""
    y = np.asarray(samples)
    if y.ndim == 2:
        y = y.mean(axis=1, dtype=np.float32)
    if y.ndim != 1:
        raise InputError(source, f"audio must be 1-D or (samples, channels), got shape {y.shape}")
    if y.size == 0:
        raise InputError(source, "audio holds no samples")
    if not _all_finite(y):
        raise InputError(source, "audio contains NaN or infinite samples")
    if not MIN_SOURCE_RATE <= sample_rate <= MAX_SOURCE_RATE:
        raise InputError(source, f"audio sample rate {sample_rate} Hz is out of range "
                                 f"[{MIN_SOURCE_RATE}, {MAX_SOURCE_RATE}]")
    if len(y) > MAX_SECONDS * sample_rate:
        raise InputError(source, f"audio is {len(y) / sample_rate:.0f} s long (at most {MAX_SECONDS:.0f} s)")
    if sample_rate != SAMPLE_RATE:
        import soxr
        y = soxr.resample(np.asarray(y, np.float32), sample_rate, SAMPLE_RATE)
    y = np.array(y, np.float32, copy=not (y is not samples and y.dtype == np.float32))
    return _normalized(y, source, min_seconds)


_CHECK_BLOCK = 1 << 20  # samples per block of the finiteness and loudness scans


def _all_finite(y: np.ndarray) -> bool:
    return all(np.isfinite(y[i:i + _CHECK_BLOCK]).all() for i in range(0, len(y), _CHECK_BLOCK))


def _normalized(y: np.ndarray, source: str, min_seconds: float) -> Music:
    """Check mono float32 samples at SAMPLE_RATE (owned: scaled in place) and RMS-normalize."""
    if y.size == 0:
        raise InputError(source, "audio holds no samples")
    if not _all_finite(y):
        raise InputError(source, "audio contains NaN or infinite samples")
    seconds = len(y) / SAMPLE_RATE
    if seconds < min_seconds:
        raise InputError(source, f"audio is too short ({seconds:.2f} s; at least {min_seconds:g} s needed)")
    energy = sum(float(np.dot(b, b)) for b in (y[i:i + _CHECK_BLOCK].astype(np.float64)
                                                for i in range(0, len(y), _CHECK_BLOCK)))
    rms = float(np.sqrt(energy / len(y)))
    if rms < SILENCE_RMS:
        raise InputError(source, f"audio is silent (RMS {rms:.1e})")
    gain = TARGET_RMS / rms
    y *= np.float32(gain)
    return Music(y, SAMPLE_RATE, source, gain)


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
        seg = y[a * hop + hop // 2: b * hop + hop // 2]   # half a hop in: frames centred mid-frame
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
        seg_cqt = soxr.resample(y[a * hop: b * hop + hop], SAMPLE_RATE, FPS * CQT_HOP).astype(np.float32)
        part = _chunk_features(seg, seg_cqt[CQT_HOP // 2:], b - a)
        feats[start:stop] = part[start - a: stop - a]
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
        out[start:stop] = env[start - a: stop - a]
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
        np.savez_compressed(tmp, features=features.astype(np.float32), fps=np.float64(fps),
                            sample_rate=np.int64(SAMPLE_RATE), hop_length=np.int64(HOP_LENGTH),
                            beats=beats_from_features(features, fps), source=np.asarray(music.source),
                            duration=np.float64(music.duration))


def load_features(path: str | os.PathLike) -> np.ndarray:
    from generator.contract.poses import read_npz   # the same checked .npz reader (no huge allocations from headers)
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "features file not found")
    f = read_npz(path, "features .npz").get("features")
    if f is None:
        raise InputError(path, "not a features .npz: no 'features' array")
    if f.dtype.kind != "f" or f.ndim != 2 or f.shape[1] != N_FEATURES or not np.isfinite(f).all():
        raise InputError(path, f"features must be finite (T, {N_FEATURES}), got {f.shape}")
    return f.astype(np.float32)
