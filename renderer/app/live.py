"""Live: a dancer that dances to music as it plays.

Three threads, each handing on through a queue, so none waits on another's slow step:

1. the reader takes audio blocks as they play (a file paced at its own speed, or standard
   input) and notes the wall clock at which each sample played;
2. the conductor (the calling thread) feeds them to the causal features
   (``generator.live_music``) and, every ``hop`` frames, asks the forward-in-time dancer
   (``generator.live_dance``) for the next poses, ``lookahead`` frames behind the audio;
3. the renderer draws each pose and hands the frame to the output (mp4, y4m, the page).

Latency of frame t: from the moment the music of frame t's start played to the frame leaving
the renderer: lookahead + the wait for a hop + features, dance and rendering. The renderer
keeps up or steps down: it starts at the fastest rung of ``LADDER`` its measured frame time
allows, and where frames still come later than ``MAX_LAG`` behind it drops to the next rung
(a lower size, then a lower frame rate, repeating frames: the video's own rate stays) and
says so. Frames it skips to catch up are counted as dropped.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from generator.contract.constants import FPS, HOP_LENGTH, SAMPLE_RATE
from generator.contract.errors import InputError

# (share of the output size, share of the output frame rate), best first
LADDER = ((1.0, 1), (0.75, 1), (0.5, 1), (0.5, 2), (0.25, 2), (0.25, 3))
BUDGET = 0.7  # a rung fits if a frame renders within this share of its time
MAX_LAG = 0.8  # s past its music a frame may leave; later ones are dropped, and the rung falls
LOOKAHEAD_FRAMES = 6  # music heard after a frame before it is danced (0.2 s)
HOP_FRAMES = 6  # frames danced a step (features and dance cost ~25 ms a step)


@dataclass
class LiveStats:
    latencies: list = field(default_factory=list)
    frames: int = 0
    rendered: int = 0
    dropped: int = 0
    seconds: float = 0.0
    rung: tuple = LADDER[0]
    notes: list = field(default_factory=list)
    wall: float = 0.0

    def summary(self, fps: float, size: int) -> dict:
        lat = np.asarray(self.latencies, np.float64)
        held = fps / self.rung[1]
        minute = max(1, int(round(60 * held)))
        return {
            "frames": self.frames,
            "rendered": self.rendered,
            "dropped": self.dropped,
            "music_s": round(self.seconds, 2),
            "fps_held": round(held, 2),
            "size": int(round(size * self.rung[0] / 16) * 16),
            "latency_median_s": float(np.median(lat)) if len(lat) else float("nan"),
            "latency_p95_s": float(np.percentile(lat, 95)) if len(lat) else float("nan"),
            "latency_max_s": float(lat.max()) if len(lat) else float("nan"),
            # a lag that grows shows as a last minute slower than the first
            "latency_first_min_s": float(np.median(lat[:minute])) if len(lat) else float("nan"),
            "latency_last_min_s": float(np.median(lat[-minute:])) if len(lat) else float("nan"),
        }


class LiveSession:
    """Music in (an ``AudioStream``), frames out to ``sinks`` (objects with ``write(rgb)``,
    ``add_audio(block)`` and ``close()``), until the music ends, ``stop()`` or ``seconds``."""

    def __init__(
        self,
        generator,
        renderer,
        style="hiphop",
        seed: int = 0,
        size: int = 256,
        fps: float = FPS,
        lookahead: int = LOOKAHEAD_FRAMES,
        hop: int = HOP_FRAMES,
        say=None,
        keep_poses: bool = False,
        rung: int | None = None,
    ):
        from generator.live_dance import LiveDancer
        from generator.live_music import LiveFeatures

        if abs(fps - FPS) > 1e-6 and FPS % fps:
            raise InputError(None, f"--fps must divide {FPS} (30, 15, 10, ...), got {fps:g}")
        self.gen, self.renderer = generator, renderer
        self.size, self.fps = int(size), float(fps)
        self.step_frames = int(round(FPS / fps))  # generator frames per output frame
        self.features = LiveFeatures()
        self.dancer = LiveDancer(generator, style, seed, lookahead=lookahead, hop=hop)
        self.say = say or (lambda text: print(f"dance2video live: {text}", file=sys.stderr, flush=True))
        self.stats = LiveStats()
        self.fixed_rung = rung
        self.poses = [] if keep_poses else None
        self._style = style
        self._normalizer = self._fit_normalizer()
        self._play = []  # (first sample at SAMPLE_RATE, wall clock it played) per block

    # --- poses into the dancer's frame ---------------------------------------------------
    def _fit_normalizer(self):
        """The dancer's pose normalization, fitted once on a short dance of the style to the
        mean music (live cannot wait for the song to fit it on)."""
        if self.renderer.target_stats is None:
            return None
        from renderer.posenorm import PoseNormalizer

        mean = np.tile(self.gen.stats.mean[None], (4 * FPS, 1))
        mean[::15, -1] = 1.0
        calib = self.gen.generate(mean, style=self._style, seed=0, size=(self.renderer.size,) * 2)
        return PoseNormalizer.fit(calib, self.renderer.target_stats)

    def _dancer_frame(self, poses_px: np.ndarray):
        from generator.contract.poses import PoseSequence

        s = self.renderer.size
        seq = PoseSequence(poses_px, np.ones(poses_px.shape[:2], np.float32), FPS, (s, s))
        return seq if self._normalizer is None else self._normalizer.apply(seq)

    # --- timing ------------------------------------------------------------------------
    def _played_at(self, sample: int) -> float:
        """Wall clock at which sample ``sample`` (at SAMPLE_RATE) played."""
        for first, wall in reversed(self._play):
            if first <= sample:
                return wall + (sample - first) / SAMPLE_RATE
        return self._play[0][1] if self._play else time.perf_counter()

    def music_played_at(self, frame: int) -> float:
        """Wall clock (``time.perf_counter``) at which the music of output frame ``frame``
        played: a sink that shows frames (the page) measures their latency from it."""
        return self._played_at(frame * self.step_frames * HOP_LENGTH)

    # --- run -----------------------------------------------------------------------------
    def run(self, audio, sinks, seconds: float | None = None, stop=lambda: False) -> LiveStats:
        from renderer.app.live_io import Mono

        started = time.perf_counter()
        poses_q: queue.Queue = queue.Queue()
        blocks_q: queue.Queue = queue.Queue(maxsize=64)
        halt = threading.Event()
        errors: list[BaseException] = []
        mono = Mono(audio.rate)
        limit = None if seconds is None else int(seconds * audio.rate)

        def read() -> None:
            got = 0
            try:
                for block, wall in audio.blocks(lambda: halt.is_set() or stop()):
                    if limit is not None:
                        block = block[: max(0, limit - got)]
                        if len(block) == 0:
                            break
                    got += len(block)
                    while not halt.is_set():
                        try:
                            blocks_q.put((block, wall), timeout=0.1)
                            break
                        except queue.Full:
                            continue
            except BaseException as err:  # handed to the conductor, which raises it
                errors.append(err)
            finally:
                blocks_q.put(None)

        def render() -> None:
            try:
                self._render_loop(poses_q, sinks, halt)
            except BaseException as err:
                errors.append(err)
                halt.set()

        reader = threading.Thread(target=read, name="live-audio", daemon=True)
        drawer = threading.Thread(target=render, name="live-render", daemon=True)
        received = 0
        import torch

        threads = torch.get_num_threads()
        # one thread for the renderer, the other core for features and dance: more intra-op
        # threads only fight the conductor for the same cores
        torch.set_num_threads(1)
        try:
            self._choose_rung()
            reader.start()
            drawer.start()
            while not halt.is_set():
                try:
                    item = blocks_q.get(timeout=0.2)
                except queue.Empty:
                    continue
                if item is None:
                    break
                block, wall = item
                y = mono(block)
                self._play.append((received, wall))
                self._play = self._play[-4096:]
                received += len(y)
                self.features.push(y)
                for sink in sinks:
                    sink.add_audio(block)
                self._dance(poses_q)
            if errors:
                raise errors[0]
            self._dance(poses_q, final=True)
        except BaseException:
            halt.set()
            raise
        finally:
            torch.set_num_threads(threads)
            poses_q.put(None)
            if drawer.is_alive():
                drawer.join(timeout=None if not halt.is_set() else 5.0)
            halt.set()
            reader.join(timeout=1.0)
            self.stats.seconds = self.features.seconds
            self.stats.wall = time.perf_counter() - started
            self.stats.notes += list(getattr(audio, "notes", []))
        if errors:
            raise errors[0]
        return self.stats

    def _dance(self, poses_q: queue.Queue, final: bool = False) -> None:
        """Features of the audio so far and the next poses, queued for the renderer with the
        wall clock their music played."""
        if self.features.available_frames() - self.dancer.done < HOP_FRAMES + self.dancer.lookahead and not final:
            return
        rows = self.features.update()
        if len(rows) == 0:
            return
        std = self.gen.stats.apply(rows)
        n = self.dancer.ready(len(rows))
        if final:  # the music ended: dance its last frames without a look-ahead
            n = max(0, len(rows) - self.dancer.done)
        if n <= 0:
            return
        first = self.dancer.done
        poses = self.dancer.step(std, n)
        px = self.dancer.to_pixels(poses, (self.renderer.size,) * 2)
        if self.poses is not None:
            self.poses.append(px)
        seq = self._dancer_frame(px)
        for i in range(n):
            t = first + i
            poses_q.put((t, seq.keypoints[i], seq.confidence[i], self._played_at(t * HOP_LENGTH)))

    # --- rendering -----------------------------------------------------------------------
    def _frame_time(self, size: int, n: int = 4) -> float:
        import torch

        kp = np.tile(np.asarray([[0.5, 0.5]], np.float32), (21, 1)) * self.renderer.size
        kp += np.random.default_rng(0).normal(0, 20, kp.shape).astype(np.float32)
        lab = self._label(kp, np.ones(21, np.float32), size)
        prev = None
        self.renderer.render_frame(lab, None)  # warm-up (and the renderer's own tuning)
        t0 = time.perf_counter()
        with torch.inference_mode():
            for _ in range(n):
                prev = self.renderer.render_frame(lab, prev)
        return (time.perf_counter() - t0) / n

    def _rung_size(self, rung) -> int:
        return max(32, int(round(self.renderer.size * rung[0] / 16)) * 16)

    def _choose_rung(self) -> None:
        if self.fixed_rung is not None:
            self._rung = self.fixed_rung
        else:
            self._rung = len(LADDER) - 1
            for k, rung in enumerate(LADDER):
                per_frame = self._frame_time(self._rung_size(rung)) + 0.004  # + encoding
                if per_frame * self.fps / rung[1] <= BUDGET:
                    self._rung = k
                    break
        self.stats.rung = LADDER[self._rung]
        self._announce()

    def _announce(self, why: str = "") -> None:
        share, every = LADDER[self._rung]
        size, fps = self._rung_size(LADDER[self._rung]), self.fps / every
        if (share, every) != LADDER[0] or why:
            self.say(
                f"{why}rendering {size} px at {fps:g} fps (this machine cannot keep "
                f"{self._rung_size(LADDER[0])} px at {self.fps:g} fps in time)"
            )

    def _label(self, kp: np.ndarray, cf: np.ndarray, size: int):
        import torch
        from renderer.labelmap import label_map

        r = self.renderer
        if size == r.size:
            return r.label(kp, cf, (r.size, r.size))
        lab = label_map(kp * np.float32(size / r.size), cf, (size, size), r.config.label_mode)
        return torch.from_numpy(lab)[None]

    def _render_loop(self, poses_q: queue.Queue, sinks, halt: threading.Event) -> None:
        import cv2
        import torch
        from renderer.render import to_uint8

        prev, last, prev_size = None, None, None
        late_run = 0
        with torch.inference_mode():
            while True:
                item = poses_q.get()
                if item is None or halt.is_set():
                    return
                t, kp, cf, played = item
                if t % self.step_frames:
                    continue
                k = t // self.step_frames  # output frame index
                share, every = LADDER[self._rung]
                size = self._rung_size((share, every))
                now = time.perf_counter()
                draw = (k % every == 0) or last is None
                if draw and last is not None and now - played > MAX_LAG and poses_q.qsize() > 0:
                    draw = False  # behind: skip to catch up
                    self.stats.dropped += 1
                    late_run += 1
                if draw:
                    if prev_size != size:
                        prev = None  # a new size starts a new temporal chain
                    out = self.renderer.render_frame(self._label(kp, cf, size), prev).clamp_(-1, 1)
                    prev, prev_size = out, size
                    frame = to_uint8(out[0])
                    if frame.shape[0] != self.size:
                        frame = cv2.resize(frame, (self.size, self.size), interpolation=cv2.INTER_LINEAR)
                    last = frame
                    self.stats.rendered += 1
                for sink in sinks:
                    sink.write(last)
                self.stats.frames += 1
                self.stats.latencies.append(time.perf_counter() - played)
                if late_run >= 3 and self._rung < len(LADDER) - 1 and self.fixed_rung is None:
                    self._rung += 1
                    self.stats.rung = LADDER[self._rung]
                    late_run = 0
                    self._announce("falling behind: ")
