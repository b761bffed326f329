"""End to end: music -> features -> poses (style, seed) -> poses in the dancer's frame ->
streamed rendering -> H.264 + AAC mp4 with the original song, exactly as long as the music.

    pipe = Pipeline.from_pretrained()
    result = pipe("song.mp3", style="jazz", seed=0)
    result.save("out.mp4")
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from generator.contract.constants import FPS
from generator.contract.errors import InputError
from generator.music import Music, load_music, music_features
from generator.contract.poses import PoseSequence

from renderer.labelmap import draw_skeleton
from renderer.video import VideoWriter

PREVIEWS = ("none", "skeleton", "side-by-side")


@dataclass
class Timings:
    """Wall seconds per stage; rendering and encoding are interleaved and split by timing each."""

    seconds: dict = field(default_factory=dict)

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + dt

    @property
    def total(self) -> float:
        return sum(self.seconds.values())


@dataclass
class DanceResult:
    """Poses for a song plus what is needed to render them; frames are made on demand."""

    music: Music
    poses: PoseSequence  # generated poses (generator's frame, at ``fps``)
    dancer_poses: PoseSequence  # the same poses mapped into the dancer's frame
    renderer: object
    size: int
    preview: str = "none"
    timings: Timings = field(default_factory=Timings)
    room: object = None  # a renderer.crop.Room: frames placed back in the full frame

    @property
    def frame_size(self) -> tuple[int, int]:
        """(width, height) of the video's frames."""
        if self.room is not None:
            return self.room.size
        return self.size * (2 if self.preview == "side-by-side" else 1), self.size

    @property
    def fps(self) -> float:
        return self.poses.fps

    @property
    def n_frames(self) -> int:
        return len(self.poses)

    def frames(self) -> Iterator[np.ndarray]:
        """RGB uint8 frames, one at a time (memory flat in the song's length)."""
        kp, cf = self.dancer_poses.keypoints, self.dancer_poses.confidence
        w, h = self.dancer_poses.size
        t0 = time.perf_counter()
        for t, frame in enumerate(self.renderer.render(self.dancer_poses)):
            if self.room is not None:  # back where the dancer stood, over the room (the size is the room's)
                if self.preview == "skeleton":
                    frame = draw_skeleton(
                        kp[t] * np.float32(frame.shape[0] / w), cf[t], frame.shape[:2][::-1], image=frame.copy()
                    )
                frame = self.room.paste(frame)
                self.timings.add("rendering", time.perf_counter() - t0)
                yield frame
                t0 = time.perf_counter()
                continue
            if frame.shape[0] != self.size or frame.shape[1] != self.size:
                frame = cv2.resize(
                    frame,
                    (self.size, self.size),
                    interpolation=cv2.INTER_AREA if frame.shape[0] > self.size else cv2.INTER_LINEAR,
                )
            if self.preview != "none":
                s = (self.size / w, self.size / h)
                pts = kp[t] * np.asarray(s, np.float32)
                if self.preview == "skeleton":
                    frame = draw_skeleton(pts, cf[t], (self.size, self.size), image=frame.copy())
                else:
                    stick = draw_skeleton(pts, cf[t], (self.size, self.size))
                    frame = np.concatenate([stick, frame], axis=1)
            self.timings.add("rendering", time.perf_counter() - t0)
            yield frame
            t0 = time.perf_counter()

    def save(self, path: str | os.PathLike, progress: Callable[[int], None] | None = None) -> Path:
        """Write the mp4 (H.264 video + AAC song) atomically; returns the path. An exception
        raised by ``progress`` (a cancel) stops the rendering threads at once and leaves no file."""
        from contextlib import closing

        path = Path(path)
        if path.suffix.lower() not in (".mp4", ".m4v", ".mov"):
            raise InputError(path, "output must be an .mp4 file")
        with VideoWriter(path, self.fps, self.frame_size, music=self.music) as writer, closing(self.frames()) as frames:
            for frame in frames:
                t0 = time.perf_counter()
                writer.write(frame)
                self.timings.add("encoding", time.perf_counter() - t0)
                if progress is not None:
                    progress(1)
            t0 = time.perf_counter()
        self.timings.add("encoding", time.perf_counter() - t0)
        return path


