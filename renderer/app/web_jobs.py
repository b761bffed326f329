"""The jobs behind the web page (renderer/app/web.py): uploads (size-limited, deleted when their
job ends), a queue with one worker thread (one video renders at a time), and each job run
through the pipeline's public API: features -> dance -> skeleton preview -> frames -> encoding.
Errors are the CLI's one-line messages, naming an uploaded file by its own name.

Bounded: at most MAX_WAITING jobs queued or running and MAX_PENDING_UPLOADS uploads no job
took yet (``Busy``, a 429, beyond). Styles and dancers are listed names or uploads: nothing the
page sends is ever opened as a path on this machine.

A job can be cancelled (``App.cancel``: the page's stop button): a queued one never starts; a
running one stops at the next frame or stage (the rendering threads end with it, so the CPU is
free at once), and its partial files are removed. The status tells the time left in the
current stage from that stage's measured speed (elapsed / fraction done).

It passes ~450 lines for one reason: ``App`` is one state machine (uploads, queue, running job,
cancellation, finished videos) under one lock; split, each part would reach into the others'
state.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from generator.contract.errors import InputError

PROG = "dance2video"
SHIPPED_DANCERS = ("default", "fast")
PREVIEWS = ("none", "skeleton", "side-by-side")
STAGES = ("queued", "features", "dance", "skeleton", "frames", "encoding", "done")
ENDED = ("done", "error", "cancelled")  # a job's states once it is over
# Share of the progress bar each stage ends at (rendering frames is most of the time).
STAGE_END = {"features": 0.04, "dance": 0.07, "skeleton": 0.12, "frames": 0.97, "encoding": 1.0}
KEEP_FINISHED = 8  # finished jobs whose videos stay downloadable
UPLOAD_TTL = 3600.0  # an upload no job took is deleted after this long (s)
MAX_WAITING = 8  # jobs queued or running at once
MAX_PENDING_UPLOADS = 8  # uploads that no job has taken yet
log = logging.getLogger("dance2video.web")


class Cancelled(Exception):
    """Raised inside a job's work when its cancel was asked for."""


class Busy(InputError):
    """The queue or the uploads are full: try again later (HTTP 429)."""


@dataclass
class Job:
    id: str
    options: dict
    uploads: list[str]
    state: str = "queued"  # queued, running, done, error, cancelled
    stage: str = "queued"
    done: int = 0
    total: int = 0
    error: str | None = None
    notes: list[str] = field(default_factory=list)
    skeleton: Path | None = None
    video: Path | None = None
    name: str = "dance2video.mp4"
    cancel_asked: threading.Event = field(default_factory=threading.Event)
    started_at: float | None = None  # time.monotonic() when it began running
    stage_at: float | None = None  # ... when its current stage began
    kind: str = "video"  # "video", or "live": a live session (renderer/app/live_web.py)
    live: object = None  # a live job's LiveView: its latest frame for the page

    def enter(self, stage: str) -> None:
        """The job's next stage begins (checked against a cancel first)."""
        self.check()
        self.stage, self.stage_at = stage, time.monotonic()

    def check(self) -> None:
        if self.cancel_asked.is_set():
            raise Cancelled(self.id)

    def stage_left(self, now: float | None = None) -> float | None:
        """Seconds left in the current stage, from its speed so far (None: not known yet)."""
        if self.state != "running" or self.stage != "frames" or not self.done or self.stage_at is None:
            return None
        elapsed = (now if now is not None else time.monotonic()) - self.stage_at
        return elapsed * max(0, self.total - self.done) / self.done

    def left(self, now: float | None = None) -> float | None:
        """Seconds left in the whole job: the frames' time left and the encoding after them, at
        its share of the bar (known once frames are counted: the stages before are too short
        to measure the job by)."""
        frames_left = self.stage_left(now)
        if frames_left is None:
            return None
        frames_share = STAGE_END["frames"] - STAGE_END["skeleton"]
        return frames_left * (1 + (STAGE_END["encoding"] - STAGE_END["frames"]) / frames_share)

    def progress(self) -> float:
        if self.state == "done":
            return 1.0
        if self.stage not in STAGE_END:
            return 0.0
        i = list(STAGE_END).index(self.stage)
        start = list(STAGE_END.values())[i - 1] if i else 0.0
        part = self.done / self.total if self.stage == "frames" and self.total else 0.0
        return start + (STAGE_END[self.stage] - start) * part


