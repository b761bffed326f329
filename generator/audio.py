"""Music in: decoding any common audio file (or a video's sound track) block by block, mixing
to mono at ``SAMPLE_RATE``, the input checks (length, rate, NaN, silence) and the loudness
normalization; ``Music`` is what every later step reads. The features are ``generator.music``'s."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from generator.contract.constants import FPS, MAX_SECONDS, MAX_SOURCE_RATE, MIN_SECONDS, MIN_SOURCE_RATE, SAMPLE_RATE
from generator.contract.errors import InputError, quiet_native_stderr

TARGET_RMS = 0.1  # loudness normalization target (about -20 dBFS), as the paper's ffmpeg step
SILENCE_RMS = 1e-4  # quieter than this over the whole song is "silent"


@dataclass
class Music:
    samples: np.ndarray  # mono float32 at ``sample_rate``, loudness-normalized
    sample_rate: int = SAMPLE_RATE
    source: str = "<array>"
    gain: float = 1.0  # factor applied by the loudness normalization
    channels: int = 1  # of the decoded file (at most 2): the video's sound track keeps them
    source_rate: int = SAMPLE_RATE  # the file's own sample rate
    notes: tuple = ()  # what the decoder had to say (a truncated file), one line each
    stamp: tuple | None = None  # (size, mtime_ns) of the file when decoded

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
        self.data[self.n : self.n + len(x)] = x
        self.n += len(x)

    def result(self) -> np.ndarray:
        if len(self.data) - self.n > (1 << 20):  # a poor estimate: give the slack back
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
            raise InputError(
                path, f"audio sample rate {self.rate} Hz is out of range [{MIN_SOURCE_RATE}, {MAX_SOURCE_RATE}]"
            )
        if self.declared_frames > MAX_SECONDS * self.rate:
            close()
            raise InputError(
                path, f"audio is {self.declared_frames / self.rate:.0f} s long (at most {MAX_SECONDS:.0f} s)"
            )

    def __iter__(self):
        limit = (MAX_SECONDS + 1) * self.rate  # a header may understate the length
        for block in self._blocks:
            self.decoded_frames += len(block)
            if self.decoded_frames > limit:
                raise InputError(self.path, f"audio is longer than {MAX_SECONDS:.0f} s")
            yield block
        self._check_length()

    def _check_length(self) -> None:
        got, want = self.decoded_frames, self.declared_frames
        if want and want - got > max(TRUNCATION_SECONDS * self.rate, TRUNCATION_FRACTION * want):
            self.note(
                f"audio is truncated: only {got / self.rate:.2f} s decodes of the {want / self.rate:.2f} s "
                f"its header declares; using those {got / self.rate:.2f} s"
            )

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
            seconds = float(container.duration or 0) / 1e6  # container duration is in microseconds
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
            source.note(
                f"audio stream is damaged after {source.decoded_frames / rate:.2f} s "
                f"({err.__class__.__name__}); using the part before it"
            )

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

    stream = soxr.ResampleStream(source.rate, SAMPLE_RATE, 1, dtype="float32") if source.rate != SAMPLE_RATE else None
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


def music_from_array(
    samples: np.ndarray, sample_rate: int, source: str = "<array>", min_seconds: float = MIN_SECONDS
) -> Music:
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
        raise InputError(
            source, f"audio sample rate {sample_rate} Hz is out of range [{MIN_SOURCE_RATE}, {MAX_SOURCE_RATE}]"
        )
    if len(y) > MAX_SECONDS * sample_rate:
        raise InputError(source, f"audio is {len(y) / sample_rate:.0f} s long (at most {MAX_SECONDS:.0f} s)")
    if sample_rate != SAMPLE_RATE:
        import soxr

        y = soxr.resample(np.asarray(y, np.float32), sample_rate, SAMPLE_RATE)
    y = np.array(y, np.float32, copy=not (y is not samples and y.dtype == np.float32))
    return _normalized(y, source, min_seconds)


_CHECK_BLOCK = 1 << 20  # samples per block of the finiteness and loudness scans


def _all_finite(y: np.ndarray) -> bool:
    return all(np.isfinite(y[i : i + _CHECK_BLOCK]).all() for i in range(0, len(y), _CHECK_BLOCK))


def _normalized(y: np.ndarray, source: str, min_seconds: float) -> Music:
    """Check mono float32 samples at SAMPLE_RATE (owned: scaled in place) and RMS-normalize."""
    if y.size == 0:
        raise InputError(source, "audio holds no samples")
    if not _all_finite(y):
        raise InputError(source, "audio contains NaN or infinite samples")
    seconds = len(y) / SAMPLE_RATE
    if seconds < min_seconds:
        raise InputError(source, f"audio is too short ({seconds:.2f} s; at least {min_seconds:g} s needed)")
    energy = sum(
        float(np.dot(b, b))
        for b in (y[i : i + _CHECK_BLOCK].astype(np.float64) for i in range(0, len(y), _CHECK_BLOCK))
    )
    rms = float(np.sqrt(energy / len(y)))
    if rms < SILENCE_RMS:
        raise InputError(source, f"audio is silent (RMS {rms:.1e})")
    gain = TARGET_RMS / rms
    y *= np.float32(gain)
    return Music(y, SAMPLE_RATE, source, gain)