class Pipeline:
    """A dance generator and a dancer renderer linked end to end."""

    def __init__(self, generator, renderer):
        self.generator = generator
        self.renderer = renderer

    @classmethod
    def from_pretrained(
        cls,
        generator: str | os.PathLike | None = None,
        dancer: str | os.PathLike | None = None,
        device: str = "auto",
        precision: str = "auto",
    ) -> "Pipeline":
        """The shipped defaults, or any generator / dancer weights files."""
        from generator.sampling import DanceGenerator
        from renderer.render import Renderer

        return cls(
            DanceGenerator.from_pretrained(generator),
            Renderer.from_pretrained(dancer, device=device, precision=precision),
        )

    @property
    def styles(self) -> list[str]:
        return list(self.generator.styles)

    def generate(
        self,
        music: str | os.PathLike | Music,
        style="hiphop",
        seed: int = 0,
        fps: float = FPS,
        timings: Timings | None = None,
    ) -> tuple[Music, PoseSequence]:
        timings = timings or Timings()
        t0 = time.perf_counter()
        music = music if isinstance(music, Music) else load_music(music)
        features = music_features(music)
        timings.add("features", time.perf_counter() - t0)
        t0 = time.perf_counter()
        style = style_from_file(style)
        poses = self.generator.generate(
            features, style=style, seed=seed, size=(self.renderer.size, self.renderer.size), fps=FPS
        )
        if abs(fps - FPS) > 1e-6:
            poses = poses.resample(fps, n_frames=music.n_frames(fps))
        timings.add("generation", time.perf_counter() - t0)
        return music, poses

    def __call__(
        self,
        music: str | os.PathLike | Music,
        style="hiphop",
        seed: int = 0,
        size: int | None = None,
        fps: float = FPS,
        preview: str = "none",
        room: str | os.PathLike | None = None,
    ) -> DanceResult:
        """``room``: a dancer folder (from ``prepare``): the dancer-centred frames are placed
        back into its full frame, over the room's plate where the dancer stood. None (default):
        the frames stay dancer-centred."""
        if preview not in PREVIEWS:
            raise InputError(None, f"preview must be one of {', '.join(PREVIEWS)}, got {preview!r}")
        timings = Timings()
        room = self._room(room, preview)
        music, poses = self.generate(music, style=style, seed=seed, fps=fps, timings=timings)
        return self.result(music, poses, size=size, preview=preview, timings=timings, room=room)

    @staticmethod
    def _room(room, preview: str):
        if room is None or not isinstance(room, (str, os.PathLike)):
            return room
        if preview == "side-by-side":
            raise InputError(room, "the full-frame room and the side-by-side preview do not go together")
        from renderer.crop import Room

        return Room.from_folder(room)

    def result(
        self,
        music: Music | None,
        poses: PoseSequence,
        size: int | None = None,
        preview: str = "none",
        timings: Timings | None = None,
        room=None,
    ) -> DanceResult:
        """Wrap poses (generated or loaded) for rendering in this pipeline's dancer."""
        size = int(size or self.renderer.size)
        if size < 16 or size > 2048:
            raise InputError(None, f"size must be between 16 and 2048 pixels, got {size}")
        return DanceResult(
            music,
            poses,
            self.renderer.normalize_poses(poses),
            self.renderer,
            size,
            preview,
            timings or Timings(),
            self._room(room, preview),
        )


def style_from_file(style):
    """A style argument as the generator takes it: names and mixes pass through; a path to a
    reference .npz becomes a PoseSequence, a reference video its extracted poses."""
    if isinstance(style, (str, os.PathLike)):
        p = Path(style)
        suffix = p.suffix.lower()
        if suffix == ".npz":
            poses = PoseSequence.load(p)
            poses.meta = dict(poses.meta, source=str(p))  # errors about the clip name its file
            return poses
        if suffix in (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"):
            from renderer.detect.extract import poses_from_video

            return poses_from_video(p)
    return style


def demo_song():
    """The shipped demo song (a package resource; ``importlib.resources.as_file`` gives a path)."""
    from importlib import resources

    return resources.files("renderer") / "assets" / "demo_song.ogg"
