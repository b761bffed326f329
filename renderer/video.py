"""Video in and out with PyAV: H.264 frames streamed to disk, the song muxed in as AAC,
written atomically; and frame-by-frame decoding of any video."""

from __future__ import annotations

import os
import sys
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from generator.contract.errors import InputError

from generator.contract.files import atomic_path
from generator.music import Music

AUDIO_RATE = 44100  # the sound track's rate where the song's own is not an AAC rate
AAC_RATES = (96000, 88200, 64000, 48000, 44100, 32000, 24000, 22050, 16000, 12000, 11025, 8000)
_BLOCK = 1024  # AAC frame size


class VideoWriter:
    """``with VideoWriter("out.mp4", fps=30, size=(256, 256), music=m) as w: w.write(rgb)``

    Frames are encoded as they come (memory flat in length). With ``music`` the sound track
    is encoded at the end, cut or padded to exactly the video's length: the song's file
    decoded again with its own channels (mono or stereo) and sample rate (where AAC has
    it, else 44.1 kHz); a song given as an array, or whose file is gone, uses the mono
    samples the dance was made from. The file appears under its name only when the
    ``with`` block ends without error; it is written with the index first (faststart) so
    that a browser can play it while it loads.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fps: float,
        size: tuple[int, int],
        music: Music | None = None,
        crf: int = 20,
        preset: str = "veryfast",
    ):
        self.path = Path(path)
        self.fps = Fraction(fps).limit_denominator(1001)
        self.width, self.height = (int(size[0]) // 2 * 2, int(size[1]) // 2 * 2)
        self.music = music
        self.crf, self.preset = crf, preset
        self.frames = 0
        self._source = None

    def __enter__(self) -> "VideoWriter":
        import av

        self._atomic = atomic_path(self.path, suffix=".mp4")
        self._tmp = self._atomic.__enter__()
        try:
            self._container = av.open(str(self._tmp), mode="w", format="mp4", options={"movflags": "+faststart"})
            self._video = self._container.add_stream("libx264", rate=self.fps)
            self._video.width, self._video.height = self.width, self.height
            self._video.pix_fmt = "yuv420p"
            self._video.options = {"crf": str(self.crf), "preset": self.preset}
            self._video.thread_count = 1
            if self.music is not None:
                self._source = self.music.original_audio()
                if self._source is not None:  # its notes were told when the song was loaded
                    self._source.notes = list(self.music.notes)
                channels = self._source.channels if self._source is not None else 1
                rate = self._source.rate if self._source is not None else AUDIO_RATE
                self.audio_rate = rate if rate in AAC_RATES else AUDIO_RATE
                self.audio_layout = "mono" if channels == 1 else "stereo"
                self._audio = self._container.add_stream("aac", rate=self.audio_rate)
                self._audio.layout = self.audio_layout
                # FFmpeg's 'fast' AAC coder: 2.4x faster than its default twoloop on a stereo
                # song, and by its authors' account as good at 128 kb/s and above.
                self._audio.options = {"aac_coder": "fast"}
        except Exception:
            self._close_source()
            self._atomic.__exit__(*sys.exc_info())
            raise
        return self

    def write(self, rgb: np.ndarray) -> None:
        import av

        rgb = np.ascontiguousarray(rgb[: self.height, : self.width], dtype=np.uint8)
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        for packet in self._video.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def _mono_blocks(self):
        """The analysed mono samples at the song's original loudness (peak-limited to 1)."""
        src = self.music.samples
        scale = 1.0 / max(self.music.gain, 1e-12)
        peak = max((float(np.abs(src[i : i + (1 << 20)]).max()) for i in range(0, len(src), 1 << 20)), default=0.0)
        if peak * scale > 1.0:
            scale = 1.0 / peak
        for i in range(0, len(src), 1 << 16):
            yield src[i : i + (1 << 16), None] * np.float32(scale)

    def _write_audio(self) -> None:
        """The song at ``audio_rate``, cut or padded to the video's length, streamed in blocks
        (memory flat in song length)."""
        import av
        import soxr

        if self._source is not None:
            blocks, in_rate, channels = iter(self._source), self._source.rate, self._source.channels
        else:
            blocks, in_rate, channels = self._mono_blocks(), self.music.sample_rate, 1
        n = int(round(self.frames / float(self.fps) * self.audio_rate))
        stream = (
            soxr.ResampleStream(in_rate, self.audio_rate, channels, dtype="float32")
            if in_rate != self.audio_rate
            else None
        )
        pending = np.zeros((0, channels), np.float32)
        written, ended = 0, False
        while written < n:
            if len(pending) < _BLOCK:
                if ended:  # the song ended: pad with silence
                    pending = np.concatenate([pending, np.zeros((_BLOCK - len(pending), channels), np.float32)])
                else:
                    chunk = next(blocks, None)
                    ended = chunk is None
                    chunk = np.zeros((0, channels), np.float32) if ended else np.ascontiguousarray(chunk, np.float32)
                    if stream is not None:
                        chunk = stream.resample_chunk(chunk, last=ended).reshape(-1, channels)
                    pending = np.concatenate([pending, np.clip(chunk, -1.0, 1.0)])
                    continue
            take = pending[: min(_BLOCK, n - written)]
            pending = pending[len(take) :]
            # Packed float: one row of interleaved samples.
            frame = av.AudioFrame.from_ndarray(
                np.ascontiguousarray(take.reshape(1, -1)), format="flt", layout=self.audio_layout
            )
            frame.sample_rate = self.audio_rate
            frame.pts = written
            for packet in self._audio.encode(frame):
                self._container.mux(packet)
            written += len(take)
        for packet in self._audio.encode(None):
            self._container.mux(packet)

    def _close_source(self) -> None:
        if self._source is not None:
            self._source.close()
            self._source = None

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                for packet in self._video.encode(None):
                    self._container.mux(packet)
                if self.music is not None:
                    self._write_audio()
            self._close_source()
            self._container.close()
        except BaseException:
            # Finishing failed: close what we can and let atomic_path remove the temporary.
            self._close_source()
            try:
                self._container.close()
            except Exception:
                pass
            self._atomic.__exit__(*sys.exc_info())
            raise
        return self._atomic.__exit__(exc_type, exc, tb)


