"""Live input and output: audio blocks from a file played at its own speed or from standard
input (anything PyAV decodes, or raw PCM); an mp4 written as it goes (fragmented, so that the
file so far plays after Ctrl-C or a kill) and a YUV4MPEG2 stream flushed frame by frame."""

from __future__ import annotations

import sys
import time
from fractions import Fraction

import numpy as np

from generator.contract.constants import SAMPLE_RATE
from generator.contract.errors import InputError

STDIN = "<stdin>"
AAC_RATES = (96000, 88200, 64000, 48000, 44100, 32000, 24000, 22050, 16000, 12000, 11025, 8000)
PCM_BLOCK = 2048  # frames a read of raw PCM asks for
PROBE_BYTES = 32768  # what PyAV may read of standard input to find its format


class AudioStream:
    """Blocks (float32 (n, channels) at ``rate``) of a file or of standard input.

    ``pace``: hand blocks out no faster than the music plays (a file is "played"; standard
    input that comes faster than real time, e.g. ``cat song.wav |``, is played too)."""

    def __init__(self, source: str, rate: int | None = None, channels: int | None = None, pace: bool = True):
        self.name = STDIN if source == "-" else source
        self.pace = pace
        self.notes: list[str] = []
        if source == "-" and rate:
            self.rate, self.channels = int(rate), int(channels or 1)
            if not 1 <= self.channels <= 8:
                raise InputError(STDIN, f"--channels must be 1 to 8, got {self.channels}")
            self._blocks = self._pcm(sys.stdin.buffer)
        elif source == "-":
            self._blocks = self._pyav(sys.stdin.buffer)
        else:
            from generator.music import open_audio
            from pathlib import Path

            path = Path(source)
            if not path.is_file():
                raise InputError(path, "audio file not found")
            self._source = open_audio(path)
            self.rate, self.channels = self._source.rate, self._source.channels
            self._blocks = iter(self._source)
        from generator.contract.constants import MAX_SOURCE_RATE, MIN_SOURCE_RATE

        if not MIN_SOURCE_RATE <= self.rate <= MAX_SOURCE_RATE:
            raise InputError(self.name, f"audio sample rate {self.rate} Hz is out of range")
        self.channels = min(2, self.channels)

    def _pcm(self, f):
        width = 2 * self.channels
        while True:
            data = f.read(PCM_BLOCK * width)
            if not data:
                return
            n = len(data) // width
            if n == 0:
                return
            x = np.frombuffer(data[: n * width], "<i2").reshape(n, self.channels).astype(np.float32) / 32768.0
            yield x[:, :2]

    def _pyav(self, f):
        import av

        try:
            container = av.open(f, mode="r", options={"probesize": str(PROBE_BYTES)})
            if not container.streams.audio:
                raise InputError(STDIN, "standard input holds no audio stream")
            stream = container.streams.audio[0]
        except (av.error.FFmpegError, OSError, ValueError, UnicodeDecodeError) as err:
            raise InputError(
                STDIN,
                f"not an audio stream FFmpeg can decode ({err.__class__.__name__}); "
                "for raw PCM give --rate and --channels",
            ) from None
        self.rate = int(stream.codec_context.sample_rate or stream.rate or 0)
        self.channels = 1 if (stream.codec_context.channels or 1) == 1 else 2
        if self.rate <= 0:
            raise InputError(STDIN, "audio stream has no sample rate")
        return self._decode(container, stream)

    def _decode(self, container, stream):
        import av

        resampler = av.AudioResampler(format="flt", layout="mono" if self.channels == 1 else "stereo", rate=self.rate)
        got = 0
        try:
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    block = out.to_ndarray().reshape(-1, self.channels)
                    got += len(block)
                    yield block
        except (av.error.FFmpegError, ValueError) as err:
            if got == 0:
                raise InputError(STDIN, f"audio stream cannot be decoded ({err.__class__.__name__})") from None
            self.notes.append(
                f"{STDIN}: audio stream is cut or damaged after {got / self.rate:.2f} s "
                f"({err.__class__.__name__}); stopping there"
            )
        finally:
            container.close()

    def blocks(self, stop):
        """(block, play_time) pairs of at most 20 ms each, ``play_time`` the wall clock at which
        the block's first sample played; a paced block is handed out once its last sample has
        played (never early). ``stop()`` true ends early."""
        start, played = None, 0
        piece = max(1, self.rate // 50)
        for big in self._blocks:
            big = np.ascontiguousarray(big, np.float32)
            if not np.isfinite(big).all():
                big = np.nan_to_num(big, nan=0.0, posinf=0.0, neginf=0.0)
            for i in range(0, len(big), piece):
                if stop():
                    return
                block = big[i : i + piece]
                now = time.perf_counter()
                if start is None:
                    start = now
                first = start + played / self.rate
                end = first + len(block) / self.rate
                if self.pace and end > now:
                    time.sleep(end - now)
                yield block, first if self.pace else max(first, now - len(block) / self.rate)
                played += len(block)


class Mono:
    """Blocks at any rate and channels -> mono float32 at SAMPLE_RATE, streamed."""

    def __init__(self, rate: int):
        import soxr

        self._stream = soxr.ResampleStream(rate, SAMPLE_RATE, 1, dtype="float32") if rate != SAMPLE_RATE else None

    def __call__(self, block: np.ndarray) -> np.ndarray:
        mono = block.mean(axis=1, dtype=np.float32)
        return self._stream.resample_chunk(mono) if self._stream is not None else mono


class LiveMp4:
    """H.264 + AAC, fragmented (a fragment a second): the file plays as far as it was written,
    however the program ends. Audio is written up to the time of the video written."""

    def __init__(self, path, fps: float, size: tuple[int, int], rate: int, channels: int):
        import av

        self.path = str(path)
        self.fps = Fraction(fps).limit_denominator(1001)
        self.width, self.height = int(size[0]) // 2 * 2, int(size[1]) // 2 * 2
        self._c = av.open(
            self.path, mode="w", format="mp4", options={"movflags": "frag_keyframe+empty_moov+default_base_moof"}
        )
        self._v = self._c.add_stream("libx264", rate=self.fps)
        self._v.width, self._v.height, self._v.pix_fmt = self.width, self.height, "yuv420p"
        self._v.options = {"crf": "23", "preset": "veryfast", "tune": "zerolatency", "g": str(int(round(fps)))}
        self._v.thread_count = 1
        self.in_rate = int(rate)
        self.audio_rate = self.in_rate if self.in_rate in AAC_RATES else 44100
        self.layout = "mono" if channels == 1 else "stereo"
        self.channels = 1 if channels == 1 else 2
        self._a = self._c.add_stream("aac", rate=self.audio_rate)
        self._a.layout = self.layout
        self._a.options = {"aac_coder": "fast"}
        import soxr

        self._rs = (
            soxr.ResampleStream(self.in_rate, self.audio_rate, self.channels, dtype="float32")
            if self.in_rate != self.audio_rate
            else None
        )
        self._pending = np.zeros((0, self.channels), np.float32)
        self.frames = 0
        self._audio_written = 0

    def add_audio(self, block: np.ndarray) -> None:
        b = np.ascontiguousarray(block[:, : self.channels], np.float32)
        if self._rs is not None:
            b = self._rs.resample_chunk(b).reshape(-1, self.channels)
        self._pending = np.concatenate([self._pending, np.clip(b, -1, 1)])

    def write(self, rgb: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb[: self.height, : self.width]), format="rgb24")
        frame.pts = self.frames
        for packet in self._v.encode(frame):
            self._c.mux(packet)
        self.frames += 1
        self._flush_audio(int(self.frames / float(self.fps) * self.audio_rate))

    def _flush_audio(self, upto: int, pad: bool = False) -> None:
        import av

        while self._audio_written < upto:
            n = min(1024, upto - self._audio_written)
            if len(self._pending) < n:
                if not pad:
                    return
                self._pending = np.concatenate(
                    [self._pending, np.zeros((n - len(self._pending), self.channels), np.float32)]
                )
            take, self._pending = self._pending[:n], self._pending[n:]
            frame = av.AudioFrame.from_ndarray(
                np.ascontiguousarray(take.reshape(1, -1)), format="flt", layout=self.layout
            )
            frame.sample_rate, frame.pts = self.audio_rate, self._audio_written
            for packet in self._a.encode(frame):
                self._c.mux(packet)
            self._audio_written += n

    def close(self) -> None:
        try:
            for packet in self._v.encode(None):
                self._c.mux(packet)
            self._flush_audio(int(self.frames / float(self.fps) * self.audio_rate), pad=True)
            for packet in self._a.encode(None):
                self._c.mux(packet)
        finally:
            self._c.close()


class Y4mOut:
    """YUV4MPEG2 4:2:0 on a binary stream, each frame flushed as it is written."""

    def __init__(self, stream, fps: float, size: tuple[int, int]):
        self.stream = stream
        self.width, self.height = int(size[0]) // 2 * 2, int(size[1]) // 2 * 2
        f = Fraction(fps).limit_denominator(1001)
        self.stream.write(
            f"YUV4MPEG2 W{self.width} H{self.height} F{f.numerator}:{f.denominator} Ip A1:1 C420jpeg\n".encode()
        )
        self.stream.flush()
        self.frames = 0

    def add_audio(self, block) -> None:  # a y4m stream has no sound
        pass

    def write(self, rgb: np.ndarray) -> None:
        import cv2

        yuv = cv2.cvtColor(np.ascontiguousarray(rgb[: self.height, : self.width]), cv2.COLOR_RGB2YUV_I420)
        self.stream.write(b"FRAME\n" + yuv.tobytes())
        self.stream.flush()
        self.frames += 1

    def close(self) -> None:
        try:
            self.stream.flush()
        except (BrokenPipeError, ValueError):
            pass
