"""The page's live mode: a live session (renderer/app/live.py) run as a job of the web page's
queue, its frames shown to the page as they are made.

The song plays on the server at its own speed (``AudioStream`` paces it), so the frames leave
paced to the song's clock. Each is JPEG-encoded once and kept as the latest frame; every viewer
(``GET /api/jobs/ID/live.mjpeg``) gets a ``multipart/x-mixed-replace`` stream of the latest
frames (a slow viewer skips frames instead of queueing them), each part naming its frame, the
music time it shows and its latency. The page plays the song itself, started when the first
frame arrives, and measures how far sound and dancer are apart.

A live session is a job like the others: it waits in the same queue (one thing uses the CPU
at a time), counts against the same cap, and a stop (``DELETE /api/jobs/ID``) ends it at its
next frame. So does its last viewer going away (a closed tab), and no viewer at all within
``NO_VIEWER_S`` of its first frame.
"""

from __future__ import annotations

import threading
import time

BOUNDARY = "frame"
JPEG_QUALITY = 80
NO_VIEWER_S = 10.0  # a session nobody watches is stopped after this long


class LiveView:
    """The latest frame of a live job for its viewers; a ``LiveSession`` sink."""

    def __init__(self, job, fps: float = 30.0):
        self.job, self.fps = job, float(fps)
        self.session = None  # set when the session starts (frames' latency is measured on it)
        self.cond = threading.Condition()
        self.jpeg: bytes | None = None
        self.index = -1  # the latest frame's index (frame k shows music time k / fps)
        self.latency: float | None = None
        self.latencies: list[float] = []
        self.ended = False
        self.viewers = 0
        self.seen_viewer = False
        self.first_at: float | None = None

    # --- the sink ---------------------------------------------------------------------------
    def add_audio(self, block) -> None:  # the page plays the song itself
        pass

    def write(self, rgb) -> None:
        import cv2

        self.job.check()  # a stop ends the session here, between two frames
        now = time.perf_counter()
        index = self.index + 1
        latency = now - self.session.music_played_at(index) if self.session is not None else None
        ok, jpeg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        with self.cond:
            self.jpeg, self.index, self.latency = jpeg.tobytes(), index, latency
            if latency is not None:
                self.latencies.append(latency)
            self.cond.notify_all()
        self.job.done = index + 1
        if self.first_at is None:
            self.first_at = now
        if not self.seen_viewer and now - self.first_at > NO_VIEWER_S:
            self.job.cancel_asked.set()  # nobody opened the stream: free the CPU

    def close(self) -> None:
        with self.cond:
            self.ended = True
            self.cond.notify_all()

    # --- the viewers ------------------------------------------------------------------------
    def join(self) -> None:
        with self.cond:
            self.viewers += 1
            self.seen_viewer = True

    def leave(self) -> int:
        """One viewer fewer; how many are left."""
        with self.cond:
            self.viewers -= 1
            return self.viewers

    def next_frame(self, after: int, timeout: float = 0.5):
        """(index, jpeg, latency) of the latest frame past ``after``; None if none came within
        ``timeout``; ``StopIteration`` once the session has ended and the last frame was seen."""
        with self.cond:
            self.cond.wait_for(
                lambda: self.index > after or self.ended or self.job.state not in ("queued", "running"), timeout
            )
            if self.index > after:
                return self.index, self.jpeg, self.latency
            if self.ended or self.job.state not in ("queued", "running"):
                raise StopIteration
            return None

    def part(self, index: int, jpeg: bytes, latency: float | None) -> bytes:
        head = (
            f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n"
            f"X-Frame: {index}\r\nX-Music-Time: {index / self.fps:.3f}\r\n"
            f"X-Latency: {'' if latency is None else f'{latency:.3f}'}\r\n\r\n"
        )
        return head.encode() + jpeg + b"\r\n"

    def summary(self) -> dict:
        import numpy as np

        lat = np.asarray(self.latencies[-300:], np.float64)  # the last 10 s or so
        return {
            "frames": self.index + 1,
            "fps": self.fps,
            "latency_s": None if self.latency is None else round(self.latency, 3),
            "latency_median_s": round(float(np.median(lat)), 3) if len(lat) else None,
            "latency_p95_s": round(float(np.percentile(lat, 95)), 3) if len(lat) else None,
        }


def run_live(app, job) -> None:
    """The live job: the song played at its own speed, danced and rendered into ``job.live``."""
    from importlib import resources

    from generator.contract.constants import FPS

    from renderer.app.live import LiveSession
    from renderer.app.live_io import AudioStream
    from renderer.app.pipeline import demo_song, style_from_file

    o = job.options
    view = job.live
    job.enter("features")
    gen, renderer = app.live_models(o.get("dancer", "default"), o.get("dancer_upload"))
    job.check()
    with resources.as_file(demo_song()) as demo:
        song = demo if o["music"] == "demo" else app._upload(o["music"], "song")
        audio = AudioStream(str(song))
        declared = getattr(getattr(audio, "_source", None), "declared_frames", 0)
        job.total = int(declared / audio.rate * FPS) if declared else 0
        size = int(o.get("size") or renderer.size)
        session = LiveSession(
            gen,
            renderer,
            style_from_file(app._style_of(o)),
            o["seed"],
            size,
            FPS,
            say=lambda text: job.notes.append(text),
        )
        view.session, view.fps = session, session.fps
        job.enter("live")
        try:
            session.run(audio, [view], stop=job.cancel_asked.is_set)
        finally:
            view.close()
            job.notes += list(session.stats.notes)
    job.check()