def read_video(path: str | os.PathLike, max_frames: int | None = None) -> Iterator[np.ndarray]:
    """Yield RGB uint8 frames (H, W, 3) one by one. ``InputError`` for unreadable files."""
    import av

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "video file not found")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError, UnicodeDecodeError) as err:
        raise InputError(path, f"not a readable video file ({err.__class__.__name__})") from None
    with container:
        if not container.streams.video:
            raise InputError(path, "file has no video stream")
        n = 0
        try:
            for frame in container.decode(video=0):
                yield frame.to_ndarray(format="rgb24")
                n += 1
                if max_frames is not None and n >= max_frames:
                    break
        except (av.error.FFmpegError, ValueError) as err:
            if n == 0:
                raise InputError(path, f"video stream cannot be decoded ({err.__class__.__name__})") from None


def video_info(path: str | os.PathLike) -> dict:
    """fps, frame count estimate, (width, height) and whether it has sound."""
    import av

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "video file not found")
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise InputError(path, "file has no video stream")
            v = c.streams.video[0]
            if v.codec_context is None:  # e.g. a damaged header naming a codec FFmpeg has no decoder for
                raise InputError(path, "video stream cannot be decoded (no decoder for its codec)")
            fps = float(v.average_rate or v.guessed_rate or 0) or 30.0
            frames = v.frames or int(round(float(c.duration or 0) / 1e6 * fps))
            return {
                "fps": fps,
                "frames": frames,
                "size": (v.codec_context.width, v.codec_context.height),
                "has_audio": bool(c.streams.audio),
            }
    except InputError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as err:
        raise InputError(path, f"not a readable video file ({err.__class__.__name__})") from None
