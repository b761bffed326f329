"""Video in and out with PyAV: H.264 frames streamed to disk, the song muxed in as AAC,
written atomically; and frame-by-frame decoding of any video."""
from __future__ import annotations

import os
import sys
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from generator.errors import InputError, atomic_path
from generator.music import Music

AUDIO_RATE = 44100


class VideoWriter:
    """``with VideoWriter("out.mp4", fps=30, size=(256, 256), music=m) as w: w.write(rgb)``

    Frames are encoded as they come (memory flat in length). With ``music`` the sound track
    is encoded at the end, cut or padded to exactly the video's length. The file appears
    under its name only when the ``with`` block ends without error.
    """

    def __init__(self, path: str | os.PathLike, fps: float, size: tuple[int, int],
                 music: Music | None = None, crf: int = 20, preset: str = "veryfast"):
        self.path = Path(path)
        self.fps = Fraction(fps).limit_denominator(1001)
        self.width, self.height = (int(size[0]) // 2 * 2, int(size[1]) // 2 * 2)
        self.music = music
        self.crf, self.preset = crf, preset
        self.frames = 0

    def __enter__(self) -> "VideoWriter":
        import av
        self._atomic = atomic_path(self.path, suffix=".mp4")
        self._tmp = self._atomic.__enter__()
        try:
            self._container = av.open(str(self._tmp), mode="w", format="mp4")
            self._video = self._container.add_stream("libx264", rate=self.fps)
            self._video.width, self._video.height = self.width, self.height
            self._video.pix_fmt = "yuv420p"
            self._video.options = {"crf": str(self.crf), "preset": self.preset}
            self._video.thread_count = 1
            if self.music is not None:
                self._audio = self._container.add_stream("aac", rate=AUDIO_RATE)
                self._audio.layout = "mono"
        except Exception:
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

    def _write_audio(self) -> None:
        """The song at AUDIO_RATE, cut or padded to the video's length, streamed in blocks
        (memory flat in song length), at its original loudness (peak-limited to 1)."""
        import av
        import soxr
        n = int(round(self.frames / float(self.fps) * AUDIO_RATE))
        src = self.music.samples
        scale = 1.0 / max(self.music.gain, 1e-12)   # the song as it was, not the analysis loudness
        peak = max((float(np.abs(src[i:i + (1 << 20)]).max()) for i in range(0, len(src), 1 << 20)), default=0.0)
        if peak * scale > 1.0:
            scale = 1.0 / peak
        stream = soxr.ResampleStream(self.music.sample_rate, AUDIO_RATE, 1, dtype="float32")
        pending = np.zeros(0, np.float32)
        written, pos, block = 0, 0, 1024
        ended = False
        while written < n:
            if len(pending) < block:
                if ended:                              # the song ended: pad with silence
                    pending = np.pad(pending, (0, block - len(pending)))
                else:
                    chunk = src[pos: pos + (1 << 16)]
                    pos += len(chunk)
                    ended = pos >= len(src)
                    out = stream.resample_chunk(np.ascontiguousarray(chunk, np.float32), last=ended)
                    pending = np.concatenate([pending, np.clip(out * np.float32(scale), -1.0, 1.0)])
            take = pending[: min(block, n - written)]
            pending = pending[len(take):]
            frame = av.AudioFrame.from_ndarray(np.ascontiguousarray(take[None, :]), format="flt", layout="mono")
            frame.sample_rate = AUDIO_RATE
            frame.pts = written
            for packet in self._audio.encode(frame):
                self._container.mux(packet)
            written += len(take)
        for packet in self._audio.encode(None):
            self._container.mux(packet)

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                for packet in self._video.encode(None):
                    self._container.mux(packet)
                if self.music is not None:
                    self._write_audio()
            self._container.close()
        except BaseException:
            # Finishing failed: close what we can and let atomic_path remove the temporary.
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
            if v.codec_context is None:   # e.g. a damaged header naming a codec FFmpeg has no decoder for
                raise InputError(path, "video stream cannot be decoded (no decoder for its codec)")
            fps = float(v.average_rate or v.guessed_rate or 0) or 30.0
            frames = v.frames or int(round(float(c.duration or 0) / 1e6 * fps))
            return {"fps": fps, "frames": frames, "size": (v.codec_context.width, v.codec_context.height),
                    "has_audio": bool(c.streams.audio)}
    except InputError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as err:
        raise InputError(path, f"not a readable video file ({err.__class__.__name__})") from None