class _StageTimings:
    """Passed as the pipeline's ``timings``: it adds a stage's time when the stage ends, which
    tells the page that the next one began."""

    def __init__(self, job: Job, after: dict):
        from renderer.app.pipeline import Timings

        self.inner, self.job, self.after = Timings(), job, after

    def add(self, stage: str, dt: float) -> None:
        self.inner.add(stage, dt)
        if stage in self.after:
            self.job.enter(self.after[stage])

    def __getattr__(self, name):
        return getattr(self.inner, name)


def safe_name(name: str) -> str:
    """A client's file name as a plain local one (keeps the suffix the loaders look at)."""
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", os.path.basename(name or "")).lstrip(".")[-100:]
    return base or "upload"


class App:
    """Uploads, the job queue and the worker; ``Handler`` is its HTTP face."""

    def __init__(self, workdir: Path, max_upload_mb: float = 200.0, pipeline_factory=None):
        self.workdir = Path(workdir)
        (self.workdir / "uploads").mkdir(parents=True, exist_ok=True)
        (self.workdir / "jobs").mkdir(exist_ok=True)
        self.max_upload = int(max_upload_mb * 1e6)
        self.loopback_only = False  # set by web.make_server: refuse a foreign Host header
        self.token: str | None = None  # set by web.make_server off loopback: the access token
        self.lock = threading.Lock()
        self.uploads: dict[str, tuple[Path, float]] = {}
        self.jobs: dict[str, Job] = {}
        self.order: list[str] = []
        self.queue: queue.Queue = queue.Queue()
        self._pipelines: dict[str, object] = {}
        self._load_lock = threading.Lock()
        self._pipeline_factory = pipeline_factory
        self._styles: list[str] | None = None
        self.worker = threading.Thread(target=self._work, name="dance2video-worker", daemon=True)
        self.worker.start()

    # ---- options and uploads -------------------------------------------------------------
    def styles(self) -> list[str]:
        if self._styles is None:
            self._styles = list(self._pipeline("default").styles)
        return self._styles

    def options(self) -> dict:
        return {
            "styles": self.styles(),
            "dancers": list(SHIPPED_DANCERS),
            "previews": list(PREVIEWS),
            "max_upload_mb": self.max_upload / 1e6,
        }

    def save_upload(self, name: str, length: int, stream) -> str:
        name = safe_name(name)
        if length > self.max_upload:
            raise InputError(
                name, f"upload is larger than the {self.max_upload / 1e6:g} MB limit ({length / 1e6:.1f} MB)"
            )
        if length <= 0:
            raise InputError(name, "upload is empty (0 bytes)")
        self._sweep_uploads()
        with self.lock:
            taken = {u for j in self.jobs.values() if j.state not in ENDED for u in j.uploads}
            if len(set(self.uploads) - taken) >= MAX_PENDING_UPLOADS:
                raise Busy(
                    name,
                    f"{MAX_PENDING_UPLOADS} uploads are waiting for their job already; "
                    "start a job with them or try again later",
                )
        uid = uuid.uuid4().hex
        folder = self.workdir / "uploads" / uid
        folder.mkdir()
        path, left = folder / name, length
        try:
            with open(path, "wb") as f:
                while left:
                    chunk = stream.read(min(left, 1 << 20))
                    if not chunk:
                        raise InputError(name, "upload was cut off")
                    f.write(chunk)
                    left -= len(chunk)
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        with self.lock:
            self.uploads[uid] = (path, time.time())
        return uid

    def _sweep_uploads(self) -> None:
        with self.lock:
            taken = {u for j in self.jobs.values() if j.state not in ENDED for u in j.uploads}
            old = [u for u, (_, t) in self.uploads.items() if u not in taken and time.time() - t > UPLOAD_TTL]
            for u in old:
                self._drop_upload(u)

    def _drop_upload(self, uid: str) -> None:
        path, _ = self.uploads.pop(uid, (None, 0))
        if path is not None:
            shutil.rmtree(path.parent, ignore_errors=True)

    def _upload(self, uid, what: str) -> Path:
        with self.lock:
            entry = self.uploads.get(str(uid))
        if entry is None:
            raise InputError(None, f"{what}: no such upload (choose the file again)")
        return entry[0]

    # ---- jobs ------------------------------------------------------------------------------
    def submit(self, options: dict, kind: str = "video") -> Job:
        """Check the options (one-line InputError) and queue the job (``kind`` "live": a live
        session, shown as it is made; it waits and counts like any job)."""
        o = dict(options)
        uploads = [str(o[k]) for k in ("music", "reference", "dancer_upload") if o.get(k) not in (None, "", "demo")]
        for k, what in (("music", "song"), ("reference", "reference clip"), ("dancer_upload", "dancer weights")):
            if o.get(k) not in (None, "", "demo"):
                self._upload(o[k], what)
        if not o.get("music"):
            raise InputError(None, "choose a song to upload or the demo song")
        try:
            o["seed"] = int(o.get("seed", 0))
            o["size"] = int(o.get("size") or 256)
        except (TypeError, ValueError):
            raise InputError(None, "seed and size must be whole numbers") from None
        if not 16 <= o["size"] <= 2048:
            raise InputError(None, f"size must be between 16 and 2048 pixels, got {o['size']}")
        if o.get("preview", "none") not in PREVIEWS:
            raise InputError(None, f"preview must be one of {', '.join(PREVIEWS)}")
        self._style_of(o, check_only=True)
        dancer = o.get("dancer", "default")
        if not isinstance(dancer, str) or dancer not in SHIPPED_DANCERS + ("upload",):
            raise InputError(
                None,
                f"unknown dancer {str(dancer)[:40]!r}: choose {', '.join(SHIPPED_DANCERS)} or upload a weights file",
            )
        if kind == "live":
            self._check_live(o)
        job = Job(uuid.uuid4().hex[:12], o, uploads, kind=kind)
        job.name = "dance2video_" + Path(self._music_name(o)).stem + ".mp4"
        if kind == "live":
            from renderer.app.live_web import LiveView

            job.live = LiveView(job)
        with self.lock:
            waiting = sum(1 for j in self.jobs.values() if j.state in ("queued", "running"))
            if waiting >= MAX_WAITING:
                raise Busy(None, f"{waiting} jobs are waiting already; try again when one has ended")
            self.jobs[job.id] = job
            self.order.append(job.id)
        self.queue.put(job.id)
        return job

    def _check_live(self, o: dict) -> None:
        """A live session's song is opened now, so that a bad one is refused at the start (a
        4xx with the one-line message), not after the wait in the queue."""
        from generator.music import open_audio

        if not 32 <= o["size"] <= 512:
            raise InputError(None, f"live size must be between 32 and 512 pixels, got {o['size']}")
        if o["music"] != "demo":
            song = self._upload(o["music"], "song")
            try:
                source = open_audio(song)
            except InputError as err:
                raise InputError(None, self._public(str(err))) from None
            source.close()

    def _music_name(self, o: dict) -> str:
        return "demo_song.ogg" if o["music"] == "demo" else self._upload(o["music"], "song").name

    def _style_of(self, o: dict, check_only: bool = False):
        """The style as the pipeline takes it: a listed name, a mix of listed names, or an
        uploaded reference clip (a name is never looked up as a file here)."""
        from generator.style import resolve_name

        mode = o.get("style_mode", "name")
        if mode == "name":
            styles = self.styles()
            name = o.get("style") or ("hiphop" if "hiphop" in styles or not styles else styles[0])
            if not isinstance(name, str):
                raise InputError(None, "style must be a name")
            return resolve_name(name[:64], styles)
        if mode == "mix":
            mix = o.get("mix") or {}
            try:
                parts = [
                    f"{resolve_name(str(k)[:64], self.styles())}:{float(v):g}" for k, v in mix.items() if float(v) > 0
                ]
            except (TypeError, ValueError, AttributeError) as err:
                if isinstance(err, InputError):
                    raise
                raise InputError(None, "style mix weights must be numbers") from None
            if not parts:
                raise InputError(None, "style mix has no positive weight: move a slider")
            return ",".join(parts)
        if mode == "reference":
            if not o.get("reference"):
                raise InputError(None, "choose a reference clip (.npz poses or a dancer video)")
            return None if check_only else str(self._upload(o["reference"], "reference clip"))
        raise InputError(None, f"unknown style mode {mode!r}")

    def _pipeline(self, key: str, path: str | None = None):
        """Loaded pipelines per shipped dancer (kept); a user's weights file is loaded per job."""
        factory = self._pipeline_factory
        if factory is None:
            from renderer.app.pipeline import Pipeline

            factory = Pipeline.from_pretrained
        if key in SHIPPED_DANCERS:
            with self._load_lock:  # the page (styles) and the worker may both ask first
                if key not in self._pipelines:
                    self._pipelines[key] = factory(None, key)
                return self._pipelines[key]
        return factory(None, path)

    def live_models(self, dancer: str, upload=None):
        """The generator and renderer of a live session: the same loaded pipeline a job uses."""
        if dancer == "upload":
            if not upload:
                raise InputError(None, "choose a dancer weights file (.safetensors) to upload")
            pipe = self._pipeline("upload", str(self._upload(upload, "dancer weights")))
        else:
            pipe = self._pipeline(dancer)
        return pipe.generator, pipe.renderer

    def cancel(self, job_id: str) -> dict | None:
        """Stop a job: a queued one is cancelled at once, a running one at its next frame or
        stage (its status says ``cancelling`` until then); an ended one is left as it is.
        Its status, or None for no such job."""
        with self.lock:
            job = self.jobs.get(job_id)
            if job is None:
                return None
            if job.state not in ENDED:
                job.cancel_asked.set()
                if job.state == "queued":  # the worker skips it when it comes up
                    job.state = "cancelled"
                    for uid in job.uploads:
                        self._drop_upload(uid)
        if job.state == "cancelled":
            self._forget_old_jobs()
        return self.status(job_id)

    def status(self, job_id: str) -> dict | None:
        with self.lock:
            job = self.jobs.get(job_id)
            if job is None:
                return None
            # Jobs before this one in the queue, the running one included.
            ahead = (
                0
                if job.state != "queued"
                else sum(
                    1 for j in self.order[: self.order.index(job_id)] if self.jobs[j].state in ("queued", "running")
                )
            )
        now = time.monotonic()
        stage_left, left = job.stage_left(now), job.left(now)
        return {
            "id": job.id,
            "state": job.state,
            "stage": job.stage,
            "done": job.done,
            "total": job.total,
            "progress": round(job.progress(), 4),
            "error": job.error,
            "notes": job.notes,
            "ahead": ahead,
            "name": job.name,
            "cancelling": job.state == "running" and job.cancel_asked.is_set(),
            "stage_seconds": None if job.stage_at is None or job.state != "running" else round(now - job.stage_at, 1),
            "stage_left": None if stage_left is None else round(stage_left, 1),
            "left": None if left is None else round(left, 1),
            "skeleton": f"/api/jobs/{job.id}/skeleton.mp4" if job.skeleton else None,
            "video": f"/api/jobs/{job.id}/video.mp4" if job.video else None,
            "kind": job.kind,
            "live": None if job.live is None else dict(job.live.summary(), stream=f"/api/jobs/{job.id}/live.mjpeg"),
        }

    def _work(self) -> None:
        while True:
            job_id = self.queue.get()
            if job_id is None:
                return
            job = self.jobs[job_id]
            with self.lock:
                if job.state != "queued":  # cancelled while it waited
                    continue
                job.state, job.started_at = "running", time.monotonic()
            try:
                if job.kind == "live":
                    from renderer.app.live_web import run_live

                    run_live(self, job)
                else:
                    self._run(job)
                job.state, job.stage = "done", "done"
            except Cancelled:
                shutil.rmtree(self.workdir / "jobs" / job.id, ignore_errors=True)  # no partial file stays
                job.skeleton = job.video = None
                job.state = "cancelled"
            except InputError as err:
                job.state, job.error = "error", f"{PROG}: error: {self._public(str(err))}"
            except Exception as err:  # a bug, not bad input: one line on the page, the trace in the log
                log.exception("job %s failed", job.id)
                text = self._public(" ".join(str(err).split()))
                job.state, job.error = "error", f"{PROG}: internal error: {err.__class__.__name__}: {text}"
            finally:
                with self.lock:
                    for uid in job.uploads:
                        self._drop_upload(uid)
                self._forget_old_jobs()

    def _public(self, text: str) -> str:
        """Messages name an uploaded file by its own name, not by the server's folder."""
        return re.sub(re.escape(str(self.workdir / "uploads")) + r"/[0-9a-f]{32}/", "", text)

    def _run(self, job: Job) -> None:
        from generator.music import load_music

        from renderer.app.pipeline import demo_song

        o = job.options
        out = self.workdir / "jobs" / job.id
        out.mkdir()
        job.enter("features")
        dancer = o.get("dancer", "default")
        if dancer == "upload":
            if not o.get("dancer_upload"):
                raise InputError(None, "choose a dancer weights file (.safetensors) to upload")
            pipe = self._pipeline("upload", str(self._upload(o["dancer_upload"], "dancer weights")))
        else:
            pipe = self._pipeline(dancer)
        job.check()
        with resources.as_file(demo_song()) as demo:
            song = demo if o["music"] == "demo" else self._upload(o["music"], "song")
            music = load_music(song)
            job.notes = [self._public(f"{song}: {n}") for n in music.notes]
            job.check()
            timings = _StageTimings(job, {"features": "dance", "generation": "skeleton"})
            music, poses = pipe.generate(music, style=self._style_of(o), seed=o["seed"], timings=timings)
            _skeleton_preview(out / ".skeleton.mp4", poses, music, check=job.check)
            os.replace(out / ".skeleton.mp4", out / "skeleton.mp4")
            job.skeleton = out / "skeleton.mp4"
            result = pipe.result(music, poses, size=o["size"], preview=o.get("preview", "none"))
            job.total = result.n_frames
            job.enter("frames")

            def advance(n: int) -> None:
                job.check()  # a cancel stops the rendering here, between two frames
                job.done += n
                if job.done >= job.total:
                    job.enter("encoding")  # the song is muxed after the last frame

            result.save(out / "video.mp4", progress=advance)
        job.check()
        job.video = out / "video.mp4"

    def _forget_old_jobs(self) -> None:
        with self.lock:
            finished = [j for j in self.order if self.jobs[j].state in ENDED]
            for j in finished[:-KEEP_FINISHED]:
                self.order.remove(j)
                del self.jobs[j]
                shutil.rmtree(self.workdir / "jobs" / j, ignore_errors=True)

    def close(self) -> None:
        self.queue.put(None)


PREVIEW_SIZE = 128


def _skeleton_preview(path: Path, poses, music, check=None) -> None:
    """The stick figure with the song, small and quickly encoded: it is there to be seen first
    (a 70 s song in 5.6 s on 2 busy cores against 9.7 s at 256 px, 2026-12-15)."""
    import numpy as np

    from renderer.labelmap import draw_skeleton
    from renderer.video import VideoWriter

    w, h = poses.size
    scale = np.asarray([PREVIEW_SIZE / w, PREVIEW_SIZE / h], np.float32)
    with VideoWriter(path, poses.fps, (PREVIEW_SIZE, PREVIEW_SIZE), music=music, preset="ultrafast") as out:
        for kp, cf in zip(poses.keypoints, poses.confidence):
            if check is not None:
                check()
            out.write(draw_skeleton(kp * scale, cf, (PREVIEW_SIZE, PREVIEW_SIZE)))
